"""Memory behaviour of the map storage: the tile pool grows in place, the trajectory tree is
compact and equivalent to the plain parent-pointer definition."""

from __future__ import annotations

import numpy as np
import pytest

from carslam.mapping.grid import TilePool
from carslam.mapping.tree import TrajectoryTree


def test_pool_grows_keeping_tiles_and_zeroing_new_ones() -> None:
    pool = TilePool(4, 4, 8)
    pool.array[3] = 7.0
    pool.array[0, 1, 2, 3] = -1.5
    grown = pool.grow(50)
    assert grown.shape == (50, 4, 8, 8)
    assert grown.dtype == np.float32 and grown.flags.c_contiguous and grown.flags.writeable
    assert np.all(grown[3] == 7.0) and grown[0, 1, 2, 3] == -1.5
    assert not grown[4:].any()
    assert pool.resized_in_place + pool.copied == 1


def test_pool_grows_in_place_without_a_copy_on_linux() -> None:
    import mmap
    import sys

    if not sys.platform.startswith("linux") or not hasattr(mmap, "MAP_PRIVATE"):
        pytest.skip("mremap is Linux-only")
    pool = TilePool(8, 4, 32)
    pool.array[:] = 1.0
    pool.grow(4096)
    assert pool.resized_in_place == 1 and pool.copied == 0
    assert np.all(pool.array[:8] == 1.0) and not pool.array[8:].any()


def test_pool_falls_back_to_copying_while_a_view_is_held() -> None:
    pool = TilePool(4, 4, 8)
    pool.array[1] = 3.0
    held = pool.array[:2]  # a view of the old storage pins it
    pool.grow(40)
    assert pool.copied == 1
    assert np.all(pool.array[1] == 3.0) and not pool.array[4:].any()
    assert np.all(held[1] == 3.0)  # the old view stays valid


def _reference_paths(
    steps: list[tuple[int, np.ndarray, np.ndarray]], node: int
) -> list[tuple[int, np.ndarray]]:
    """Path by the definition: follow parents from the newest step, no pruning."""
    out = []
    k = node
    for source, parents, poses in reversed(steps):
        out.append((source, poses[k]))
        k = int(parents[k])
    return out[::-1]


@pytest.mark.parametrize("seed", range(6))
def test_tree_paths_survive_pruning_and_growth(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tree = TrajectoryTree(capacity=2)  # forces many regrowths
    n = int(rng.integers(1, 9))
    steps = [(0, np.full(n, -1), rng.normal(size=(n, 3)))]
    tree.add(*steps[0])
    for s in range(1, 80):
        m = int(rng.integers(1, 9))
        if rng.random() < 0.3:
            parents = np.full(m, int(rng.integers(0, n)))
        else:
            parents = rng.integers(0, n, size=m)
        poses = rng.normal(size=(m, 3))
        steps.append((3 * s, parents, poses))
        tree.add(3 * s, parents, poses)
        tree.prune()
        n = m
        for k in range(n):
            got = tree.path(k)
            want = _reference_paths(steps, k)
            assert [i for i, _ in got] == [i for i, _ in want]
            for (_, a), (_, b) in zip(got, want, strict=True):
                np.testing.assert_array_equal(a, b)
    # pruned: far fewer nodes than were added once ancestries coalesce
    assert tree.nodes < sum(p.shape[0] for _, p, _ in steps)
    idx, poses = tree.path_arrays(0)
    assert idx.shape == (80,) and poses.shape == (80, 3)


def test_tree_is_compact() -> None:
    tree = TrajectoryTree()
    for s in range(5000):
        tree.add(s, np.zeros(1, dtype=np.int64) if s else np.full(1, -1), np.zeros((1, 3)))
    assert tree.nodes == 5000
    assert tree.nbytes() < 5000 * 80  # ~44 bytes per single-node step plus growth slack


def test_tree_rejects_bad_parents() -> None:
    tree = TrajectoryTree()
    tree.add(0, np.full(2, -1), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="parent index out of range"):
        tree.add(1, np.array([0, 2]), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="parents for"):
        tree.add(1, np.array([0, 1]), np.zeros((3, 3)))


def test_lean_export_equals_the_dense_definition() -> None:
    from carslam.mapping import kernels
    from carslam.mapping.config import SlamConfig
    from carslam.mapping.grid import TileMaps
    from carslam.mapping.scanmatch import prepare_scan

    from . import synth

    cfg = SlamConfig(tile_cells=8)
    maps = TileMaps(2, cfg.resolution_m, cfg.tile_cells, capacity=2)  # grows mid-scan
    maps.ensure_covers(-12, -9, 12, 9, 1.0)  # far larger than the observed room
    rng = np.random.default_rng(5)
    for k in range(3):
        pose = np.array([0.3 * k, -0.2 * k, 0.1 * k])
        scan = synth.make_scan(synth.room_segments(), pose, n_bins=90, noise_m=0.01, rng=rng)
        prep = prepare_scan(scan, cfg)
        poses = np.vstack([pose, pose + 0.02])
        maps.integrate(poses, prep.origin, prep.ends, prep.is_hit)
    assert maps.pool.resized_in_place + maps.pool.copied == maps.pool_grown > 0
    for p in range(2):
        grid = maps.occupancy_grid(p)
        cells, cx0, cy0 = maps.dense(p)
        visits, hits = cells[..., kernels.VISITS], cells[..., kernels.HITS]
        rows = np.flatnonzero((visits > 0).any(axis=1))
        cols = np.flatnonzero((visits > 0).any(axis=0))
        v = visits[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
        h = hits[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
        want = np.where(v > 0, h / np.where(v > 0, v, 1.0), np.nan).astype(np.float32)
        np.testing.assert_array_equal(grid.probability, want)
        assert grid.origin_xy_m == (
            (cx0 + cols[0]) * cfg.resolution_m,
            (cy0 + rows[0]) * cfg.resolution_m,
        )
        assert grid.shape[0] < maps.tables.shape[1] * 8  # cropped, not the whole table
