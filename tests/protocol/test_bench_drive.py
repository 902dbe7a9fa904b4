"""The emulated drive (the ingest benchmark's and these tests' drive) carries the contract's mix."""

from __future__ import annotations

from collections import Counter

import pytest

from firmware_protocol import codec
from firmware_protocol.frames import Stm32State, Stm32Status
from firmware_protocol.stm32 import EmulatedDrive, emulate_drive


def test_traffic_mix_matches_the_contract() -> None:
    seconds = 10.0
    msgs = emulate_drive(seconds, seed=3)
    per_s = {k: v / seconds for k, v in Counter(m.arbitration_id for m in msgs).items()}
    assert per_s[0x100] == pytest.approx(100, abs=0.2)
    assert per_s[0x0A0] == pytest.approx(10, abs=0.2)
    assert per_s[0x080] == pytest.approx(50, abs=0.2)
    assert per_s[0x090] == pytest.approx(10, abs=0.2)
    assert per_s[0x081] == pytest.approx(2, abs=0.2)
    assert per_s[0x200] == pytest.approx(5.5, abs=0.15)
    assert per_s[0x201] == pytest.approx(5.5 * 120, rel=0.03)
    assert sum(per_s.values()) == pytest.approx(840, rel=0.03)
    stamps = [m.timestamp for m in msgs]
    assert stamps == sorted(stamps)
    for m in msgs[:2000]:
        codec.decode(m, check_crc=True)


def test_reset_restarts_the_stm32_side() -> None:
    car = EmulatedDrive(seed=0)
    car.messages(1.0)
    car.reset(1.0)
    after = car.messages(1.2)
    first = codec.decode(after[0])
    assert isinstance(first, Stm32Status) and first.state == Stm32State.BOOT
    assert first.counter == 0
    odo = [codec.decode(m) for m in after if m.arbitration_id == 0x100]
    assert odo[0].counter == 0 and odo[0].tick_ms == 0  # type: ignore[union-attr]
