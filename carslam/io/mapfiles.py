"""Map files: ROS ``map_server`` maps (``map.pgm`` + ``map.yaml``) and PNG pictures.

Occupancy input is the SLAM grid's ``to_occupancy_int8()`` form: ``-1`` unknown, ``0..100``
occupancy probability in percent, row 0 = the *lowest* y (the ``nav_msgs/OccupancyGrid``
convention), with ``origin_xy_m`` the world position of the lower-left corner of cell (0, 0).

ROS map_server (http://wiki.ros.org/map_server, "Map format"):

- ``map.pgm`` is a binary PGM (``P5``, maxval 255), row 0 = the *top* (highest y).  Written
  trinary as ``map_saver`` does: occupancy ``>= 65`` -> 0 (black, occupied), ``0..25`` -> 254
  (white, free), everything else and unknown -> 205 (grey).
- ``map.yaml``: ``image``, ``resolution`` (m/pixel), ``origin [x, y, yaw]`` (the lower-left
  pixel's pose; yaw 0), ``negate 0``, ``occupied_thresh 0.65``, ``free_thresh 0.196``,
  ``mode trinary``.  ``map_server`` reads pixel ``p`` as occupancy ``(255 - p) / 255``:
  ``> 0.65`` occupied, ``< 0.196`` free, else unknown, so 0 / 254 / 205 load back as
  100 / 0 / -1.

PNG (ISO/IEC 15948, RFC 2083): 8-bit greyscale or RGB, one IDAT chunk, filter type 0 on every
row, deflated with :mod:`zlib` — no imaging library needed.  :func:`render_map` paints the
occupancy in shades of grey (unknown mid-grey) and draws a path in colour; :func:`read_png`
reads back the files :func:`write_png` writes (8-bit, non-interlaced, filter 0).
"""

from __future__ import annotations

import io
import math
import struct
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError

U8 = npt.NDArray[np.uint8]
I8 = npt.NDArray[np.int8]

PGM_FREE = 254
PGM_OCCUPIED = 0
PGM_UNKNOWN = 205
#: map_saver's thresholds on the 0..100 occupancy (percent)
SAVE_OCCUPIED_MIN = 65
SAVE_FREE_MAX = 25
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196

#: uncompressed PNG bytes deflated at a time
PNG_BAND_BYTES = 1 << 18
#: map rows converted at a time when a map is written (bounds the temporaries)
EXPORT_BAND_ROWS = 256
PATH_RGB = (220, 30, 30)
START_RGB = (0, 170, 0)
END_RGB = (30, 60, 230)


def _check_grid(occ: npt.ArrayLike) -> I8:
    a = np.asarray(occ)
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"occupancy grid must be a non-empty 2-D array, got shape {a.shape}")
    return a.astype(np.int8, copy=False)


def occupancy_to_pgm(occ: npt.ArrayLike) -> U8:
    """Trinary PGM pixels (row 0 = top) of an occupancy grid (row 0 = lowest y)."""
    grid = _check_grid(occ)
    img = np.full(grid.shape, PGM_UNKNOWN, dtype=np.uint8)
    img[grid >= SAVE_OCCUPIED_MIN] = PGM_OCCUPIED
    img[(grid >= 0) & (grid <= SAVE_FREE_MAX)] = PGM_FREE
    return np.ascontiguousarray(img[::-1])


def _pgm_bands(grid: I8, rows: int) -> Iterator[U8]:
    """:func:`occupancy_to_pgm` of ``grid`` in bands of ``rows`` image rows, top first."""
    h = grid.shape[0]
    for top in range(0, h, rows):
        # image rows top .. top + rows are grid rows h - 1 - top down to h - top - rows
        yield occupancy_to_pgm(grid[max(h - top - rows, 0) : h - top])


def pgm_to_occupancy(
    img: U8,
    *,
    negate: bool = False,
    occupied_thresh: float = OCCUPIED_THRESH,
    free_thresh: float = FREE_THRESH,
) -> I8:
    """map_server's trinary reading of PGM pixels: ``100`` / ``0`` / ``-1``, row 0 = lowest y."""
    p = np.asarray(img, dtype=np.float64)
    occ_prob = p / 255.0 if negate else (255.0 - p) / 255.0
    out = np.full(p.shape, -1, dtype=np.int8)
    out[occ_prob > occupied_thresh] = 100
    out[occ_prob < free_thresh] = 0
    return np.ascontiguousarray(out[::-1])


def write_pgm(path: str | Path, img: U8) -> Path:
    """Binary PGM (P5, maxval 255)."""
    a = np.asarray(img, dtype=np.uint8)
    if a.ndim != 2:
        raise ValueError(f"PGM image must be 2-D, got shape {a.shape}")
    h, w = a.shape
    return _write_pgm_rows(
        path, w, h, (a[r : r + EXPORT_BAND_ROWS] for r in range(0, h, EXPORT_BAND_ROWS))
    )


def _write_pgm_rows(path: str | Path, w: int, h: int, bands: Iterable[U8]) -> Path:
    p = Path(path)
    with p.open("wb") as fh:
        fh.write(f"P5\n# carslam\n{w} {h}\n255\n".encode("ascii"))
        for band in bands:
            fh.write(np.ascontiguousarray(band, dtype=np.uint8).tobytes())
    return p


def read_pgm(path: str | Path) -> U8:
    """Read a binary PGM (P5, maxval <= 255, ``#`` comments allowed in the header)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"{p}: cannot read the PGM: {exc}") from None
    fields: list[bytes] = []
    pos = 0
    while len(fields) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if pos >= len(data):
            raise InputError(f"{p}: PGM header ends early")
        if data[pos : pos + 1] == b"#":
            end = data.find(b"\n", pos)
            pos = len(data) if end < 0 else end + 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        fields.append(data[start:pos])
    pos += 1  # the single whitespace after maxval
    if fields[0] != b"P5":
        raise InputError(f"{p}: not a binary PGM (magic {fields[0]!r}, expected b'P5')")
    try:
        w, h, maxval = (int(f) for f in fields[1:4])
    except ValueError:
        raise InputError(f"{p}: PGM header has a non-integer size or maxval") from None
    if w <= 0 or h <= 0 or not 0 < maxval <= 255:
        raise InputError(f"{p}: unsupported PGM size {w}x{h} / maxval {maxval}")
    body = data[pos : pos + w * h]
    if len(body) != w * h:
        raise InputError(f"{p}: PGM has {len(body)} pixel bytes, expected {w * h}")
    return np.frombuffer(body, dtype=np.uint8).reshape(h, w).copy()


@dataclass(frozen=True)
class MapMetadata:
    """The fields of a map_server ``map.yaml``."""

    image: str
    resolution_m: float
    origin: tuple[float, float, float]
    negate: int = 0
    occupied_thresh: float = OCCUPIED_THRESH
    free_thresh: float = FREE_THRESH
    mode: str = "trinary"


def write_map_yaml(path: str | Path, meta: MapMetadata) -> Path:
    p = Path(path)
    ox, oy, oyaw = meta.origin
    p.write_text(
        f"image: {meta.image}\n"
        f"resolution: {meta.resolution_m!r}\n"
        f"origin: [{ox!r}, {oy!r}, {oyaw!r}]\n"
        f"negate: {meta.negate}\n"
        f"occupied_thresh: {meta.occupied_thresh}\n"
        f"free_thresh: {meta.free_thresh}\n"
        f"mode: {meta.mode}\n",
        encoding="utf-8",
    )
    return p


def read_map_yaml(path: str | Path) -> MapMetadata:
    """Parse the flat ``key: value`` map_server YAML (no YAML library needed)."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise InputError(f"{p}: cannot read the map YAML: {exc}") from None
    values: dict[str, tuple[int, str]] = {}
    for line_no, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise InputError(f"{p}:{line_no}: expected 'key: value', got {raw!r}")
        values[key.strip()] = (line_no, value.strip())

    def get(key: str) -> tuple[int, str]:
        if key not in values:
            raise InputError(f"{p}: missing key {key!r}")
        return values[key]

    def num(key: str, default: float | None = None) -> float:
        if default is not None and key not in values:
            return default
        line_no, text = get(key)
        try:
            return float(text)
        except ValueError:
            raise InputError(f"{p}:{line_no}: {key} {text!r} is not a number") from None

    line_no, origin_text = get("origin")
    try:
        origin = tuple(float(v) for v in origin_text.strip("[]").split(","))
    except ValueError:
        raise InputError(f"{p}:{line_no}: origin {origin_text!r} is not [x, y, yaw]") from None
    if len(origin) != 3:
        raise InputError(f"{p}:{line_no}: origin {origin_text!r} is not [x, y, yaw]")
    image = get("image")[1].strip("'\"")
    return MapMetadata(
        image=image,
        resolution_m=num("resolution"),
        origin=(origin[0], origin[1], origin[2]),
        negate=int(num("negate", 0.0)),
        occupied_thresh=num("occupied_thresh", OCCUPIED_THRESH),
        free_thresh=num("free_thresh", FREE_THRESH),
        mode=values.get("mode", (0, "trinary"))[1],
    )


@dataclass(frozen=True)
class MapFiles:
    pgm: Path
    yaml: Path


def write_map(
    out_dir: str | Path,
    occ: npt.ArrayLike,
    resolution_m: float,
    origin_xy_m: Sequence[float],
    *,
    name: str = "map",
) -> MapFiles:
    """Write ``<name>.pgm`` + ``<name>.yaml`` (ROS map_server, trinary) into ``out_dir``."""
    if not (resolution_m > 0 and math.isfinite(resolution_m)):
        raise ValueError(f"resolution_m must be positive, got {resolution_m}")
    d = Path(out_dir)
    grid = _check_grid(occ)
    h, w = grid.shape
    # in bands of rows: the temporaries stay small on a large map (the same bytes)
    pgm = _write_pgm_rows(d / f"{name}.pgm", w, h, _pgm_bands(grid, EXPORT_BAND_ROWS))
    meta = MapMetadata(
        image=pgm.name,
        resolution_m=float(resolution_m),
        origin=(float(origin_xy_m[0]), float(origin_xy_m[1]), 0.0),
    )
    return MapFiles(pgm=pgm, yaml=write_map_yaml(d / f"{name}.yaml", meta))


def load_map(yaml_path: str | Path) -> tuple[I8, MapMetadata]:
    """``(occupancy (row 0 = lowest y; 100/0/-1), metadata)`` of a map_server map."""
    meta = read_map_yaml(yaml_path)
    img = read_pgm(Path(yaml_path).parent / meta.image)
    occ = pgm_to_occupancy(
        img,
        negate=bool(meta.negate),
        occupied_thresh=meta.occupied_thresh,
        free_thresh=meta.free_thresh,
    )
    return occ, meta


# -- PNG ------------------------------------------------------------------------------------


def _chunk(kind: bytes, body: bytes) -> bytes:
    crc = zlib.crc32(kind + body) & 0xFFFFFFFF
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)


def encode_png(img: npt.ArrayLike) -> bytes:
    """PNG bytes of an (h, w) greyscale or (h, w, 3) RGB uint8 image."""
    a = np.ascontiguousarray(np.asarray(img, dtype=np.uint8))
    if a.ndim == 2:
        color_type, channels = 0, 1
    elif a.ndim == 3 and a.shape[2] == 3:
        color_type, channels = 2, 3
    else:
        raise ValueError(f"PNG image must be (h, w) or (h, w, 3), got shape {a.shape}")
    h, w = a.shape[:2]
    if h == 0 or w == 0:
        raise ValueError("PNG image must not be empty")
    band = max(1, PNG_BAND_BYTES // (w * channels + 1))
    return _encode_png_bands(w, h, color_type, (a[lo : lo + band] for lo in range(0, h, band)))


def _encode_png_bands(w: int, h: int, color_type: int, bands: Iterable[U8]) -> bytes:
    """PNG bytes of an image given as consecutive bands of rows (any band heights)."""
    buf = io.BytesIO()
    _write_png_bands(buf, w, h, color_type, bands)
    return buf.getvalue()


def _write_png_bands(fh: BinaryIO, w: int, h: int, color_type: int, bands: Iterable[U8]) -> None:
    """Write a PNG to the seekable ``fh``: one IDAT chunk streamed as it is deflated (its
    length is written once known), so not even the compressed image is held in memory."""
    channels = 3 if color_type == 2 else 1
    ihdr = struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0)
    fh.write(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr))
    start = fh.tell()
    fh.write(b"\0\0\0\0IDAT")
    crc = zlib.crc32(b"IDAT")
    length = 0
    # the scanlines (filter byte 0 = None + pixels) are deflated in bands of rows, so no copy
    # of the whole image is made; deflate's output does not depend on how its input is split
    deflate = zlib.compressobj(6)

    def put(data: bytes) -> None:
        nonlocal crc, length
        fh.write(data)
        crc = zlib.crc32(data, crc)
        length += len(data)

    for block in bands:
        rows = block.reshape(block.shape[0], w * channels)
        raw = np.empty((rows.shape[0], w * channels + 1), dtype=np.uint8)
        raw[:, 0] = 0  # filter type None
        raw[:, 1:] = rows
        put(deflate.compress(raw.tobytes()))
    put(deflate.flush())
    fh.write(struct.pack(">I", crc & 0xFFFFFFFF))
    end = fh.tell()
    fh.seek(start)
    fh.write(struct.pack(">I", length))
    fh.seek(end)
    fh.write(_chunk(b"IEND", b""))


def write_png(path: str | Path, img: npt.ArrayLike) -> Path:
    p = Path(path)
    p.write_bytes(encode_png(img))
    return p


def read_png(path: str | Path) -> U8:
    """Read an 8-bit, non-interlaced grey/RGB PNG whose rows all use filter 0 (our own files)."""
    p = Path(path)
    data = p.read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise InputError(f"{p}: not a PNG file")
    pos, idat, header = 8, b"", b""
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise InputError(f"{p}: CRC error in chunk {kind!r}")
        if kind == b"IHDR":
            header = body
        elif kind == b"IDAT":
            idat += body
        elif kind == b"IEND":
            break
        pos += 12 + length
    if len(header) != 13:
        raise InputError(f"{p}: PNG without a valid IHDR chunk")
    w, h, depth, color_type, _comp, _filt, interlace = struct.unpack(">IIBBBBB", header)
    channels = {0: 1, 2: 3}.get(color_type)
    if depth != 8 or channels is None or interlace:
        raise InputError(f"{p}: only 8-bit non-interlaced grey/RGB PNGs are supported")
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(h, w * channels + 1)
    if np.any(raw[:, 0] != 0):
        raise InputError(f"{p}: only PNG filter type 0 is supported")
    img = raw[:, 1:].reshape((h, w, channels) if channels == 3 else (h, w))
    return img.copy()


def world_to_pixel(
    xy_m: npt.ArrayLike, shape: tuple[int, int], resolution_m: float, origin_xy_m: Sequence[float]
) -> npt.NDArray[np.float64]:
    """(n, 2) world points -> (n, 2) image (col, row) of an image with row 0 = top."""
    pts = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    col = (pts[:, 0] - origin_xy_m[0]) / resolution_m
    row = shape[0] - (pts[:, 1] - origin_xy_m[1]) / resolution_m
    return np.column_stack([col, row])


def _paint(img: U8, col: npt.NDArray[np.int64], row: npt.NDArray[np.int64], rgb: tuple) -> None:
    ok = (col >= 0) & (col < img.shape[1]) & (row >= 0) & (row < img.shape[0])
    img[row[ok], col[ok]] = rgb


def render_map(
    occ: npt.ArrayLike,
    resolution_m: float,
    origin_xy_m: Sequence[float],
    path_xy_m: npt.ArrayLike | None = None,
    *,
    scale: int = 1,
) -> U8:
    """(h, w, 3) RGB picture: occupancy in grey (white free, black occupied, unknown grey),
    ``path_xy_m`` (n, 2) drawn as a red line with a green start and a blue end mark.  Each
    cell becomes ``scale`` x ``scale`` pixels."""
    grid = _check_grid(occ)
    marks = _path_marks(grid.shape, resolution_m, origin_xy_m, path_xy_m, scale)
    return _render_rows(grid, 0, grid.shape[0] * scale, scale, marks)


#: ``(col, row, rgb)`` pixels of the path, in painting order (later ones paint over)
_Marks = list[tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], tuple[int, int, int]]]


def _path_marks(
    shape: tuple[int, ...],
    resolution_m: float,
    origin_xy_m: Sequence[float],
    path_xy_m: npt.ArrayLike | None,
    scale: int,
) -> _Marks:
    """The pixels :func:`render_map` paints for the path (image of ``shape`` x ``scale``)."""
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    if path_xy_m is None:
        return []
    size = (int(shape[0]) * scale, int(shape[1]) * scale)
    px = world_to_pixel(path_xy_m, size, resolution_m / scale, origin_xy_m)
    px = px[np.all(np.isfinite(px), axis=1)]
    if px.shape[0] == 0:
        return []
    if px.shape[0] > 1:
        seg = np.diff(px, axis=0)
        steps = np.maximum(np.ceil(np.max(np.abs(seg), axis=1) * 2.0).astype(np.int64), 1)
        idx = np.repeat(np.arange(seg.shape[0]), steps)
        frac = (np.arange(idx.size) - np.repeat(np.cumsum(steps) - steps, steps)) / np.repeat(
            steps, steps
        )
        pts = px[idx] + seg[idx] * frac[:, None]
    else:
        pts = px
    marks: _Marks = [
        (np.floor(pts[:, 0]).astype(np.int64), np.floor(pts[:, 1]).astype(np.int64), PATH_RGB)
    ]
    for (c, r), rgb in ((px[0], START_RGB), (px[-1], END_RGB)):
        dc, dr = np.meshgrid(np.arange(-2, 3), np.arange(-2, 3))
        marks.append(((math.floor(c) + dc).ravel(), (math.floor(r) + dr).ravel(), rgb))
    return marks


def _render_rows(grid: I8, top: int, bottom: int, scale: int, marks: _Marks) -> U8:
    """Image rows ``top .. bottom`` of :func:`render_map` (row 0 = top = the highest y);
    ``top`` and ``bottom`` are multiples of ``scale`` or the image height."""
    h = grid.shape[0]
    g0, g1 = top // scale, -(-bottom // scale)  # the image's grid rows, counted from the top
    band = grid[h - g1 : h - g0][::-1]
    if scale > 1:
        band = np.repeat(np.repeat(band, scale, axis=0), scale, axis=1)
        band = band[top - g0 * scale : bottom - g0 * scale]
    known = band >= 0
    grey = np.full(band.shape, PGM_UNKNOWN, dtype=np.uint8)
    grey[known] = np.round(255.0 - 2.55 * np.clip(band[known], 0, 100)).astype(np.uint8)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    for col, row, rgb in marks:
        sel = (row >= top) & (row < bottom)
        _paint(img, col[sel], row[sel] - top, rgb)
    return img


def auto_scale(shape: tuple[int, ...], min_pixels: int = 600, max_scale: int = 4) -> int:
    """Integer upscaling that makes a small map at least ``min_pixels`` on its longer side."""
    longest = max(int(shape[0]), int(shape[1]), 1)
    return int(min(max_scale, max(1, min_pixels // longest)))


def write_map_png(
    path: str | Path,
    occ: npt.ArrayLike,
    resolution_m: float,
    origin_xy_m: Sequence[float],
    path_xy_m: npt.ArrayLike | None = None,
    *,
    scale: int | None = None,
) -> Path:
    """:func:`render_map` as PNG; ``scale`` None upscales small maps (:func:`auto_scale`).

    Rendered and deflated in bands of rows, so a large map costs a band, not three bytes a
    cell (the file is the same as ``write_png(path, render_map(...))``)."""
    grid = _check_grid(occ)
    s = auto_scale(grid.shape) if scale is None else scale
    marks = _path_marks(grid.shape, resolution_m, origin_xy_m, path_xy_m, s)
    h, w = grid.shape[0] * s, grid.shape[1] * s
    rows = max(s, EXPORT_BAND_ROWS // s * s)
    bands = (_render_rows(grid, top, min(top + rows, h), s, marks) for top in range(0, h, rows))
    p = Path(path)
    with p.open("wb") as fh:
        _write_png_bands(fh, w, h, 2, bands)
    return p
