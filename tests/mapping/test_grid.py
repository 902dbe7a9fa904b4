"""Copy-on-write tile grids: isolation between particles, real sharing, growth, export."""

from __future__ import annotations

import numpy as np
import pytest

from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import OccupancyGrid, TileMaps
from carslam.mapping.scanmatch import prepare_scan

from . import synth

CFG = SlamConfig(tile_cells=16)


def _scan(pose: np.ndarray, n_bins: int = 180):
    return prepare_scan(synth.make_scan(synth.room_segments(), pose, n_bins=n_bins), CFG)


def _maps(n: int) -> TileMaps:
    maps = TileMaps(n, CFG.resolution_m, CFG.tile_cells, capacity=8)
    maps.ensure_covers(-5, -4, 5, 4, 0.5)
    return maps


def test_writing_one_particle_never_changes_another() -> None:
    maps = _maps(3)
    prep = _scan(np.zeros(3))
    maps.integrate(np.zeros((1, 3)), prep.origin, prep.ends, prep.is_hit, rows=np.array([0]))
    maps.share_from(0)
    before = [maps.dense(p)[0].copy() for p in range(3)]
    prep2 = _scan(np.array([0.5, -1.0, 1.0]))
    maps.integrate(
        np.array([[0.5, -1.0, 1.0]]), prep2.origin, prep2.ends, prep2.is_hit, rows=np.array([1])
    )
    np.testing.assert_array_equal(maps.dense(0)[0], before[0])
    np.testing.assert_array_equal(maps.dense(2)[0], before[2])
    assert not np.array_equal(maps.dense(1)[0], before[1])


def test_shared_tiles_are_really_shared() -> None:
    maps = _maps(30)
    prep = _scan(np.zeros(3))
    maps.integrate(np.zeros((1, 3)), prep.origin, prep.ends, prep.is_hit, rows=np.array([0]))
    one_map = maps.tiles_in_use
    maps.share_from(0)
    # 30 particles, the memory of one map: every table points at the same tiles
    assert maps.tiles_in_use == one_map
    assert np.all(maps.tables == maps.tables[0])
    assert maps.refcount[maps.tables[0][maps.tables[0] >= 0]].min() == 30
    # one particle writes: only the tiles it touched are copied
    prep2 = _scan(np.array([3.0, 2.0, 0.0]), n_bins=20)
    maps.integrate(
        np.array([[3.0, 2.0, 0.0]]), prep2.origin, prep2.ends, prep2.is_hit, rows=np.array([5])
    )
    changed = int((maps.tables[5] != maps.tables[0]).sum())
    assert 0 < changed < one_map
    assert maps.tiles_in_use == one_map + changed  # each copied or new tile, once
    assert maps.bytes_in_use() < 2 * one_map * maps.tile_bytes + maps.tables.nbytes


def test_reindex_frees_dead_tiles() -> None:
    maps = _maps(4)
    for p in range(4):
        pose = np.array([p * 0.3 - 1.0, 0.0, 0.2 * p])
        prep = _scan(pose)
        maps.integrate(pose[None, :], prep.origin, prep.ends, prep.is_hit, rows=np.array([p]))
    used = maps.tiles_in_use
    keep = maps.dense(2)[0].copy()
    maps.reindex(np.array([2, 2, 2, 2]))
    assert maps.tiles_in_use == (maps.tables[0] >= 0).sum() < used
    for p in range(4):
        np.testing.assert_array_equal(maps.dense(p)[0], keep)
    # freed tiles are reused before the pool grows
    cap = maps.capacity
    prep = _scan(np.array([-1.0, 1.0, 0.0]))
    maps.integrate(
        np.array([[-1.0, 1.0, 0.0]]), prep.origin, prep.ends, prep.is_hit, rows=np.array([0])
    )
    assert maps.capacity == cap


def test_growth_keeps_cells_in_place() -> None:
    maps = TileMaps(2, CFG.resolution_m, CFG.tile_cells, capacity=4)
    maps.ensure_covers(-1, -1, 1, 1, 0.0)
    prep = _scan(np.zeros(3), n_bins=90)
    # the grid is smaller than the room: beams outside it are clipped
    maps.integrate(np.zeros((2, 3)), prep.origin, prep.ends, prep.is_hit)
    g_small = maps.occupancy_grid(0)
    assert maps.ensure_covers(-6, -5, 6, 5, 1.0)
    assert not maps.ensure_covers(-2, -2, 2, 2, 1.0)
    g_big = maps.occupancy_grid(0)
    np.testing.assert_array_equal(g_small.probability, g_big.probability)
    assert g_small.origin_xy_m == g_big.origin_xy_m
    prep = _scan(np.zeros(3), n_bins=90)
    maps.integrate(np.zeros((2, 3)), prep.origin, prep.ends, prep.is_hit)
    g = maps.occupancy_grid(1)
    assert g.width_m > 7.5 and g.height_m > 5.5  # now the walls at +-4 m / +-3 m are in


def test_occupancy_grid_export_conventions() -> None:
    maps = _maps(1)
    pose = np.array([0.0, 0.0, 0.0])
    prep = _scan(pose, n_bins=720)
    maps.integrate(pose[None, :], prep.origin, prep.ends, prep.is_hit)
    g = maps.occupancy_grid(0)
    data = g.to_occupancy_int8()
    assert data.dtype == np.int8 and set(np.unique(data)) <= set(range(-1, 101))
    # the wall at y = -3 m is in a low row, the wall at y = +3 m in a high row (row 0 = lowest y)
    r_low, c = g.cell_of(0.5, -3.0 + 1e-3)
    r_high, _ = g.cell_of(0.5, 3.0 + 1e-3)
    assert r_low < r_high
    assert data[r_low, c] == 100 and max(data[r_high, c], data[r_high - 1, c]) == 100
    r_free, c_free = g.cell_of(0.5, 0.0)
    assert data[r_free, c_free] == 0
    tri = g.to_trinary_int8()
    assert set(np.unique(tri)) <= {-1, 0, 100}
    # the int8 form puts the filter's wall threshold on map_server's occupied_thresh (65)
    walls = g.probability > g.occupied_threshold
    assert np.all(data[walls] >= 65) and np.all(data[np.isfinite(g.probability) & ~walls] <= 65)
    np.testing.assert_array_equal(data == -1, ~np.isfinite(g.probability))
    empty = TileMaps(1, 0.05, 16).occupancy_grid(0)
    assert empty.shape == (0, 0)
    assert isinstance(g, OccupancyGrid)


def test_tile_size_must_be_power_of_two() -> None:
    with pytest.raises(ValueError, match="power of two"):
        TileMaps(1, 0.05, 24)
    assert kernels.N_CHANNELS == 4
