"""Error frames, bus-off and failing sends: counted, reported, never a crash."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import make_config, unique_channel

from carslam.daemon import Daemon
from firmware_protocol.frames import HostState


class FailingBus(VirtualBus):
    """A virtual bus whose sends fail like SocketCAN's ENOBUFS / no-ACK."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Transmit buffer full [Error Code 105]")


def test_failing_sends_and_bus_off_are_counted(tmp_path: Path) -> None:
    async def main() -> dict[str, Any]:
        channel = unique_channel()
        bus = FailingBus(channel=channel)
        other = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        daemon = Daemon(
            make_config(), bus=bus, serve=False, state_dir=tmp_path, notify=lambda **k: 0
        )
        task = asyncio.create_task(daemon.run())
        await asyncio.wait_for(daemon.ready.wait(), 120)
        await asyncio.sleep(0.3)
        # a bus-off error frame (SocketCAN class CAN_ERR_BUSOFF) and a controller problem
        other.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8))
        other.send(can.Message(arbitration_id=0x04, is_error_frame=True, dlc=8))
        await asyncio.sleep(0.3)
        stats = daemon.stats()
        reasons = daemon.degraded_reasons
        state = daemon.host_state
        daemon.request_stop()
        await task
        bus.shutdown()
        other.shutdown()
        return {"stats": stats, "reasons": reasons, "state": state}

    r = asyncio.run(main())
    st = r["stats"]
    assert st["daemon"]["send_failures"] >= 20  # 50 Hz DRIVE_CMD + heartbeats, all failed
    assert st["daemon"]["frames_sent"] == 0
    assert st["can"]["error_frames"] == 2
    assert st["gateway"]["bus_off"] == 1 and st["gateway"]["error_classes"]["controller"] == 1
    assert r["state"] == HostState.DEGRADED
    assert {"can_bus_off", "can_send_failing"} <= set(r["reasons"])


def test_unopenable_bus_is_retried_with_a_clear_status(tmp_path: Path) -> None:
    notes: list[dict[str, Any]] = []

    async def main() -> None:
        cfg = make_config(can={"interface": "socketcan", "channel": "no-such-can9"})
        daemon = Daemon(cfg, serve=False, state_dir=tmp_path, notify=lambda **k: notes.append(k))
        task = asyncio.create_task(daemon.run())
        for _ in range(600):
            if daemon.counters.bus_open_failures >= 1:
                break
            await asyncio.sleep(0.1)
        assert not daemon.ready.is_set()
        daemon.request_stop()
        await asyncio.wait_for(task, 30)

    asyncio.run(main())
    status = [n["STATUS"] for n in notes if "STATUS" in n]
    assert any("waiting for the CAN bus" in s and "no-such-can9" in s for s in status)
    assert not any(n.get("READY") for n in notes)


@pytest.mark.parametrize("bad", [b"\x01\x02", b"\x00" * 8])
def test_garbage_frames_never_raise(tmp_path: Path, bad: bytes) -> None:
    async def main() -> dict[str, Any]:
        channel = unique_channel()
        bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        other = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        daemon = Daemon(
            make_config(), bus=bus, serve=False, state_dir=tmp_path, notify=lambda **k: 0
        )
        task = asyncio.create_task(daemon.run())
        await asyncio.wait_for(daemon.ready.wait(), 120)
        for fid in (0x100, 0x0A0, 0x200, 0x201, 0x202, 0x7FF, 0x080):
            other.send(can.Message(arbitration_id=fid, data=bad, is_extended_id=False))
        other.send(can.Message(arbitration_id=0x1234567, data=bad, is_extended_id=True))
        other.send(can.Message(arbitration_id=0x100, is_remote_frame=True, is_extended_id=False))
        await asyncio.sleep(0.3)
        stats = daemon.stats()
        daemon.request_stop()
        await task
        bus.shutdown()
        other.shutdown()
        return stats

    st = asyncio.run(main())
    c = st["can"]
    assert c["frames"] == 9
    assert (
        c["dlc_errors"]
        + c["crc_errors"]
        + c["unknown_ids"]
        + c["remote_frames"]
        + c["malformed_frames"]
        + c.get("dlc_errors_segment", 0)
        + c["orphan_segments"]
        + c["duplicates"]
        >= 8
    )
    assert st["daemon"]["receive_errors"] == 0
