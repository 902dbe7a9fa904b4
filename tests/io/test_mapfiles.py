"""map.pgm / map.yaml / map.png round trips."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest

from carslam.errors import InputError
from carslam.io.mapfiles import (
    END_RGB,
    PATH_RGB,
    START_RGB,
    auto_scale,
    encode_png,
    load_map,
    occupancy_to_pgm,
    read_map_yaml,
    read_pgm,
    read_png,
    render_map,
    world_to_pixel,
    write_map,
    write_png,
)


def _grid() -> np.ndarray:
    rng = np.random.default_rng(5)
    g = rng.integers(-1, 101, size=(7, 11)).astype(np.int8)
    g[0, 0] = 100  # lowest-y, lowest-x cell occupied
    g[6, 10] = 0  # top-right cell free
    g[3, 3] = 65
    g[3, 4] = 64
    g[3, 5] = 25
    g[3, 6] = 26
    g[3, 7] = -1
    return g


def test_trinary_values_and_row_order() -> None:
    img = occupancy_to_pgm(_grid())
    assert set(np.unique(img).tolist()) <= {0, 205, 254}
    assert img[-1, 0] == 0  # row 0 of the grid (lowest y) is the last image row
    assert img[0, 10] == 254
    assert img[3, 3:8].tolist() == [0, 205, 254, 205, 205]


def test_pgm_yaml_round_trip(tmp_path: Path) -> None:
    g = _grid()
    files = write_map(tmp_path, g, 0.05, (-12.5, 3.25))
    assert files.pgm.name == "map.pgm" and files.yaml.name == "map.yaml"
    assert files.pgm.read_bytes().startswith(b"P5\n")
    text = files.yaml.read_text()
    for line in (
        "image: map.pgm",
        "resolution: 0.05",
        "origin: [-12.5, 3.25, 0.0]",
        "negate: 0",
        "occupied_thresh: 0.65",
        "free_thresh: 0.196",
        "mode: trinary",
    ):
        assert line in text.splitlines()
    meta = read_map_yaml(files.yaml)
    assert meta.resolution_m == 0.05 and meta.origin == (-12.5, 3.25, 0.0)
    occ, _ = load_map(files.yaml)
    expected = np.where(g >= 65, 100, np.where((g >= 0) & (g <= 25), 0, -1))
    assert occ.tolist() == expected.tolist()
    assert read_pgm(files.pgm).shape == (7, 11)


def test_read_pgm_with_comments_and_errors(tmp_path: Path) -> None:
    p = tmp_path / "a.pgm"
    p.write_bytes(b"P5\n# made by hand\n3 2\n# another\n255\n" + bytes([0, 205, 254, 1, 2, 3]))
    assert read_pgm(p).tolist() == [[0, 205, 254], [1, 2, 3]]
    p.write_bytes(b"P2\n3 2\n255\n0 0 0 0 0 0\n")
    with pytest.raises(InputError, match="not a binary PGM"):
        read_pgm(p)
    p.write_bytes(b"P5\n3 2\n255\n" + bytes(4))
    with pytest.raises(InputError, match="4 pixel bytes, expected 6"):
        read_pgm(p)


def test_yaml_errors(tmp_path: Path) -> None:
    p = tmp_path / "m.yaml"
    p.write_text("image: m.pgm\nresolution: 0.05\n")
    with pytest.raises(InputError, match="missing key 'origin'"):
        read_map_yaml(p)
    p.write_text("image: m.pgm\nresolution: fine\norigin: [0, 0, 0]\n")
    with pytest.raises(InputError, match=r"m\.yaml:2: resolution"):
        read_map_yaml(p)


def test_png_round_trip_grey_and_rgb(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    grey = rng.integers(0, 256, size=(5, 9), dtype=np.uint8)
    rgb = rng.integers(0, 256, size=(4, 3, 3), dtype=np.uint8)
    assert read_png(write_png(tmp_path / "g.png", grey)).tolist() == grey.tolist()
    assert read_png(write_png(tmp_path / "c.png", rgb)).tolist() == rgb.tolist()
    data = encode_png(grey)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    # an independent decode of the IDAT stream: filter byte 0 then the pixels
    idat_len = int.from_bytes(data[33:37], "big")
    assert data[37:41] == b"IDAT"
    raw = zlib.decompress(data[41 : 41 + idat_len])
    assert raw[0] == 0 and raw[1:10] == grey[0].tobytes()
    corrupt = bytearray(data)
    corrupt[45] ^= 0xFF
    (tmp_path / "bad.png").write_bytes(bytes(corrupt))
    with pytest.raises(InputError, match="CRC error"):
        read_png(tmp_path / "bad.png")


def test_render_map_draws_path(tmp_path: Path) -> None:
    occ = np.full((40, 60), -1, dtype=np.int8)
    occ[10:30, 10:50] = 0
    occ[10, 10:50] = 100
    res, origin = 0.1, (-1.0, -2.0)
    path = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.5]])
    img = render_map(occ, res, origin, path)
    assert img.shape == (40, 60, 3)
    assert tuple(img[0, 0]) == (205, 205, 205)  # unknown
    # the wall row y index 10 -> image row 29; free -> white
    assert tuple(img[29, 30]) == (0, 0, 0)
    assert tuple(img[20, 45]) == (255, 255, 255)
    (c0, r0), (c1, r1), (c2, r2) = world_to_pixel(path, occ.shape, res, origin).astype(int)
    assert tuple(img[r0, c0]) == START_RGB
    assert tuple(img[r2, c2]) == END_RGB
    assert r1 == r0
    mid = (c0 + c1) // 2
    assert tuple(img[r0, mid]) == PATH_RGB  # the first segment is a straight row
    out = read_png(write_png(tmp_path / "map.png", img))
    assert out.tolist() == img.tolist()


def test_render_scale() -> None:
    occ = np.zeros((10, 20), dtype=np.int8)
    occ[0, 0] = 100
    path = np.array([[0.05, 0.05], [1.5, 0.05]])
    plain1 = render_map(occ, 0.1, (0.0, 0.0))
    plain3 = render_map(occ, 0.1, (0.0, 0.0), scale=3)
    assert plain3.shape == (30, 60, 3)
    assert np.array_equal(plain3, np.repeat(np.repeat(plain1, 3, axis=0), 3, axis=1))
    img3 = render_map(occ, 0.1, (0.0, 0.0), path, scale=3)
    # the path is drawn at the finer resolution: y = 0.05 m is pixel row 30 - 1.5 -> 28
    assert tuple(img3[28, 12]) == PATH_RGB
    assert tuple(img3[26, 12]) == (255, 255, 255)
    assert auto_scale((60, 80)) == 4 and auto_scale((2000, 100)) == 1
    assert auto_scale((200, 250)) == 2
    with pytest.raises(ValueError, match="scale"):
        render_map(occ, 0.1, (0.0, 0.0), scale=0)


def _reference_render(occ: np.ndarray, res: float, origin: tuple, path: np.ndarray, scale: int):
    """The whole-image definition of the picture (before it was rendered in bands)."""
    grid = occ[::-1]
    if scale > 1:
        grid = np.repeat(np.repeat(grid, scale, axis=0), scale, axis=1)
        res = res / scale
    known = grid >= 0
    grey = np.full(grid.shape, 205, dtype=np.uint8)
    grey[known] = np.round(255.0 - 2.55 * np.clip(grid[known], 0, 100)).astype(np.uint8)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    px = world_to_pixel(path, grid.shape, res, origin)
    seg = np.diff(px, axis=0)
    steps = np.maximum(np.ceil(np.max(np.abs(seg), axis=1) * 2.0).astype(np.int64), 1)
    idx = np.repeat(np.arange(seg.shape[0]), steps)
    frac = (np.arange(idx.size) - np.repeat(np.cumsum(steps) - steps, steps)) / np.repeat(
        steps, steps
    )
    pts = px[idx] + seg[idx] * frac[:, None]

    def paint(col: np.ndarray, row: np.ndarray, rgb: tuple) -> None:
        ok = (col >= 0) & (col < img.shape[1]) & (row >= 0) & (row < img.shape[0])
        img[row[ok], col[ok]] = rgb

    paint(np.floor(pts[:, 0]).astype(np.int64), np.floor(pts[:, 1]).astype(np.int64), PATH_RGB)
    for (c, r), rgb in ((px[0], START_RGB), (px[-1], END_RGB)):
        dc, dr = np.meshgrid(np.arange(-2, 3), np.arange(-2, 3))
        paint(
            (np.floor(c) + dc).astype(np.int64).ravel(),
            (np.floor(r) + dr).astype(np.int64).ravel(),
            rgb,
        )
    return img


@pytest.mark.parametrize("band_rows", [1, 4, 7, 256])
@pytest.mark.parametrize("scale", [1, 3])
def test_map_files_written_in_bands_are_the_whole_image(
    tmp_path: Path, band_rows: int, scale: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """map.png and map.pgm are rendered a band of rows at a time (bounded memory on a large
    map); the files are byte for byte those of the whole image, path marks across bands."""
    from carslam.io import mapfiles

    monkeypatch.setattr(mapfiles, "EXPORT_BAND_ROWS", band_rows)
    rng = np.random.default_rng(band_rows + scale)
    occ = rng.integers(-1, 101, size=(23, 31)).astype(np.int8)
    res, origin = 0.1, (-1.0, -0.5)
    # a path crossing many bands, leaving the image, with its end mark on a band border
    path = np.array([[-0.9, -0.4], [1.9, 1.6], [0.5, 2.5], [2.5, -3.0], [0.3, 1.0]])
    want = _reference_render(occ, res, origin, path, scale)
    mapfiles.write_map_png(tmp_path / "map.png", occ, res, origin, path, scale=scale)
    assert (tmp_path / "map.png").read_bytes() == encode_png(want)
    assert np.array_equal(render_map(occ, res, origin, path, scale=scale), want)
    write_map(tmp_path, occ, res, origin)
    h, w = occ.shape
    header = f"P5\n# carslam\n{w} {h}\n255\n".encode("ascii")
    assert (tmp_path / "map.pgm").read_bytes() == header + occupancy_to_pgm(occ).tobytes()
