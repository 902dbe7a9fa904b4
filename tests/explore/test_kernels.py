"""The explorer's numba kernels against their pure-Python twins."""

from __future__ import annotations

import math

import numpy as np

from carslam.explore import kernels
from carslam.explore.config import ExploreConfig
from carslam.explore.costmap import build_costmap
from carslam.explore.planner import HybridAStar


def test_obstacle_distance_matches_twin_and_bounds_euclid() -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        occ = rng.random((int(rng.integers(1, 40)), int(rng.integers(1, 40)))) < 0.05
        a, b = np.empty(occ.shape), np.empty(occ.shape)
        kernels.obstacle_distance(occ, a)
        kernels.obstacle_distance_py(occ, b)
        np.testing.assert_array_equal(a, b)
        if occ.any():
            rr, cc = np.nonzero(occ)
            idx = np.indices(occ.shape)
            r, c = idx[0], idx[1]
            exact = np.min(np.hypot(r[..., None] - rr, c[..., None] - cc), axis=-1)
            assert np.all(a >= exact - 1e-9)  # chamfer never underestimates
            assert np.all(a <= exact * 1.09 + 1e-9)  # and is within 8 %


def test_geodesic_matches_twin_and_respects_walls() -> None:
    rng = np.random.default_rng(4)
    for _ in range(10):
        passable = rng.random((30, 25)) > 0.25
        passable[5, 5] = True
        a, b = np.empty(passable.shape), np.empty(passable.shape)
        na = kernels.geodesic(passable, 5, 5, 64, a)
        nb = kernels.geodesic_py(passable, 5, 5, 64, b)
        assert na == nb
        np.testing.assert_array_equal(a, b)
        assert np.all(np.isinf(a[~passable]))
    # a wall with one gap: the way round is longer than the straight line
    p = np.ones((20, 20), dtype=bool)
    p[10, :] = False
    p[10, 19] = True
    out = np.empty(p.shape)
    kernels.geodesic(p, 5, 0, 64, out)
    assert out[15, 0] > 20.0
    p[10, 19] = False
    kernels.geodesic(p, 5, 0, 64, out)
    assert math.isinf(out[15, 0])


def _plan_inputs() -> tuple[HybridAStar, object, np.ndarray]:
    prob = np.zeros((60, 80), dtype=np.float32)
    prob[0, :] = prob[-1, :] = prob[:, 0] = prob[:, -1] = 1.0
    prob[:40, 40] = 1.0
    cm = build_costmap(prob, (0.0, 0.0), 0.05, 0.25)
    planner = HybridAStar(ExploreConfig())
    return planner, cm, planner.heuristic_map(cm, (3.0, 0.8))


def test_hybrid_astar_matches_twin() -> None:
    planner, cm, h = _plan_inputs()
    cfg = planner.cfg
    results = []
    for fn in (kernels.hybrid_astar, kernels.hybrid_astar_py):
        rows, cols = cm.shape  # type: ignore[attr-defined]
        ky, kx = (
            math.ceil(rows * 0.05 / cfg.plan_cell_m) + 1,
            math.ceil(cols * 0.05 / cfg.plan_cell_m) + 1,
        )
        best = np.full((ky, kx, cfg.plan_yaw_bins), np.inf, dtype=np.float32)
        closed = np.zeros((ky, kx, cfg.plan_yaw_bins), dtype=np.uint8)
        n = 4000 * 4 + 1
        nodes, hf, hi = np.empty((n, 7)), np.empty(n), np.empty(n, dtype=np.int64)
        stats = np.zeros(2, dtype=np.int64)
        found = fn(
            cm.clearance_m, 0.0, 0.0, 0.05, h, planner.prim_sub, planner.prim_gear,  # type: ignore[attr-defined]
            planner.prim_cost, planner.axis, 0.8, 0.8, 0.0, 3.0, 0.8, 0.2,
            planner.required_m, planner.required_m, 0.5, cfg.plan_cell_m, cfg.plan_yaw_bins,
            cfg.plan_step_m, cfg.switch_penalty_m, 1.5, 4000, nodes, best, closed, hf, hi, stats,
        )  # fmt: skip
        assert found >= 0
        results.append((found, stats.copy(), nodes[: stats[1]].copy()))
    assert results[0][0] == results[1][0]
    np.testing.assert_array_equal(results[0][1], results[1][1])
    np.testing.assert_allclose(results[0][2], results[1][2], rtol=0, atol=1e-9)
