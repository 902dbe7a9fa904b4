"""The receiver against the fake STM32 and its fault injector: counts equal injections."""

from __future__ import annotations

import can
import pytest

from firmware_protocol import codec
from firmware_protocol.frames import DriveCmd
from firmware_protocol.receiver import FrameReceiver, Stm32ResetEvent
from firmware_protocol.scan import ReassembledScan

stm32 = pytest.importorskip("firmware_protocol.stm32")
faults = pytest.importorskip("firmware_protocol.faults")
source = pytest.importorskip("firmware_protocol.source")


def _run(seconds: float, spec: str | None, seed: int = 3) -> tuple[list[can.Message], object]:
    injector = faults.FaultInjector(spec, seed=seed) if spec else None
    emu = stm32.Stm32Emulator(source.CircleSource(), faults=injector)
    msgs: list[can.Message] = []
    for k in range(int(seconds * 50)):
        t = k * 0.02
        cmd = codec.encode(DriveCmd(throttle=20, enable=1 if k > 5 else 0, counter=k & 0xF), t)
        emu.handle(cmd, t)
        msgs.extend(emu.advance(t + 0.02))
    msgs.extend(emu.flush())
    return msgs, injector


def test_clean_emulator_stream() -> None:
    msgs, _ = _run(3.0, None)
    rx = FrameReceiver()
    events = rx.feed_many(msgs)
    scans = [e for e in events if isinstance(e, ReassembledScan)]
    # the drive ends inside a revolution: the last one may be cut short
    assert len(scans) >= 15 and all(s.complete for s in scans[:-1])
    stats = rx.stats.as_dict()
    for key in (
        "crc_errors",
        "dlc_errors",
        "duplicates",
        "counter_values_missing",
        "unknown_ids",
        "lost_frames",
        "stm32_resets",
        "checksum_mismatches",
        "orphan_segments",
    ):
        assert stats[key] == 0, key


def test_counts_equal_injected() -> None:
    spec = (
        "drop=0.02,crc=0.01,dup=0.01,reorder=0.02,dlc=0.01,unknown=0.01,reset@5.0,silence=1.0@9.0"
    )
    msgs, injector = _run(12.0, spec)
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many(msgs)
    got = rx.stats.as_dict()
    expected = injector.report()["expected"]  # type: ignore[attr-defined]
    compared = {k: (got[k], v) for k, v in expected.items() if k in got}
    assert {"crc_errors", "lost_frames", "counter_values_missing", "stm32_resets"} <= set(compared)
    assert all(a == b for a, b in compared.values()), compared
    assert sum(isinstance(e, Stm32ResetEvent) for e in events) == 1


def test_watchdog_reset_event() -> None:
    msgs, _ = _run(2.5, "wdreset@1.0")
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many(msgs)
    resets = [e for e in events if isinstance(e, Stm32ResetEvent)]
    assert len(resets) == 1 and resets[0].watchdog
    assert resets[0].timestamp == pytest.approx(1.0, abs=0.11)
    s = rx.stats
    assert (s.stm32_resets, s.lost_frames, s.counter_values_missing, s.duplicates) == (1, 0, 0, 0)
