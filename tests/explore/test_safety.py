"""The reactive safety layer: it stops for what the lidar sees, whatever the map says."""

from __future__ import annotations

import math

import numpy as np

from carslam.explore.config import ExploreConfig
from carslam.explore.explorer import Explorer
from carslam.explore.planner import Path
from carslam.explore.safety import SafetyLayer, max_speed_for, stopping_distance_m


def _wall_ahead(x_m: float) -> np.ndarray:
    y = np.linspace(-1.0, 1.0, 41)
    return np.column_stack([np.full_like(y, x_m), y])


def test_stopping_distance_and_allowed_speed_are_inverse() -> None:
    cfg = ExploreConfig()
    for v in (0.1, 0.3, 0.6):
        d = stopping_distance_m(cfg, v) + cfg.stop_margin_m
        assert math.isclose(max_speed_for(cfg, d), v, rel_tol=1e-9)
    assert max_speed_for(cfg, cfg.stop_margin_m * 0.5) == 0.0


def test_slows_then_stops_for_a_return_ahead() -> None:
    cfg = ExploreConfig()
    s = SafetyLayer(cfg)
    s.on_scan(0.0, _wall_ahead(3.0), np.zeros(41, dtype=bool))
    s.on_pose(0.0)
    assert s.limit(0.1, 0.4, 0.0).reason == "clear"
    s.on_scan(0.2, _wall_ahead(cfg.body_front_m + 0.3), np.zeros(41, dtype=bool))
    v = s.limit(0.3, 0.4, 0.0)
    assert v.reason == "slow" and 0.0 < v.speed_m_s < 0.4
    s.on_scan(0.4, _wall_ahead(cfg.body_front_m + 0.08), np.zeros(41, dtype=bool))
    assert s.limit(0.5, 0.4, 0.0).speed_m_s == 0.0
    # behind the car it is no reason to stop going forward, but it is in reverse
    s.on_scan(0.6, _wall_ahead(-cfg.body_rear_m - 0.08), np.zeros(41, dtype=bool))
    assert s.limit(0.7, 0.4, 0.0).reason == "clear"
    assert s.limit(0.7, -0.3, 0.0).speed_m_s == 0.0


def test_a_curve_sees_what_is_on_its_arc_only() -> None:
    cfg = ExploreConfig()
    s = SafetyLayer(cfg)
    # a post 0.2 m to the left of the bumper: in the way of a left turn (R = 0.5), not straight on
    s.on_scan(0.0, np.array([[0.45, 0.2]]), np.zeros(1, dtype=bool))
    s.on_pose(0.0)
    assert s.limit(0.1, 0.3, 0.0).reason == "clear"
    assert s.limit(0.1, 0.3, 2.0).speed_m_s < 0.3


def test_unexplained_returns_get_more_room_and_stale_inputs_stop() -> None:
    cfg = ExploreConfig()
    s = SafetyLayer(cfg)
    pts = _wall_ahead(cfg.body_front_m + 0.35)
    s.on_scan(0.0, pts, np.zeros(len(pts), dtype=bool))
    s.on_pose(0.0)
    static = s.limit(0.1, 0.4, 0.0).speed_m_s
    s.on_scan(0.0, pts, np.ones(len(pts), dtype=bool))
    assert s.limit(0.1, 0.4, 0.0).speed_m_s < static
    assert s.limit(cfg.scan_timeout_s + 0.1, 0.4, 0.0).reason == "stale_scan"
    s.on_scan(5.0, pts, None)
    assert s.limit(5.0, 0.4, 0.0).reason == "stale_pose"
    s.on_pose(5.0)
    s.degraded = True
    assert s.limit(5.0, 0.4, 0.0).reason == "degraded"


def test_explorer_stops_for_an_obstacle_that_is_not_in_the_map() -> None:
    """The map is all free; a person steps in front of the car: the command drops to 0."""
    cfg = ExploreConfig()
    ex = Explorer(cfg)
    grid_prob = np.zeros((80, 120), dtype=np.float32)

    class Grid:
        probability = grid_prob
        origin_xy_m = (-1.0, -2.0)
        resolution_m = 0.05
        occupied_threshold = 0.25

    pose = (0.0, 0.0, 0.0)
    ex.on_scan(0.0, pose, np.zeros((0, 2)), Grid())
    ex.state = "exploring"
    pts = np.column_stack([np.linspace(0, 3, 61), np.zeros(61)])
    pts = np.column_stack([pts, np.zeros(61), np.ones(61)])
    ex.follower.set_path(Path(pts, 3.0, 0))
    assert ex.command(0.05, pose, 0.3).speed_m_s > 0.0
    person = np.array([[cfg.body_front_m + 0.2, 0.0], [cfg.body_front_m + 0.2, 0.05]])
    ex.on_scan(0.1, pose, person)  # no map update: the map still says free
    cmd = ex.command(0.12, pose, 0.3)
    assert cmd.speed_m_s == 0.0 and cmd.throttle_pct == 0.0 and cmd.reason == "stop"


def test_a_late_scan_is_moved_into_the_cars_frame_now() -> None:
    cfg = ExploreConfig()
    s = SafetyLayer(cfg)
    s.on_scan(0.0, _wall_ahead(cfg.body_front_m + 1.0), np.zeros(41, dtype=bool))
    s.on_pose(0.0)
    assert s.limit(0.1, 0.4, 0.0).reason == "clear"
    # the car drove 0.9 m on since the scan: the wall is 0.1 m ahead of the bumper now
    s.set_motion((-0.9, 0.0, 0.0))
    assert s.limit(0.1, 0.4, 0.0).speed_m_s == 0.0
    np.testing.assert_allclose(s.current_points()[:, 0], cfg.body_front_m + 0.1)
    # turned 90 deg left on the spot: the wall is to the right now, not in the way
    s.set_motion((0.0, 0.0, -math.pi / 2))
    assert s.limit(0.1, 0.4, 0.0).reason == "clear"
    s.on_scan(0.2, _wall_ahead(3.0), np.zeros(41, dtype=bool))  # a new scan: no motion yet
    assert s.motion is None
