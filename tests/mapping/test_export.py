"""The map export (TileMaps.occupancy_grid, OccupancyGrid.to_occupancy_int8) is computed tile by
tile and in row bands to keep its memory small; it must equal, bit for bit, the plain
definition over the dense grid."""

from __future__ import annotations

import numpy as np
import pytest

from carslam.mapping import grid as grid_module
from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import OccupancyGrid, TileMaps
from carslam.mapping.scanmatch import prepare_scan

from . import synth


def _reference_grid(maps: TileMaps, particle: int, threshold: float) -> OccupancyGrid:
    """The definition: the dense grid, cropped to the cells with visits, hits / visits."""
    cells, cx0, cy0 = maps.dense(particle)
    hits, visits = cells[..., kernels.HITS], cells[..., kernels.VISITS]
    known = visits > 0
    rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    v = visits[r0:r1, c0:c1]
    prob = np.full(v.shape, np.nan, dtype=np.float32)
    np.divide(hits[r0:r1, c0:c1], v, out=prob, where=v > 0)
    origin = ((cx0 + c0) * maps.res, (cy0 + r0) * maps.res)
    return OccupancyGrid(origin, maps.res, prob, threshold)


def _reference_int8(g: OccupancyGrid) -> np.ndarray:
    p = g.probability
    out = np.full(p.shape, -1, dtype=np.int8)
    known = np.isfinite(p)
    thr = min(max(g.occupied_threshold, 1e-6), 1.0 - 1e-6)
    v = p[known].astype(np.float64)
    scaled = np.where(v <= thr, 0.65 * v / thr, 0.65 + 0.35 * (v - thr) / (1.0 - thr))
    out[known] = np.clip(np.rint(scaled * 100.0), 0, 100).astype(np.int8)
    return out


def _maps(tile_cells: int, seed: int) -> TileMaps:
    rng = np.random.default_rng(seed)
    cfg = SlamConfig(tile_cells=tile_cells)
    maps = TileMaps(2, cfg.resolution_m, cfg.tile_cells, capacity=4)
    maps.ensure_covers(-6, -5, 6, 5, 2.0)  # more table than observed cells
    segs = synth.room_segments()
    for k, pose in enumerate(synth.drive(6, turn_rad=0.3)):
        scan = synth.make_scan(segs, pose, n_bins=200, max_range=4.0 + k, noise_m=0.01, rng=rng)
        prep = prepare_scan(scan, cfg)
        poses = pose + rng.normal(0.0, [0.02, 0.02, 0.01], (2, 3))
        maps.integrate(np.ascontiguousarray(poses), prep.origin, prep.ends, prep.is_hit)
    return maps


@pytest.mark.parametrize("tile_cells", [8, 16, 32])
@pytest.mark.parametrize("band_rows", [1, 7, 256])
def test_export_equals_the_dense_definition(
    tile_cells: int, band_rows: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(grid_module, "EXPORT_ROWS", band_rows)
    maps = _maps(tile_cells, tile_cells + band_rows)
    for p in range(2):
        got = maps.occupancy_grid(p, 0.3)
        want = _reference_grid(maps, p, 0.3)
        assert got.origin_xy_m == want.origin_xy_m
        assert got.resolution_m == want.resolution_m and got.occupied_threshold == 0.3
        assert got.probability.dtype == np.float32 and got.probability.flags.c_contiguous
        np.testing.assert_array_equal(got.probability, want.probability)  # NaN where unknown
        assert np.isnan(got.probability).any() and np.isfinite(got.probability).any()
        np.testing.assert_array_equal(got.to_occupancy_int8(), _reference_int8(want))
        # the crop is tight: every border row and column has a known cell
        known = np.isfinite(got.probability)
        assert known[0].any() and known[-1].any() and known[:, 0].any() and known[:, -1].any()


def test_export_of_an_unobserved_grid_is_empty() -> None:
    maps = TileMaps(1, 0.05, 16)
    assert maps.occupancy_grid(0).shape == (0, 0)  # no table at all
    maps.ensure_covers(-1, -1, 1, 1, 0.0)
    maps.tables[0, 0, 0] = 0  # a tile in the table, but no cell of it visited
    maps.recount()
    g = maps.occupancy_grid(0)
    assert g.shape == (0, 0) and g.origin_xy_m == (0.0, 0.0)
    assert g.to_occupancy_int8().shape == (0, 0)


def test_export_gives_free_tiles_back_and_they_work_again() -> None:
    """The export releases the pages of free tiles (madvise); reused, they start from zero."""
    import mmap

    maps = _maps(32, 5)
    maps.reindex(np.array([0, 0]))  # particle 1's private tiles become free
    free = maps.free_stack[: int(maps.free_top[0])].copy()
    assert free.size > 0
    maps.tiles[free] = 7.0  # garbage in free tiles (as after earlier use)
    released = maps.pool.release(free)
    if hasattr(mmap, "MADV_DONTNEED") and maps.pool._mm is not None:
        assert released >= maps.tile_bytes  # whole pages of at least one run of free tiles
        assert not maps.tiles[free].any()  # private anonymous pages read back as zeros
    before = maps.occupancy_grid(0).probability.copy()
    rng = np.random.default_rng(1)
    cfg = SlamConfig(tile_cells=32)
    scan = synth.make_scan(synth.room_segments(), np.array([0.5, 0.2, 0.3]), n_bins=120, rng=rng)
    prep = prepare_scan(scan, cfg)
    maps.integrate(
        np.array([[0.5, 0.2, 0.3], [0.5, 0.2, 0.3]]), prep.origin, prep.ends, prep.is_hit
    )
    a, b = maps.occupancy_grid(0), maps.occupancy_grid(1)
    np.testing.assert_array_equal(a.probability, b.probability)  # same history, same map
    assert a.probability.shape >= before.shape


@pytest.mark.parametrize("tile_cells", [8, 16, 32])
def test_int8_export_equals_the_float_grid_converted(tile_cells: int) -> None:
    """``occupancy_int8`` (what ``carslam map`` writes, without the float32 grid) is the
    float32 export converted, cell for cell, with the same origin."""
    maps = _maps(tile_cells, 3 * tile_cells)
    for p in range(2):
        g = maps.occupancy_grid(p, 0.3)
        occ, origin = maps.occupancy_int8(p, 0.3)
        assert origin == g.origin_xy_m
        assert occ.dtype == np.int8
        np.testing.assert_array_equal(occ, _reference_int8(g))
        assert (occ == -1).any() and (occ >= 0).any()
    empty = TileMaps(1, 0.05, tile_cells)
    occ, origin = empty.occupancy_int8(0)
    assert occ.shape == (0, 0) and origin == (0.0, 0.0)


def test_int8_export_releasing_the_tiles_gives_the_same_map_and_empties_the_maps() -> None:
    """At the end of a run the export may give each tile back as it goes: the same map, and
    nothing is left in use afterwards."""
    want, origin = _maps(16, 4).occupancy_int8(1, 0.3)
    maps = _maps(16, 4)
    got, got_origin = maps.occupancy_int8(1, 0.3, release_tiles=True)
    np.testing.assert_array_equal(got, want)
    assert got_origin == origin and maps.tiles_in_use == 0
