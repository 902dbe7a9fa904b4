"""trajectory.csv round trip and malformed files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from carslam.errors import InputError
from carslam.io.trajectory import format_time, read_trajectory_csv, write_trajectory_csv


def test_round_trip_keeps_times_exact(tmp_path: Path) -> None:
    t = np.array([976052857.337530, 976052857.348896, 70.2899, 1.0 / 3.0])
    poses = np.array([[0.0, 1.5, -3.1], [1.25, -2.0, 0.5], [3.0, 4.0, 1.0], [0.1, 0.2, 0.3]])
    p = write_trajectory_csv(tmp_path / "trajectory.csv", t, poses)
    lines = p.read_text().splitlines()
    assert lines[0] == "t,x,y,yaw"
    assert lines[1].startswith("976052857.337530,")
    t2, poses2 = read_trajectory_csv(p)
    assert t2.tolist() == t.tolist()  # exact, also for 1/3
    assert np.allclose(poses2, poses, atol=1e-6)
    assert format_time(70.2899) == "70.289900"


def test_extra_columns_and_order(tmp_path: Path) -> None:
    p = tmp_path / "truth.csv"
    p.write_text("yaw,t,extra,y,x\n0.5,1.0,z,2.0,3.0\n")
    t, poses = read_trajectory_csv(p)
    assert t.tolist() == [1.0] and poses.tolist() == [[3.0, 2.0, 0.5]]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty file"),
        ("t,x,y\n1,2,3\n", r":1: header .* lacks column\(s\) yaw"),
        ("t,x,y,yaw\n1,2,3\n", ":2: 3 fields"),
        ("t,x,y,yaw\n1,2,3,4\n1,a,3,4\n", ":3: a t/x/y/yaw value is not a number"),
        ("t,x,y,yaw\n1,2,nan,4\n", ":2: .* not finite"),
        ("t,x,y,yaw\n", "no poses"),
    ],
)
def test_malformed(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        read_trajectory_csv(p)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read"):
        read_trajectory_csv(tmp_path / "none.csv")
