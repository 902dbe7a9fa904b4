"""The relation-free map-consistency check (carslam.mapping.consistency).

Synthetic: scans of a room cast from the true poses of a drive that loops the room three
times are consistent at those poses, and inconsistent once the trajectory carries the
failures that break real maps - a part of the run rotated against the rest (a "wing" turned at
a junction) or shifted (a loop closed off).  With the data set: broken Intel runs (one
particle, no loop search, odometry with yaw kicks) are ranked the way their relation errors
rank them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from carslam.evaluate.relations import evaluate_relations
from carslam.io.carmen import CarmenReader, Relations, read_relations
from carslam.mapping import SlamConfig, SlamFilter
from carslam.mapping.consistency import check_consistency
from carslam.mapping.motion import compose
from carslam.sensor.types import LaserScan, OdometryPose
from tests.mapping.synth import drive, make_scan, room_segments

N_POSES = 700  # over two loops of the room's ellipse (about 12 m each)


def _scans(poses: np.ndarray) -> list[LaserScan]:
    rng = np.random.default_rng(3)
    seg = room_segments()
    return [
        make_scan(seg, p, noise_m=0.01, rng=rng, source_index=i, t_s=0.1 * i)
        for i, p in enumerate(poses)
    ]


@pytest.fixture(scope="module")
def loop_scans() -> tuple[np.ndarray, list[LaserScan]]:
    truth = drive(N_POSES, turn_rad=0.021)
    return truth, _scans(truth)


def _rotated_after(poses: np.ndarray, k: int, yaw_rad: float, shift_m: float = 0.0) -> np.ndarray:
    """The poses from ``k`` on turned by ``yaw_rad`` about pose ``k`` (and shifted)."""
    out = poses.copy()
    pivot = poses[k]
    turn = np.array([pivot[0], pivot[1], 0.0])
    for i in range(k, poses.shape[0]):
        rel = poses[i] - np.array([pivot[0], pivot[1], 0.0])
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        local = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2] + yaw_rad])
        out[i] = turn + local + np.array([shift_m, 0.0, 0.0])
    return out


def _check(poses: np.ndarray, scans: list[LaserScan]) -> dict:
    return check_consistency(zip(scans, poses), SlamConfig(), total_scans=len(scans))


def test_true_poses_are_consistent(loop_scans: tuple[np.ndarray, list[LaserScan]]) -> None:
    truth, scans = loop_scans
    c = _check(truth, scans)
    assert c["revisits"] >= 60  # the second and third loops are checked against the first
    assert c["inconsistent"] == 0
    assert c["consistent"] is True
    assert c["offset_m"]["p95"] < 0.05


@pytest.mark.parametrize(("yaw_deg", "shift_m"), [(4.0, 0.0), (0.0, 0.3)])
def test_broken_trajectories_are_inconsistent(
    loop_scans: tuple[np.ndarray, list[LaserScan]], yaw_deg: float, shift_m: float
) -> None:
    truth, scans = loop_scans
    broken = _rotated_after(truth, 450, math.radians(yaw_deg), shift_m)
    c = _check(broken, scans)
    assert c["consistent"] is False
    assert c["inconsistent_fraction"] > 0.2
    assert c["worst"] and all(w["scan"] >= 450 for w in c["worst"])


@pytest.mark.slow
def test_worse_breaks_rank_worse(loop_scans: tuple[np.ndarray, list[LaserScan]]) -> None:
    truth, scans = loop_scans
    checks = [_check(_rotated_after(truth, 450, math.radians(d)), scans) for d in (0.0, 2.5, 6.0)]
    fractions = [c["inconsistent_fraction"] for c in checks]
    assert fractions[0] < fractions[1] <= fractions[2]
    offsets = [c["offset_deg"]["median"] for c in checks]
    assert offsets[0] < offsets[1] < offsets[2]


# -- the real log ------------------------------------------------------------------------------

N_INTEL = 1500


def _kicked(log: Path, every: int, kick_rad: float) -> Iterator[tuple[LaserScan, OdometryPose]]:
    """Intel's scans with its odometry given a yaw kick every ``every`` scans (broken odometry:
    a turn the encoders missed)."""
    acc: np.ndarray | None = None
    prev: np.ndarray | None = None
    for i, s in enumerate(CarmenReader(log)):
        o = s.odom.as_array()
        if prev is None or acc is None:
            acc = o.copy()
        else:
            c, sn = math.cos(prev[2]), math.sin(prev[2])
            d = o - prev
            step = np.array(
                [c * d[0] + sn * d[1], -sn * d[0] + c * d[1], math.remainder(d[2], 2 * math.pi)]
            )
            if every and i % every == 0:
                step[2] += kick_rad
            acc = compose(acc, step)
        prev = o
        yield s.scan, OdometryPose(t_s=s.scan.t_s, x_m=acc[0], y_m=acc[1], yaw_rad=acc[2])


def _run(log: Path, config: SlamConfig, every: int, kick_rad: float) -> tuple[list, np.ndarray]:
    f = SlamFilter(config, seed=0)
    scans: list[LaserScan] = []
    for k, (scan, odom) in enumerate(_kicked(log, every, kick_rad)):
        if k >= N_INTEL:
            break
        f.process(scan, odom)
        scans.append(scan)
    poses = np.array([p for _, p in f.best_trajectory()])
    f.close()
    return scans, poses


@pytest.mark.slow
def test_intel_broken_runs_rank_as_the_relations_do(intel_dataset: tuple[Path, Path]) -> None:
    log, rel_path = intel_dataset
    rel = read_relations(rel_path)
    good = SlamConfig(particles=10)
    poor = dataclasses.replace(SlamConfig(particles=1), loop_search_every=0)
    runs = {
        "good": (good, 0, 0.0),
        "kicked": (poor, 150, math.radians(4.0)),
        "kicked hard": (poor, 60, math.radians(8.0)),
    }
    errors, fractions = {}, {}
    for name, (cfg, every, kick) in runs.items():
        scans, poses = _run(log, cfg, every, kick)
        t = np.array([s.t_s for s in scans])
        keep = np.isin(rel.t1_s, t) & np.isin(rel.t2_s, t)
        sub = Relations(rel.t1_s[keep], rel.t2_s[keep], rel.delta[keep])
        errors[name] = evaluate_relations(t, poses, sub).trans_error_m_mean
        c = check_consistency(zip(scans, poses), SlamConfig(), total_scans=len(scans))
        fractions[name] = c["inconsistent_fraction"]
        if name == "good":
            assert c["consistent"] is True, c
    order_rel = sorted(runs, key=lambda n: errors[n])
    order_check = sorted(runs, key=lambda n: fractions[n])
    assert order_rel == order_check, (errors, fractions)
    assert errors["good"] < errors["kicked hard"]


def test_a_robot_standing_still_keeps_the_check_bounded(
    loop_scans: tuple[np.ndarray, list[LaserScan]],
) -> None:
    from carslam.mapping.consistency import ConsistencyChecker, ConsistencyOptions

    truth, scans = loop_scans
    checker = ConsistencyChecker(SlamConfig(), ConsistencyOptions(max_pending=50))
    for _ in range(200):  # the first view, over and over: no travel at all
        checker.add(scans[0], truth[0])
        assert len(checker._pending) <= 50
    c = checker.summary()
    assert c["revisits"] > 0 and c["inconsistent"] == 0  # the same view, seen again
