"""Truth metrics: anchoring, interpolation, rigid alignment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam.errors import InputError
from carslam.evaluate.truth import (
    align_se2,
    compose,
    evaluate_truth,
    interpolate_poses,
    invert,
)


def _truth_path(n: int = 1001) -> tuple[np.ndarray, np.ndarray]:
    """A curved drive at 100 Hz in the world frame, starting at (2, 3, 0.4)."""
    t = 50.0 + np.arange(n) * 0.01
    yaw = 0.4 + 0.3 * np.sin(t - 50.0)
    v = 0.5
    x = 2.0 + np.concatenate([[0.0], np.cumsum(v * np.cos(yaw[:-1]) * 0.01)])
    y = 3.0 + np.concatenate([[0.0], np.cumsum(v * np.sin(yaw[:-1]) * 0.01)])
    return t, np.column_stack([x, y, yaw])


def test_compose_invert() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20, 3))
    ident = compose(a, invert(a))
    assert np.allclose(ident, 0.0, atol=1e-12)
    assert compose(np.array([1.0, 2.0, math.pi / 2]), np.array([1.0, 0.0, 0.0])) == (
        pytest.approx([1.0, 3.0, math.pi / 2])
    )


def test_interpolation_and_span() -> None:
    t = np.array([0.0, 1.0, 2.0])
    p = np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [2.0, 2.0, -3.0]])
    q, inside = interpolate_poses(t, p, np.array([0.5, 1.5, -1.0, 2.5]))
    assert inside.tolist() == [True, True, False, False]
    assert q[0, :2] == pytest.approx([0.5, 1.0])
    # yaw 3.0 -> -3.0 goes the short way through pi
    assert abs(q[0, 2]) == pytest.approx(math.pi, abs=1e-9)
    assert np.isnan(q[2]).all()
    # unsorted reference times (the Intel log is not monotonic) are sorted first
    q2, _ = interpolate_poses(t[::-1], p[::-1], np.array([0.5]))
    assert q2[0] == pytest.approx(q[0])


def test_estimate_in_slam_frame_matches_truth_exactly() -> None:
    t_truth, truth = _truth_path()
    t_est = 50.0 + np.arange(0, 10.0, 1 / 5.5)
    ref, _ = interpolate_poses(t_truth, truth, t_est)
    est = compose(invert(ref[0]), ref)  # SLAM frame: first pose = (0, 0, 0)
    assert est[0] == pytest.approx([0, 0, 0], abs=1e-12)
    r = evaluate_truth(t_est, est, t_truth, truth)
    assert r.avg_position_error_m == pytest.approx(0.0, abs=1e-9)
    assert r.ate_rmse_m == pytest.approx(0.0, abs=1e-9)
    assert r.matched_poses == t_est.size and r.unmatched_poses == 0


def test_rigid_offset_is_removed_by_both_metrics() -> None:
    t_truth, truth = _truth_path()
    t_est = 50.0 + np.arange(0, 10.0, 1 / 5.5)
    ref, _ = interpolate_poses(t_truth, truth, t_est)
    # the estimate in an arbitrary frame: a known rigid offset of the whole trajectory
    moved = compose(np.array([-4.0, 7.0, 2.0]), compose(invert(ref[0]), ref))
    r = evaluate_truth(t_est, moved, t_truth, truth)
    assert r.avg_position_error_m == pytest.approx(0.0, abs=1e-9)
    assert r.ate_rmse_m == pytest.approx(0.0, abs=1e-9)
    assert r.ate_alignment_rad != pytest.approx(0.0)


def test_heading_error_after_the_first_pose() -> None:
    t_truth, truth = _truth_path()
    t_est = 50.0 + np.arange(0, 10.0, 1 / 5.5)
    ref, _ = interpolate_poses(t_truth, truth, t_est)
    est = compose(invert(ref[0]), ref)
    # the filter turned the map by 5 deg right after its first pose
    bent = compose(np.array([0.0, 0.0, math.radians(5.0)]), est)
    bent[0] = est[0]
    r = evaluate_truth(t_est, bent, t_truth, truth)
    d = np.hypot(est[:, 0], est[:, 1])  # distance from the start
    expected = np.mean(2.0 * d * math.sin(math.radians(5.0) / 2))  # chord of a 5 deg arc
    assert r.avg_position_error_m == pytest.approx(expected, rel=1e-9)
    n = t_est.size
    assert r.avg_yaw_error_deg == pytest.approx(5.0 * (n - 1) / n)
    # alignment removes nearly all of it (only the first pose does not fit)
    assert 0.0 < r.ate_rmse_m < 0.2 * r.avg_position_error_m


def test_hand_computed_offset() -> None:
    t_truth = np.array([0.0, 10.0])
    truth = np.array([[2.0, 3.0, 0.0], [12.0, 3.0, 0.0]])
    t_est = np.arange(11, dtype=np.float64)
    est = np.column_stack([t_est, np.full(11, 0.1), np.zeros(11)])
    est[0] = 0.0
    r = evaluate_truth(t_est, est, t_truth, truth)
    # world estimate (2 + i, 3.1) vs truth (2 + i, 3) for i >= 1, exact at i = 0
    assert r.avg_position_error_m == pytest.approx(0.1 * 10 / 11)
    assert r.final_position_error_m == pytest.approx(0.1)
    assert r.max_position_error_m == pytest.approx(0.1)


def test_align_se2_recovers_motion() -> None:
    rng = np.random.default_rng(7)
    src = rng.normal(size=(30, 2)) * 5
    th = 1.1
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    dst = src @ rot.T + np.array([3.0, -2.0])
    theta, t = align_se2(src, dst)
    assert theta == pytest.approx(th)
    assert t == pytest.approx([3.0, -2.0])


def test_unmatched_and_errors() -> None:
    t_truth, truth = _truth_path()
    t_est = np.array([50.0, 55.0, 70.0])
    ref, _ = interpolate_poses(t_truth, truth, t_est[:2])
    est = np.vstack([compose(invert(ref[0]), ref), [[9.0, 9.0, 0.0]]])
    r = evaluate_truth(t_est, est, t_truth, truth)
    assert r.matched_poses == 2 and r.unmatched_poses == 1
    with pytest.raises(InputError, match="outside the truth's time span"):
        evaluate_truth(t_est + 100.0, est, t_truth, truth)
