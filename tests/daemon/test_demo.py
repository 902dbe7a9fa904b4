"""``carslam demo`` end to end: simulator + fake STM32 + daemon + teleop client over ZeroMQ."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from carslam.cli import main
from carslam.commands.demo import print_end_to_end, run_end_to_end
from carslam.io.mapfiles import load_map
from carslam.io.trajectory import read_trajectory_csv
from firmware_protocol.recording import Recording

pytestmark = pytest.mark.slow


def test_end_to_end_maps_the_office_and_matches_the_truth(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    log = io.StringIO()
    summary = run_end_to_end(out, duration_s=12.0, viewer="off", log=log)
    assert summary["problems"] == [], summary["problems"]
    for name in ("map.png", "map.pgm", "map.yaml", "trajectory.csv", "online.csv"):
        assert (out / name).is_file(), name
    occ, _ = load_map(out / "map.yaml")
    assert (occ == 100).sum() > 100  # walls
    t, _poses = read_trajectory_csv(out / "trajectory.csv")
    assert len(t) >= 30
    assert summary["accuracy"]["ate_rmse_m"] < 0.3
    assert summary["teleop_commands"] >= 100  # 20 Hz over ZeroMQ, like the viewer
    assert summary["receive_stats"]["lost_frames"] == 0
    # the daemon's loop from READY=1 on: no hold-up near the firmware's 200 ms deadman (the
    # simulator's kernels, once loaded by its thread after READY=1, held it 0.24-0.6 s)
    assert summary["daemon"]["teleop"]["loop_longest_gap_s"] < 0.15
    rec = Recording.open(out / "recording")
    assert rec.truth is not None and len(rec.truth) > 1000 and rec.world is not None
    assert "driving the 'office' route" in log.getvalue()
    text = io.StringIO()
    print_end_to_end(summary, text)
    assert "ATE RMSE" in text.getvalue() and "OK:" in text.getvalue()


def test_demo_command_with_faults_reports_and_counts(tmp_path: Path) -> None:
    report = tmp_path / "demo.json"
    args = ["demo", "--duration", "6", "--out", str(tmp_path / "o"), "--viewer", "off"]
    args += ["--faults", "drop=0.05,crc=0.02,dup=0.02", "--quiet", "--report", str(report)]
    rc = main(args)
    assert rc == 0
    doc = json.loads(report.read_text())
    assert doc["problems"] == []
    assert doc["receive_stats"]["crc_errors"] == doc["faults"]["expected"]["crc_errors"]
