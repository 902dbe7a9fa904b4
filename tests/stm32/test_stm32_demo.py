"""``carslam demo``: the fake STM32 decoded live by the receive pipeline."""

from __future__ import annotations

import io
import json
from pathlib import Path

import can
import pytest

from carslam.cli import main
from carslam.commands.demo import run_demo
from firmware_protocol.codec import decode
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import AuxCmd, DriveCmd, HostHeartbeat, HostState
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
    _assert_sim_host_schedule(host)


def _assert_sim_host_schedule(host: list[can.Message]) -> None:
    """The host frames are SimHost's: the daemon's schedule, alive counters, re-arm rule."""
    frames = [decode(m) for m in host]
    kinds = [type(f) for f in frames]
    n_drive, n_hb, n_aux = (kinds.count(k) for k in (DriveCmd, HostHeartbeat, AuxCmd))
    assert n_drive >= 100
    assert n_hb == pytest.approx(n_drive / 5, abs=1)  # one heartbeat every 5th 20 ms tick
    # AUX_CMD every 500 ms (25 ticks), the lights being unchanged
    assert n_drive / 25 <= n_aux <= n_drive / 25 + 3
    for kind in (DriveCmd, HostHeartbeat, AuxCmd):
        counters = [f.counter for f in frames if isinstance(f, kind)]
        assert counters == [k % 16 for k in range(len(counters))], kind
    drives = [f for f in frames if isinstance(f, DriveCmd)]
    assert drives[0].enable == 0 and drives[-1].enable == 1
    assert all(f.host_state == HostState.RUNNING for f in frames if isinstance(f, HostHeartbeat))
    aux = [f for f in frames if isinstance(f, AuxCmd)]
    assert aux and all(f.headlights == 0 and f.brake_light == 0 for f in aux)  # moving: off


@pytest.mark.slow
def test_demo_with_faults_counts_match(tmp_path: Path) -> None:
    faults = FaultInjector("drop=0.03,crc=0.01,dup=0.01,dlc=0.01,unknown=0.01,reset@1.5", seed=2)
    summary = run_demo(3.0, faults=faults)
    assert summary["problems"] == []
    assert summary["receive_stats"]["stm32_resets"] == 1
    assert summary["stm32_state"] == "DRIVING"  # the host brought it back after the reset


def test_demo_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    cwd = tmp_path / "cwd"  # a relative default output would land here, not in the checkout
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    report = tmp_path / "demo.json"
    args = ["demo", "--decode-only", "--duration", "1.2", "--quiet", "--out", str(tmp_path / "o")]
    assert main([*args, "--report", str(report), "--record", str(tmp_path / "rec")]) == 0
    assert "OK: the receive pipeline decoded" in capsys.readouterr().out
    assert json.loads(report.read_text())["scans_complete"] >= 4
    assert Recording.open(tmp_path / "rec").meta  # the recording went where it was told
    assert list(cwd.iterdir()) == []
