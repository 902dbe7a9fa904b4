"""The hybrid A* planner: drivable paths for the kinematic bicycle, on the inflated costmap."""

from __future__ import annotations

import math

import numpy as np

from carslam.explore.config import ExploreConfig
from carslam.explore.costmap import build_costmap, find_frontiers
from carslam.explore.planner import HybridAStar, path_curvatures


def _room(w: int = 100, h: int = 70) -> np.ndarray:
    prob = np.zeros((h, w), dtype=np.float32)
    prob[0, :] = prob[-1, :] = prob[:, 0] = prob[:, -1] = 1.0
    return prob


def test_turning_radius_from_wheelbase_and_steering_limit() -> None:
    cfg = ExploreConfig()
    assert math.isclose(cfg.min_turn_radius_m, 0.26 / math.tan(math.radians(45.0)))
    assert cfg.plan_turn_radius_m > cfg.min_turn_radius_m


def test_paths_respect_the_turning_radius_and_the_costmap() -> None:
    prob = _room()
    prob[:45, 50] = 1.0  # a wall to drive round
    cm = build_costmap(prob, (0.0, 0.0), 0.05, 0.25)
    cfg = ExploreConfig()
    planner = HybridAStar(cfg)
    # start facing away from the goal: the path must turn (or reverse) within the car's limits
    for start, goal in [((1.0, 1.0, math.pi), (4.0, 1.0)), ((1.0, 2.8, 0.0), (1.0, 0.9))]:
        path = planner.plan(cm, start, goal)
        assert path is not None
        pts = path.points
        assert math.hypot(pts[-1, 0] - goal[0], pts[-1, 1] - goal[1]) <= cfg.goal_tolerance_m
        # every step's curvature within 1 / R (the chord of an arc: 0.1 % slack)
        assert path_curvatures(pts).max() <= 1.0 / cfg.plan_turn_radius_m * 1.001
        assert path_curvatures(pts).max() <= 1.0 / cfg.min_turn_radius_m
        # the capsule keeps the inflation from every wall along the whole path
        clear = planner.pose_clearance(cm, pts[:, :3])
        assert clear[5:].min() >= cfg.body_half_width_m + cfg.inflation_m - 1e-9
        # positions follow the headings: forward steps along +yaw, reverse along -yaw
        d = np.diff(pts[:, :2], axis=0)
        along = d[:, 0] * np.cos(pts[:-1, 2]) + d[:, 1] * np.sin(pts[:-1, 2])
        assert np.all(np.sign(along[np.abs(along) > 1e-6]) == pts[1:, 3][np.abs(along) > 1e-6])


def test_a_tight_turn_in_a_corridor_needs_reversing() -> None:
    # a 0.8 m wide corridor, the goal behind the car: a U-turn needs a circle wider than the
    # corridor (2 x 0.36 m + the body), so the planner reverses
    prob = np.ones((40, 120), dtype=np.float32)
    prob[12:28, 1:119] = 0.0  # 0.8 m wide corridor
    cm = build_costmap(prob, (0.0, 0.0), 0.05, 0.25)
    planner = HybridAStar(ExploreConfig())
    path = planner.plan(cm, (4.5, 1.0, 0.0), (1.0, 1.0))
    assert path is not None
    assert (path.points[:, 3] < 0).mean() > 0.9
    assert path_curvatures(path.points).max() <= 1.0 / ExploreConfig().plan_turn_radius_m * 1.001


def test_no_path_into_the_unknown_or_through_a_gap_narrower_than_the_car() -> None:
    prob = _room()
    prob[:, 50] = 1.0
    prob[30:34, 50] = 0.0  # a 0.2 m gap: the car is 0.19 m wide plus the inflation
    cm = build_costmap(prob, (0.0, 0.0), 0.05, 0.25)
    planner = HybridAStar(ExploreConfig())
    assert planner.plan(cm, (1.0, 1.5, 0.0), (4.0, 1.5), max_expansions=3000) is None
    unknown = _room()
    unknown[:, 60:] = np.nan
    cm2 = build_costmap(unknown, (0.0, 0.0), 0.05, 0.25)
    assert planner.plan(cm2, (1.0, 1.5, 0.0), (4.0, 1.5), max_expansions=3000) is None


def test_frontiers_are_free_cells_next_to_unknown() -> None:
    prob = _room()
    prob[10:60, 70:99] = np.nan
    cm = build_costmap(prob, (0.0, 0.0), 0.05, 0.25)
    fronts = find_frontiers(cm, 0.25)
    assert len(fronts) == 1
    f = fronts[0]
    assert np.all(cm.free[f.cells[:, 0], f.cells[:, 1]])
    # the unknown block's left side (50 cells) and its bottom and top edges (29 cells each)
    assert math.isclose(f.size_m, (50 + 29 + 29) * 0.05)
