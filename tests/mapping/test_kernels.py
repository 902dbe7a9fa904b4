"""Every kernel against its pure-Python twin, on random inputs and edge cases."""

from __future__ import annotations

import dataclasses
import math
import re
from types import FunctionType

import numpy as np
import pytest

from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import TileMaps
from carslam.mapping.scanmatch import matcher_params, prepare_scan
from carslam.sensor.types import BinStatus

from . import synth


def _built_maps(n_particles: int = 3, tile_cells: int = 16, n_scans: int = 6, seed: int = 0):
    """Grids of a few particles that saw the synthetic room from slightly different poses."""
    rng = np.random.default_rng(seed)
    cfg = SlamConfig(tile_cells=tile_cells, match_beam_skip=2)
    maps = TileMaps(n_particles, cfg.resolution_m, cfg.tile_cells, capacity=4)
    segs = synth.room_segments()
    truth = synth.drive(n_scans, turn_rad=0.05)
    maps.ensure_covers(-5, -4, 5, 4, 1.0)
    for k in range(n_scans):
        scan = synth.make_scan(segs, truth[k], n_bins=120, noise_m=0.01, rng=rng)
        prep = prepare_scan(scan, cfg)
        poses = truth[k] + rng.normal(0.0, [0.01, 0.01, 0.005], (n_particles, 3))
        maps.integrate(np.ascontiguousarray(poses), prep.origin, prep.ends, prep.is_hit)
    return cfg, maps, segs, truth


def test_integrate_matches_dense_twin() -> None:
    rng = np.random.default_rng(3)
    cfg = SlamConfig(tile_cells=8)
    maps = TileMaps(2, cfg.resolution_m, cfg.tile_cells, capacity=2)
    maps.ensure_covers(-5, -4, 5, 4, 0.0)
    segs = synth.room_segments()
    dense = [np.zeros((maps.tables.shape[1] * 8, maps.tables.shape[2] * 8, 4)) for _ in range(2)]
    for _ in range(4):
        pose = np.array([rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)])
        scan = synth.make_scan(segs, pose, n_bins=90, max_range=5.0)  # some NO_RETURN bins
        prep = prepare_scan(scan, cfg)
        poses = np.vstack([pose, pose + np.array([0.03, -0.02, 0.01])])
        maps.integrate(poses, prep.origin, prep.ends, prep.is_hit)
        for p in range(2):
            kernels.integrate_dense_py(
                dense[p], maps.tx0 * 8, maps.ty0 * 8, cfg.resolution_m, poses[p],
                prep.origin, prep.ends, prep.is_hit,
            )  # fmt: skip
    for p in range(2):
        got, cx0, cy0 = maps.dense(p)
        assert (cx0, cy0) == (maps.tx0 * 8, maps.ty0 * 8)
        np.testing.assert_array_equal(got[..., kernels.HITS], dense[p][..., kernels.HITS])
        np.testing.assert_array_equal(got[..., kernels.VISITS], dense[p][..., kernels.VISITS])
        np.testing.assert_allclose(got[..., 2:], dense[p][..., 2:], atol=1e-4)
    assert maps.pool_grown > 0  # the pool started with 2 tiles and had to grow mid-scan


def test_integrate_no_returns_through_walls_matches_dense_twin() -> None:
    """Random dropped bins (NO_RETURN) in front of walls: kernel and twin agree."""
    rng = np.random.default_rng(5)
    cfg = SlamConfig(tile_cells=8, no_return_clear_range_m=6.0)
    maps = TileMaps(1, cfg.resolution_m, cfg.tile_cells, capacity=4)
    maps.ensure_covers(-5, -4, 5, 4, 0.0)
    segs = synth.room_segments()
    dense = np.zeros((maps.tables.shape[1] * 8, maps.tables.shape[2] * 8, 4))
    for _ in range(6):
        pose = np.array([[rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)]])
        scan = synth.make_scan(segs, pose[0], n_bins=120, max_range=12.0)
        status = scan.status.copy()
        status[rng.random(status.shape[0]) < 0.3] = BinStatus.NO_RETURN
        scan = dataclasses.replace(scan, status=status)
        prep = prepare_scan(scan, cfg)
        assert (prep.is_hit == kernels.BEAM_NO_RETURN).sum() > 10
        maps.integrate(pose, prep.origin, prep.ends, prep.is_hit)
        kernels.integrate_dense_py(
            dense, maps.tx0 * 8, maps.ty0 * 8, cfg.resolution_m, pose[0],
            prep.origin, prep.ends, prep.is_hit,
        )  # fmt: skip
    got, _, _ = maps.dense(0)
    np.testing.assert_array_equal(got[..., kernels.HITS], dense[..., kernels.HITS])
    np.testing.assert_array_equal(got[..., kernels.VISITS], dense[..., kernels.VISITS])
    assert np.any(got[..., kernels.VISITS] % 1.0 != 0.0)  # weak (fractional) visits happened


def test_bresenham_twin_is_a_connected_line() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        x0, y0, x1, y1 = (int(v) for v in rng.integers(-40, 40, 4))
        cells = kernels.bresenham_py(x0, y0, x1, y1)
        assert cells[0] == (x0, y0) and cells[-1] == (x1, y1)
        assert len(cells) == max(abs(x1 - x0), abs(y1 - y0)) + 1
        steps = np.abs(np.diff(np.array(cells), axis=0))
        assert steps.max(initial=0) <= 1


@pytest.mark.parametrize("tile_cells", [8, 32])
def test_pose_loglik_matches_twin(tile_cells: int) -> None:
    cfg, maps, segs, truth = _built_maps(tile_cells=tile_cells)
    params = matcher_params(cfg)
    rng = np.random.default_rng(7)
    scan = synth.make_scan(segs, truth[2], n_bins=90)
    prep = prepare_scan(scan, cfg)
    for trial in range(12):
        p = trial % maps.n_particles
        pose = truth[2] + rng.normal(0.0, [0.05, 0.05, 0.03])
        if trial == 11:
            pose = np.array([50.0, 50.0, 0.0])  # far outside the map: every beam is a miss
        got = kernels.pose_loglik(
            maps.tiles, maps.tables[p], maps.tx0, maps.ty0, maps.shift, pose,
            prep.points, prep.dirs, params,
        )  # fmt: skip
        want = kernels.pose_loglik_py(
            maps.tiles, maps.tables[p], maps.tx0, maps.ty0, maps.shift, pose,
            prep.points, prep.dirs, params,
        )  # fmt: skip
        assert got[1] == want[1]
        assert got[0] == pytest.approx(want[0], rel=1e-6, abs=1e-6)
    null = -(cfg.likelihood_null_m**2) / (2 * cfg.likelihood_sigma_m**2) * prep.points.shape[0]
    assert got[0] == pytest.approx(null) and got[1] == 0


def test_match_particles_matches_twin() -> None:
    cfg, maps, segs, truth = _built_maps(n_particles=2)
    params = matcher_params(cfg)
    rng = np.random.default_rng(11)
    scan = synth.make_scan(segs, truth[3], n_bins=90)
    prep = prepare_scan(scan, cfg)
    starts = truth[3] + rng.normal(0.0, [0.04, 0.04, 0.02], (2, 3))
    n = 2
    out = (np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros(n), np.zeros(n, dtype=np.int64))
    kernels.match_particles(
        maps.tiles, maps.tables, maps.tx0, maps.ty0, maps.shift, 0, n, starts,
        prep.points, prep.dirs, params, *out,
    )  # fmt: skip
    want = kernels.match_particles_py(
        maps.tiles, maps.tables, maps.tx0, maps.ty0, maps.shift, starts,
        prep.points, prep.dirs, params,
    )  # fmt: skip
    np.testing.assert_allclose(out[0], want[0], atol=1e-7)
    np.testing.assert_allclose(out[1], want[1], rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(out[2], want[2], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(out[3], want[3])
    # and the match really moved the poses towards the truth
    assert np.all(np.hypot(*(out[0][:, :2] - truth[3][:2]).T) < 0.03)


def test_match_on_empty_grid_leaves_pose() -> None:
    cfg = SlamConfig()
    maps = TileMaps(1, cfg.resolution_m, cfg.tile_cells)
    maps.ensure_covers(-5, -5, 5, 5, 0.0)
    prep = prepare_scan(synth.make_scan(synth.room_segments(), np.zeros(3), n_bins=60), cfg)
    start = np.array([[0.3, -0.2, 0.1]])
    out = (np.zeros((1, 3)), np.zeros((1, 3, 3)), np.zeros(1), np.zeros(1, dtype=np.int64))
    kernels.match_particles(
        maps.tiles, maps.tables, maps.tx0, maps.ty0, maps.shift, 0, 1, start,
        prep.points, prep.dirs, matcher_params(cfg), *out,
    )  # fmt: skip
    np.testing.assert_array_equal(out[0], start)
    assert out[3][0] == 0


@pytest.mark.parametrize("n_out", [1, 7, 50, 333])
def test_low_variance_matches_twin(n_out: int) -> None:
    rng = np.random.default_rng(n_out)
    for size in (1, 2, 10, 97):
        w = rng.random(size) ** 3
        if size > 3:
            w[rng.integers(0, size, 2)] = 0.0  # zero weights are never drawn
        w /= w.sum()
        for _ in range(5):
            u0 = float(rng.random())
            got = kernels.low_variance_indices(w, n_out, u0)
            want = kernels.low_variance_indices_py(w, n_out, u0)
            np.testing.assert_array_equal(got, want)
            assert np.all(w[got] > 0.0)
    # edge: u0 = 0 and a single dominant weight
    w = np.array([0.0, 1.0, 0.0])
    np.testing.assert_array_equal(kernels.low_variance_indices(w, 4, 0.0), [1, 1, 1, 1])


def test_solve3_against_numpy() -> None:
    rng = np.random.default_rng(5)
    out = np.zeros(3)
    for _ in range(20):
        m = rng.normal(size=(3, 3))
        a = m @ m.T + 0.1 * np.eye(3)
        b = rng.normal(size=3)
        assert kernels._solve3(a, b, out)
        np.testing.assert_allclose(out, np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)
    assert not kernels._solve3(np.zeros((3, 3)), np.ones(3), out)


def test_kernels_are_compiled_nogil() -> None:
    for k in (kernels.match_particles, kernels.integrate_scans, kernels.pose_loglik):
        if hasattr(k, "targetoptions"):
            assert k.targetoptions.get("nogil") is True
            assert k.targetoptions.get("parallel", False) is False
    assert math.isfinite(float(kernels.N_PARAMS))


@pytest.mark.slow
def test_wall_point_helper_is_inlined_without_reference_counting() -> None:
    """The hot loops call no function for their cells: ``_wall_points`` is inlined into them
    and leaves no reference counting of its arrays in the loop (the 4-11x of docs/slam.md,
    "Helper kernels in the hot loops").  Compiled afresh with the kernels' options (a cached
    or AOT kernel keeps no IR), whichever backend the module uses."""
    if kernels.BACKEND == "python":
        pytest.skip("NUMBA_DISABLE_JIT: nothing is compiled")
    import numba

    from carslam import jit

    assert "_wall_points" in jit._MODULES[kernels.__name__].inline
    helper = numba.njit(**{**jit.jit_options(inline=True), "cache": False})
    scope = {**vars(kernels), "_wall_points": helper(kernels._wall_points.py_func)}
    func = kernels._loglik_bounded.py_func
    loglik = numba.njit(**{**jit.jit_options(), "cache": False})(
        FunctionType(func.__code__, scope, func.__name__)
    )
    cfg, maps, segs, truth = _built_maps()
    prep = prepare_scan(synth.make_scan(segs, truth[1], n_bins=90), cfg)
    args = (maps.tiles, maps.tables[0], maps.tx0, maps.ty0, maps.shift, truth[1])
    got = loglik(*args, prep.points, prep.dirs, matcher_params(cfg), -math.inf, np.empty((9, 2)))
    assert got == kernels.pose_loglik(*args, prep.points, prep.dirs, matcher_params(cfg))
    ir = loglik.inspect_llvm(loglik.signatures[0])
    assert not re.search(r"^.*\b(call|declare)\b.*_wall_points", ir, re.M)  # no call to it
    # the function's own arguments, counted once at its entry (5 arrays + the scratch array)
    assert ir.count("NRT_incref") <= 1 and ir.count("NRT_decref") <= 15


@pytest.mark.parametrize("tile_cells", [8, 32])
def test_capture_search_matches_twin(tile_cells: int) -> None:
    cfg, maps, segs, truth = _built_maps(tile_cells=tile_cells)
    params = matcher_params(cfg)
    rng = np.random.default_rng(3)
    prep = prepare_scan(synth.make_scan(segs, truth[2], n_bins=60), cfg)
    grid = (0.2, 0.1, 0.02, 0.01)  # +-2 steps in x and y, +-2 in yaw: 125 poses
    for trial in range(4):
        p = trial % maps.n_particles
        pose = truth[2] + rng.normal(0.0, [0.15, 0.15, 0.02])
        if trial == 3:
            pose = np.array([50.0, 50.0, 0.0])  # outside the map: nothing beats the start
        out = np.zeros(3)
        got = kernels.capture_search(
            maps.tiles, maps.tables[p], maps.tx0, maps.ty0, maps.shift, pose,
            prep.points, prep.dirs, params, *grid, out,
        )  # fmt: skip
        want_pose, want = kernels.capture_search_py(
            maps.tiles, maps.tables[p], maps.tx0, maps.ty0, maps.shift, pose,
            prep.points, prep.dirs, params, *grid,
        )  # fmt: skip
        assert got == pytest.approx(want, rel=1e-6, abs=1e-6)
        np.testing.assert_allclose(out, want_pose, atol=1e-12)
        start_lik = kernels.pose_loglik_py(
            maps.tiles, maps.tables[p], maps.tx0, maps.ty0, maps.shift, pose,
            prep.points, prep.dirs, params,
        )[0]  # fmt: skip
        assert got >= start_lik - 1e-9
        if trial == 3:
            np.testing.assert_array_equal(out, pose)


def test_bounded_loglik_is_pose_loglik_or_gives_up() -> None:
    """The loop-closure search's bound: the same sum as pose_loglik, or -inf at or below it."""
    cfg, maps, segs, truth = _built_maps()
    params = matcher_params(cfg)
    rng = np.random.default_rng(5)
    prep = prepare_scan(synth.make_scan(segs, truth[1], n_bins=90), cfg)
    for _ in range(8):
        pose = truth[1] + rng.normal(0.0, [0.1, 0.1, 0.03])
        args = (maps.tiles, maps.tables[0], maps.tx0, maps.ty0, maps.shift, pose)
        want, want_matched = kernels.pose_loglik_py(*args, prep.points, prep.dirs, params)

        def bounded(floor: float, args: tuple = args) -> tuple[float, int]:
            walls = np.empty((9, 2))
            return kernels._loglik_bounded(*args, prep.points, prep.dirs, params, floor, walls)

        got, matched = bounded(-math.inf)
        assert got == pytest.approx(want, rel=1e-9, abs=1e-9) and matched == want_matched
        assert bounded(want - 1.0) == (got, matched)
        assert bounded(want + 1e-6)[0] == -math.inf


def _random_grid(rng: np.random.Generator, shift: int = 3, n_tiles: int = 6):
    """A tile pool with consistent channels (hits <= visits), some tiles never observed."""
    t = 1 << shift
    visits = rng.integers(0, 6, (n_tiles, t, t)).astype(np.float32)
    hits = np.minimum(visits, rng.integers(0, 6, (n_tiles, t, t))).astype(np.float32)
    tiles = np.zeros((n_tiles, 4, t, t), dtype=np.float32)
    tiles[:, kernels.HITS] = hits
    tiles[:, kernels.VISITS] = visits
    tiles[:, kernels.SUM_DX] = hits * rng.uniform(0.0, 0.05, (n_tiles, t, t))
    tiles[:, kernels.SUM_DY] = hits * rng.uniform(0.0, 0.05, (n_tiles, t, t))
    table = np.array([[0, 1, -1], [2, -1, 3], [4, 5, -1]], dtype=np.int32)
    return tiles, table


def _compare_wall_points(tiles: np.ndarray, table: np.ndarray, shift: int, seed: int) -> int:
    """The helper kernel against its twin on random windows (in, across and outside the
    grid); returns how many wall points were found."""
    rng = np.random.default_rng(seed)
    tx0, ty0, t = -1, -2, 1 << shift
    lo_x, hi_x = tx0 * t - 3, (tx0 + table.shape[1]) * t + 3
    lo_y, hi_y = ty0 * t - 3, (ty0 + table.shape[0]) * t + 3
    found = 0
    for k in range(400):
        radius = 1 + k % 3
        cx, fx = (int(v) for v in rng.integers(lo_x, hi_x, 2))
        cy, fy = (int(v) for v in rng.integers(lo_y, hi_y, 2))
        if k % 2:  # the usual case: the cell one step back is a neighbour
            fx, fy = cx + int(rng.integers(-1, 2)), cy + int(rng.integers(-1, 2))
        out = np.full(((2 * radius + 1) ** 2, 2), -7.0)
        args = (tiles, table, tx0, ty0, shift, 0.05, 0.1, cx, cy, fx, fy, radius)
        n = kernels._wall_points(*args, out)
        want = np.array(kernels._wall_points_py(*args)).reshape(-1, 2)
        assert n == len(want), (cx, cy, fx, fy, radius)
        np.testing.assert_array_equal(out[:n], want)
        assert np.all(out[n:] == -7.0)  # nothing written past the n points
        found += n
    return found


def test_wall_points_matches_twin() -> None:
    tiles, table = _random_grid(np.random.default_rng(11))
    assert _compare_wall_points(tiles, table, 3, seed=1) > 200


def test_wall_points_matches_twin_on_nan_and_inf_cells() -> None:
    """A NaN or inf channel in a cell: the same wall points (NaN where NaN), the same count."""
    rng = np.random.default_rng(13)
    tiles, table = _random_grid(rng)
    n, _, t, _ = tiles.shape
    for k, cell in enumerate(rng.choice(n * t * t, 120, replace=False)):
        i, r, q = cell // (t * t), (cell // t) % t, cell % t
        tiles[i, rng.integers(0, 4), r, q] = (np.nan, np.inf, -np.inf)[k % 3]
    assert _compare_wall_points(tiles, table, 3, seed=2) > 200


def test_kernels_match_twins_on_nan_and_inf_cells() -> None:
    """A corrupted map (NaN or inf in a cell's channel) gives the kernel's and the twin's answer
    the same: the likelihood and the matched count, value for value (NaN where NaN)."""
    rng = np.random.default_rng(12)
    tiles, table = _random_grid(rng)
    # one bad channel in each of 120 cells
    n, _, t, _ = tiles.shape
    cells = rng.choice(n * t * t, 120, replace=False)
    for k, cell in enumerate(cells):
        i, r, q = cell // (t * t), (cell // t) % t, cell % t
        tiles[i, rng.integers(0, 4), r, q] = np.nan if k % 2 else np.inf
    cfg = SlamConfig(tile_cells=8)
    params = matcher_params(cfg)
    pts = rng.uniform(-0.3, 0.3, (40, 2))
    dirs = pts / np.linalg.norm(pts, axis=1)[:, None]
    for pose in (np.array([0.0, -0.3, 0.2]), np.array([-0.2, 0.1, -1.0])):
        got = kernels.pose_loglik(tiles, table, -1, -2, 3, pose, pts, dirs, params)
        want = kernels.pose_loglik_py(tiles, table, -1, -2, 3, pose, pts, dirs, params)
        assert got[1] == want[1]
        np.testing.assert_allclose(got[0], want[0], rtol=1e-9, equal_nan=True)
