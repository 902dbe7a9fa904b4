"""The daemon's bus recording is a recording as docs/protocol.md defines it (candump -l)."""

from __future__ import annotations

import asyncio
import re
import sys
from pathlib import Path

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Harness, make_config

from carslam.daemon import RotatingCandumpRecorder, recording_channel
from firmware_protocol.recording import Recording, is_host_frame

#: a candump -l line exactly: (sec.usec) iface id#data -- nothing after the data
CANDUMP_LINE = re.compile(r"^\(\d{10}\.\d{6}\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")


def _msg(
    ts: float, fid: int, data: bytes = b"\x01\x02", channel: str | int | None = None
) -> can.Message:
    return can.Message(
        timestamp=ts, arbitration_id=fid, data=data, is_extended_id=False, channel=channel
    )


def test_recorder_writes_one_channel_no_direction_and_error_classes(tmp_path: Path) -> None:
    rec = RotatingCandumpRecorder(tmp_path / "bus.log", max_bytes=1_000_000, channel="can0")
    rec.on_message_received(_msg(10.0, 0x100, channel="vcan-x"))
    sent = _msg(10.001, 0x080)
    sent.is_rx = False
    rec.on_message_received(sent)
    err = can.Message(timestamp=10.002, arbitration_id=0x40, is_error_frame=True, dlc=8)
    err.data = bytearray(b"\x00\x10\x00\x00\x00\x00\x00\x00")
    rec.on_message_received(err)
    rec.on_message_received(_msg(9.5, 0x101, channel=3))  # older: written in time order
    rec.stop()
    lines = (tmp_path / "bus.log").read_text("ascii").splitlines()
    assert lines == [
        "(0000000010.000000) can0 100#0102",
        "(0000000010.001000) can0 080#0102",
        "(0000000010.002000) can0 20000040#0010000000000000",
        "(0000000010.002000) can0 101#0102",
    ]
    assert rec.timestamps_adjusted == 1 and rec.frames == 4


def test_recorder_rotates_by_size_and_keeps_every_frame(tmp_path: Path) -> None:
    rec = RotatingCandumpRecorder(tmp_path / "bus.log", max_bytes=200, channel="can0")
    for i in range(40):
        rec.on_message_received(_msg(100.0 + i * 0.01, 0x100 + i % 8))
    rec.stop()
    files = rec.files()
    assert rec.rollovers >= 5 and len(files) == rec.rollovers + 1
    assert all(p.stat().st_size <= 200 for p in files)
    assert all(re.fullmatch(r"bus_\d{4}-\d\d-\d\dT\d{6}_#\d{3}\.log", p.name) for p in files[:-1])
    ids = [m.arbitration_id for p in files for m in Recording.open(p).messages()]
    assert ids == [0x100 + i % 8 for i in range(40)]


def test_recording_channel_is_the_car_interface_name() -> None:
    assert recording_channel(make_config(can={"interface": "socketcan"}).can) == "can0"
    sock = make_config(can={"interface": "socketcan", "channel": "can1"}).can
    assert recording_channel(sock) == "can1"
    assert recording_channel(make_config(can={"channel": "t-virtual-7"}).can) == "can0"


@pytest.mark.slow
def test_recorded_daemon_run_is_a_candump_recording(tmp_path: Path) -> None:
    cfg = make_config(can={"record_path": "bus.log", "record_max_bytes": 10_000_000})

    async def main() -> None:
        async with Harness(tmp_path, config=cfg) as h:
            await h.run_for(1.5)
            err = can.Message(arbitration_id=0x80, is_error_frame=True, dlc=8)
            err.data = bytearray(b"\x00\x00\x08\x02\x00\x00\x00\x00")  # bus error, bit stuff
            h.stm_bus.send(err)
            await h.run_for(0.5)

    asyncio.run(main())
    log_path = tmp_path / "state" / "bus.log"
    lines = log_path.read_text("ascii").splitlines()
    parsed = [CANDUMP_LINE.match(line) for line in lines]
    assert all(parsed), [line for line, m in zip(lines, parsed, strict=True) if not m][:3]
    assert {m.group(1) for m in parsed if m} == {"can0"}  # one bus, one name
    assert "20000080#0000080200000000" in {f"{m.group(2)}#{m.group(3)}" for m in parsed if m}
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "can.log").write_bytes(log_path.read_bytes())
    rec = Recording.open(folder, strict=True)
    msgs = list(rec.messages())
    assert len(msgs) == len(lines) and not rec.errors.count
    errors = [m for m in msgs if m.is_error_frame]
    assert [(m.arbitration_id, bytes(m.data)) for m in errors] == [
        (0x80, b"\x00\x00\x08\x02\x00\x00\x00\x00")
    ]
    assert sum(is_host_frame(m) for m in msgs) >= 80  # the daemon's own DRIVE_CMD + heartbeats
    stamps = [m.timestamp for m in msgs]
    assert stamps == sorted(stamps)
