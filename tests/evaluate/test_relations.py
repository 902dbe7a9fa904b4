"""Kümmerle relations metric on synthetic trajectories with hand-computed errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam.errors import InputError
from carslam.evaluate.relations import evaluate_relations, relative_poses
from carslam.io.carmen import Relations

T = np.array([0.0, 1.0, 2.0])
POSES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [1.0, 1.0, math.pi / 2]])


def _relations(rows: list[tuple[float, float, float, float, float]]) -> Relations:
    a = np.array(rows, dtype=np.float64)
    return Relations(t1_s=a[:, 0], t2_s=a[:, 1], delta=a[:, 2:5])


def test_relative_poses() -> None:
    d = relative_poses(POSES[[1]], POSES[[2]])
    assert d[0] == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)
    d = relative_poses(POSES[[0]], POSES[[2]])
    assert d[0] == pytest.approx([1.0, 1.0, math.pi / 2])


def test_known_errors() -> None:
    rel = _relations(
        [
            (0.0, 1.0, 1.1, 0.0, math.pi / 2),  # 0.1 m, 0 deg
            (1.0, 2.0, 1.0, 0.2, math.radians(2.0)),  # 0.2 m, 2 deg
            (0.0, 99.0, 0.0, 0.0, 0.0),  # no pose at t = 99: missing
            (0.0, 2.0, 1.0, 1.0, math.pi / 2 - math.radians(1.0)),  # 0 m, 1 deg
        ]
    )
    r = evaluate_relations(T, POSES, rel)
    assert r.relations_total == 4
    assert r.relations_used == 3
    assert r.relations_missing == 1
    assert r.relations_ambiguous == 0
    # translational errors 0.1, 0.2, 0.0 m
    assert r.trans_error_m_mean == pytest.approx(0.1)
    assert r.trans_error_m_std == pytest.approx(math.sqrt(0.02 / 3))
    assert r.trans_error_m_max == pytest.approx(0.2)
    # rotational errors 0, 2, 1 deg
    assert r.rot_error_deg_mean == pytest.approx(1.0)
    assert r.rot_error_deg_std == pytest.approx(math.sqrt(2 / 3))
    assert r.rot_error_deg_max == pytest.approx(2.0)
    # squares 0.01, 0.04, 0 m^2 and 0, 4, 1 deg^2
    assert r.trans_sq_error_m2_mean == pytest.approx(0.05 / 3)
    assert r.trans_sq_error_m2_std == pytest.approx(math.sqrt(2.6e-3 / 9))
    assert r.rot_sq_error_deg2_mean == pytest.approx(5 / 3)
    assert r.rot_sq_error_deg2_std == pytest.approx(math.sqrt(26) / 3)
    d = r.as_dict()
    assert d["relations_used"] == 3 and "trans_error_m_mean" in d
    assert "3 used of 4" in r.report()


def test_invariant_to_the_trajectory_frame() -> None:
    rng = np.random.default_rng(3)
    n = 50
    t = np.arange(n, dtype=np.float64) * 0.2 + 100.0
    poses = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)
    i = rng.integers(0, n, 40)
    j = rng.integers(0, n, 40)
    delta = relative_poses(poses[i], poses[j]) + rng.normal(0, 0.05, (40, 3))
    rel = Relations(t1_s=t[i], t2_s=t[j], delta=delta)
    a = evaluate_relations(t, poses, rel)
    th, ox, oy = 0.7, 5.0, -3.0
    c, s = math.cos(th), math.sin(th)
    moved = np.column_stack(
        [
            c * poses[:, 0] - s * poses[:, 1] + ox,
            s * poses[:, 0] + c * poses[:, 1] + oy,
            poses[:, 2] + th,
        ]
    )
    b = evaluate_relations(t, moved, rel)
    assert b.trans_error_m_mean == pytest.approx(a.trans_error_m_mean, rel=1e-9)
    assert b.rot_error_deg_mean == pytest.approx(a.rot_error_deg_mean, rel=1e-9)
    # a perfect trajectory has zero error
    exact = Relations(t1_s=t[i], t2_s=t[j], delta=relative_poses(poses[i], poses[j]))
    z = evaluate_relations(t, moved, exact)
    assert z.trans_error_m_mean == pytest.approx(0.0, abs=1e-9)
    assert z.rot_error_deg_max == pytest.approx(0.0, abs=1e-9)


def test_rotation_error_wraps_at_pi() -> None:
    t = np.array([0.0, 1.0])
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 3.1]])
    rel = _relations([(0.0, 1.0, 0.0, 0.0, -3.1)])
    r = evaluate_relations(t, poses, rel)
    assert r.rot_error_deg_mean == pytest.approx(math.degrees(2 * math.pi - 6.2))


def test_duplicate_timestamps_use_first_and_count() -> None:
    t = np.array([0.0, 1.0, 1.0])
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    r = evaluate_relations(t, poses, _relations([(0.0, 1.0, 1.0, 0.0, 0.0)]))
    assert r.relations_ambiguous == 1
    assert r.trans_error_m_mean == pytest.approx(0.0)
    # identical duplicate rows are not ambiguous
    poses[2] = poses[1]
    r = evaluate_relations(t, poses, _relations([(0.0, 1.0, 1.0, 0.0, 0.0)]))
    assert r.relations_ambiguous == 0


def test_exact_matching_and_tolerance() -> None:
    rel = _relations([(0.0, 1.0000004, 1.0, 0.0, math.pi / 2)])
    with pytest.raises(InputError, match="none of the 1 relations"):
        evaluate_relations(T, POSES, rel)
    r = evaluate_relations(T, POSES, rel, time_tolerance_s=1e-3)
    assert r.relations_used == 1
    assert r.trans_error_m_mean == pytest.approx(0.0, abs=1e-12)


def test_shape_mismatch() -> None:
    with pytest.raises(InputError, match="3 times but 2 poses"):
        evaluate_relations(T, POSES[:2], _relations([(0.0, 1.0, 0, 0, 0)]))
