"""A save is one generation: all its files new, or all old -- never a mixed set."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from carslam.daemon import Snapshot, save_snapshot
from carslam.io.mapfiles import load_map
from carslam.io.trajectory import read_trajectory_csv


def _snap(n: int, value: int) -> Snapshot:
    occ = np.full((20 + n, 20), value, dtype=np.int8)
    t = np.arange(n, dtype=np.float64)
    traj = np.zeros((n, 3))
    return Snapshot(occ, 0.05, (0.0, 0.0), t, traj, traj.copy())


def test_a_failed_save_leaves_the_previous_set_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    save_snapshot(tmp_path, _snap(5, 100))
    import carslam.io.mapfiles as mapfiles

    def broken(*a: object, **k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mapfiles, "write_map_png", broken)
    with pytest.raises(OSError):
        save_snapshot(tmp_path, _snap(9, 0))
    t, _ = read_trajectory_csv(tmp_path / "trajectory.csv")
    occ, _meta = load_map(tmp_path / "map.yaml")
    # the trajectory and the map are of the same (the first) save
    assert len(t) == 5 and occ.shape[0] == 25
    monkeypatch.undo()
    save_snapshot(tmp_path, _snap(9, 0))
    t, _ = read_trajectory_csv(tmp_path / "trajectory.csv")
    occ, _meta = load_map(tmp_path / "map.yaml")
    assert len(t) == 9 and occ.shape[0] == 29


def test_generations_are_pruned(tmp_path: Path) -> None:
    for i in range(5):
        save_snapshot(tmp_path, _snap(3 + i, 100))
    gens = sorted(p.name for p in (tmp_path / "saves").iterdir())
    assert gens == ["000004", "000005"]
    assert (tmp_path / "map.png").is_file()
