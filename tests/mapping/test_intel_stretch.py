"""A short stretch of the Intel Research Lab log stays within a stated bound of the relations.

The first 800 scans (about 2.5 minutes of the log, the robot's first loops through the lab)
with 10 particles, every scan processed; the Kümmerle relations whose both scans lie in the
stretch are evaluated.  Bound: mean translational error <= 0.035 m and mean rotational error
<= 0.8 deg (measured: 0.016 m / 0.18 deg on 77 relations; C++ GMapping reaches 0.031-0.04 m
on the whole log).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from carslam.evaluate.relations import evaluate_relations
from carslam.io.carmen import CarmenReader, read_relations
from carslam.mapping import SlamConfig, SlamFilter

N_SCANS = 800


@pytest.mark.slow
def test_intel_stretch_within_bound(intel_dataset: tuple[Path, Path]) -> None:
    log, rel_path = intel_dataset
    relations = read_relations(rel_path)
    f = SlamFilter(SlamConfig(particles=10), seed=0)
    t_of: dict[int, float] = {}
    for k, s in enumerate(CarmenReader(log)):
        if k >= N_SCANS:
            break
        t_of[s.scan.source_index] = s.scan.t_s
        f.process(s.scan, s.odom)
    traj = f.best_trajectory()
    assert len(traj) == N_SCANS  # thresholds 0: every scan processed, in file order
    t = np.array([t_of[k] for k, _ in traj])
    poses = np.array([p for _, p in traj])
    result = evaluate_relations(t, poses, relations)
    assert result.relations_used >= 40
    assert result.trans_error_m_mean <= 0.035, result.report()
    assert result.rot_error_deg_mean <= 0.8, result.report()
    assert f.stats()["match_failures"] <= N_SCANS * f.n_particles * 0.01
