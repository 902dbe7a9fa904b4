"""The relation-free map-consistency check (carslam.mapping.consistency).

Synthetic: scans of a room cast from the true poses of a drive that loops the room more
than twice are consistent at those poses, and inconsistent once the trajectory carries the
failures that break real maps - a part of the run rotated against the rest (a "wing" turned at
a junction) or shifted (a loop closed off).  With the data set: broken Intel runs (one
particle that never matches, a good run with its second half turned) are told from the good
one, and ranked the way their relation errors rank them.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from carslam.evaluate.relations import evaluate_relations
from carslam.io.carmen import CarmenReader, Relations, read_relations
from carslam.mapping import SlamConfig, SlamFilter
from carslam.mapping.consistency import (
    ConsistencyChecker,
    ConsistencyOptions,
    check_consistency,
)
from carslam.sensor.types import LaserScan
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
    # the defaults but every 15th scan checked (test time)
    options = ConsistencyOptions(every=15)
    return check_consistency(zip(scans, poses), SlamConfig(), options, total_scans=len(scans))


def test_true_poses_are_consistent(loop_scans: tuple[np.ndarray, list[LaserScan]]) -> None:
    truth, scans = loop_scans
    c = _check(truth, scans)
    assert c["revisits"] >= 20  # the later loops are checked against the first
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


def test_a_robot_standing_still_keeps_the_check_bounded(
    loop_scans: tuple[np.ndarray, list[LaserScan]],
) -> None:
    truth, scans = loop_scans
    checker = ConsistencyChecker(SlamConfig(), ConsistencyOptions(max_pending=50))
    for _ in range(200):  # the first view, over and over: no travel at all
        checker.add(scans[0], truth[0])
        assert len(checker._pending) <= 50
    c = checker.summary()
    assert c["revisits"] > 0 and c["inconsistent"] == 0  # the same view, seen again


# -- the real log ------------------------------------------------------------------------------

N_INTEL = 3000


@pytest.mark.slow
def test_intel_broken_runs_rank_as_the_relations_do(intel_dataset: tuple[Path, Path]) -> None:
    """A good filter run is consistent; the same run with its second half turned by 3 deg (a
    wing rotated at a junction) or shifted by 0.3 m (a loop closed off), and dead reckoning
    (one particle that never matches), are worse by the relations and not consistent, each
    with a larger inconsistent fraction than the good run."""
    log, rel_path = intel_dataset
    rel = read_relations(rel_path)
    items = [s for _, s in zip(range(N_INTEL), CarmenReader(log))]
    scans = [s.scan for s in items]
    t = np.array([s.t_s for s in scans])
    keep = np.isin(rel.t1_s, t) & np.isin(rel.t2_s, t)
    sub = Relations(rel.t1_s[keep], rel.t2_s[keep], rel.delta[keep])

    def run(cfg: SlamConfig) -> np.ndarray:
        f = SlamFilter(cfg, seed=0)
        for s in items:
            f.process(s.scan, s.odom)
        f.close()
        return np.array([p for _, p in f.best_trajectory()])

    good = run(SlamConfig(particles=10))
    half = N_INTEL // 2
    runs = {
        "good": good,
        "turned 3 deg": _rotated_after(good, half, math.radians(3.0)),
        "shifted 0.3 m": _rotated_after(good, half, 0.0, 0.3),
        "dead reckoning": run(
            dataclasses.replace(SlamConfig(particles=1), match_min_beams=10000, loop_search_every=0)
        ),
    }
    errors, checks = {}, {}
    for name, poses in runs.items():
        errors[name] = evaluate_relations(t, poses, sub).trans_error_m_mean
        checks[name] = check_consistency(zip(scans, poses), SlamConfig(), total_scans=N_INTEL)
    good_check = checks.pop("good")
    assert good_check["consistent"] is True, good_check
    assert good_check["revisits"] >= 40
    for name, c in checks.items():
        assert errors[name] > 1.2 * errors["good"], (name, errors)
        assert c["consistent"] is False, (name, c)
        assert c["inconsistent_fraction"] > good_check["inconsistent_fraction"]
