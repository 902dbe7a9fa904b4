"""``carslam replay`` reports the same relation-free consistency check as ``carslam map``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "daemon"))

from recorded import make_recording

from carslam.cli import main

pytestmark = pytest.mark.slow


def test_replay_and_map_report_the_same_consistency(tmp_path: Path) -> None:
    drive = tmp_path / "drive"
    drive.mkdir()
    make_recording(drive, 40.0, seed=2)  # long enough to travel past the exclusion
    cfg = tmp_path / "c.toml"
    # replay gives what the daemon did (no pose graph): compared with the filter's own poses
    cfg.write_text(
        "[slam]\nparticles = 8\nparticles_min = 2\nparticles_max = 16\npose_graph = false\n"
    )
    a, b = tmp_path / "map", tmp_path / "replay"
    assert main(["map", str(drive), "--out", str(a), "--config", str(cfg), "--no-progress"]) == 0
    assert main(["replay", str(drive), "--out", str(b), "--config", str(cfg), "--no-progress"]) == 0
    ca = json.loads((a / "stats.json").read_text())["consistency"]
    cb = json.loads((b / "stats.json").read_text())["consistency"]
    assert ca["checked_scans"] > 0
    for c in (ca, cb):
        c.pop("cpu_s")
    assert ca == cb  # same trajectory, same scans: the same check
