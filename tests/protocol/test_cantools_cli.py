"""`candump -l` logs of our bus decode with `cantools decode dbc/carslam.dbc`."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import can
import pytest

from firmware_protocol import codec
from firmware_protocol.frames import Odometry, Stm32Status
from firmware_protocol.stm32 import emulate_drive

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "carslam.dbc"


def _cantools(*args: str, stdin: Path | None = None) -> subprocess.CompletedProcess[str]:
    with open(stdin or "/dev/null", encoding="utf-8") as inp:
        return subprocess.run(
            [sys.executable, "-m", "cantools", *args],
            stdin=inp,
            capture_output=True,
            text=True,
            check=False,
            timeout=120,
        )


@pytest.mark.slow
def test_cantools_decode_candump_log(tmp_path: Path) -> None:
    msgs = emulate_drive(0.25, seed=1)
    log = tmp_path / "can.log"
    special = codec.encode(
        Odometry(gyro_z=-262, wheel_speed=55, tick_ms=2047, reverse=1, counter=7),
        timestamp=msgs[-1].timestamp + 0.001,
    )
    error = can.Message(
        timestamp=special.timestamp + 0.001,
        is_error_frame=True,
        arbitration_id=0x20000080,
        data=bytes(8),
    )
    unknown = can.Message(timestamp=error.timestamp, arbitration_id=0x3F0, data=bytes(8),
                          is_extended_id=False)  # fmt: skip
    with can.CanutilsLogWriter(str(log), channel="can0") as writer:
        for msg in [*msgs, special, error, unknown]:
            writer.on_message_received(msg)
    text = log.read_text(encoding="utf-8")
    assert "can0 100#" in text and "can0 201#" in text

    done = _cantools("decode", str(DBC), stdin=log)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    for name in ("STM32_STATUS(", "ODOMETRY(", "LIDAR_SCAN_HEADER(", "LIDAR_SEGMENT(",
                 "DRIVE_CMD(", "HOST_HEARTBEAT(", "AUX_CMD("):  # fmt: skip
        assert name in out, name
    assert "state: BOOT" in out
    assert "period: 181820 us" in out
    gyro = [float(v) for v in re.findall(r"gyro_z: (\S+) deg/s", out)]
    assert min(abs(g + 2.0) for g in gyro) < 1e-9  # -262 LSB = -2 deg/s
    assert "tick_ms: 2047 ms" in out and "reverse: reverse" in out
    assert "n_bins: 360" in out
    assert "host_state: RUNNING" in out and "cpu_load: 35.0 %" in out
    # every frame of the log was decoded, none dropped silently
    assert out.count("LIDAR_SEGMENT(") == sum(1 for m in msgs if m.arbitration_id == 0x201)


@pytest.mark.slow
def test_cantools_decode_plain_candump_output(tmp_path: Path) -> None:
    """`candump can0 | cantools decode dbc/carslam.dbc` (candump's default format)."""
    lines = []
    for frame in (Stm32Status(state=3, fault_flags=8, counter=2), Odometry(gyro_z=131)):
        data = " ".join(f"{b:02X}" for b in codec.encode_data(frame))
        lines.append(f"  can0  {frame.FRAME_ID:03X}   [8]  {data}")
    log = tmp_path / "candump.txt"
    log.write_text("\n".join(lines) + "\n", encoding="utf-8")
    done = _cantools("decode", "--single-line", str(DBC), stdin=log)
    assert done.returncode == 0, done.stderr
    assert "STM32_STATUS(state: FAILSAFE, fault_flags: cmd_timeout" in done.stdout
    gyro = re.search(r"ODOMETRY\(gyro_z: (\S+) deg/s", done.stdout)
    assert gyro is not None and abs(float(gyro.group(1)) - 1.0) < 1e-9


@pytest.mark.slow
def test_cantools_dump_lists_our_messages() -> None:
    done = _cantools("dump", str(DBC))
    assert done.returncode == 0, done.stderr
    for name in ("STM32_STATUS", "ODOMETRY", "LIDAR_SEGMENT", "DRIVE_CMD", "0x201"):
        assert name in done.stdout
