"""``carslam demo``: the fake STM32 decoded live by the receive pipeline."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from carslam.cli import main
from carslam.commands.demo import run_demo
from firmware_protocol.faults import FaultInjector
from firmware_protocol.recording import Recording, is_host_frame


def test_demo_decodes_and_drives(tmp_path: Path) -> None:
    out = io.StringIO()
    summary = run_demo(2.2, record=tmp_path / "rec", out=out)
    assert summary["problems"] == []
    assert summary["stm32_state"] == "DRIVING"
    assert summary["scans_complete"] >= 10 and summary["scans_partial"] == 0
    assert 700 < summary["frames_per_s"] < 900  # ~780/s from the STM32
    assert summary["distance_from_pulses_m"] > 0.3
    lines = out.getvalue().splitlines()
    assert 1 <= len(lines) <= 3 and all("frames/s" in line for line in lines)
    assert "DRIVING" in lines[-1]
    # the recording has both directions
    msgs = list(Recording.open(tmp_path / "rec").messages())
    host = [m for m in msgs if is_host_frame(m)]
    assert len(host) == summary["frames_sent_by_host"]
    assert len(msgs) - len(host) == summary["frames_received"]


@pytest.mark.slow
def test_demo_with_faults_counts_match(tmp_path: Path) -> None:
    faults = FaultInjector("drop=0.03,crc=0.01,dup=0.01,dlc=0.01,unknown=0.01,reset@1.5", seed=2)
    summary = run_demo(3.0, faults=faults)
    assert summary["problems"] == []
    assert summary["receive_stats"]["stm32_resets"] == 1
    assert summary["stm32_state"] == "DRIVING"  # the host brought it back after the reset


def test_demo_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report = tmp_path / "demo.json"
    assert main(["demo", "--duration", "1.2", "--quiet", "--report", str(report)]) == 0
    assert "OK: the receive pipeline decoded" in capsys.readouterr().out
    assert json.loads(report.read_text())["scans_complete"] >= 4
