"""emulate_drive / EmulatedDrive: a whole drive, both directions, offline.

This is the drive the ingest benchmark measures and protocol tests feed to the receiver, so it
must carry the contract's traffic mix (docs/protocol.md) and behave like the firmware at
resets and under faults.
"""

from __future__ import annotations

from collections import Counter
from itertools import pairwise

import pytest

from firmware_protocol import codec
from firmware_protocol.frames import (
    AuxCmd,
    DriveCmd,
    HostHeartbeat,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.receiver import FrameReceiver
from firmware_protocol.stm32 import DRIVE_T0, EmulatedDrive, emulate_drive


def test_traffic_mix_matches_the_contract() -> None:
    seconds = 10.0
    msgs = emulate_drive(seconds, seed=3)
    per_s = {k: v / seconds for k, v in Counter(m.arbitration_id for m in msgs).items()}
    assert per_s[Odometry.FRAME_ID] == pytest.approx(100, abs=0.2)
    assert per_s[Stm32Status.FRAME_ID] == pytest.approx(10, abs=0.2)
    assert per_s[DriveCmd.FRAME_ID] == pytest.approx(50, abs=0.2)
    assert per_s[HostHeartbeat.FRAME_ID] == pytest.approx(10, abs=0.2)
    assert per_s[AuxCmd.FRAME_ID] == pytest.approx(2, abs=0.2)
    assert per_s[LidarScanHeader.FRAME_ID] == pytest.approx(5.5, abs=0.15)
    assert per_s[LidarScanTrailer.FRAME_ID] == pytest.approx(5.5, abs=0.15)
    assert per_s[LidarSegment.FRAME_ID] == pytest.approx(5.5 * 120, rel=0.03)
    assert sum(per_s.values()) == pytest.approx(840, rel=0.03)
    stamps = [m.timestamp for m in msgs]
    assert stamps == sorted(stamps) and stamps[0] == DRIVE_T0
    for m in msgs:
        codec.decode(m, check_crc=True)


def test_deterministic_per_seed() -> None:
    a, b, c = emulate_drive(1.0, seed=5), emulate_drive(1.0, seed=5), emulate_drive(1.0, seed=6)
    assert [bytes(m.data) for m in a] == [bytes(m.data) for m in b]
    assert [bytes(m.data) for m in a] != [bytes(m.data) for m in c]


def test_the_host_arms_the_stm32_and_it_drives() -> None:
    drive = EmulatedDrive(seed=1)
    msgs = drive.messages(2.0)
    assert drive.emulator.state == Stm32State.DRIVING
    assert drive.emulator.stats()["rx_dropped"] == {}  # every host frame valid
    cmds = [codec.decode(m) for m in msgs if m.arbitration_id == DriveCmd.FRAME_ID]
    assert cmds[0].enable == 0 and cmds[-1].enable == 1  # type: ignore[union-attr]
    assert drive.source.v_m_s > 0.1  # type: ignore[attr-defined]


def test_a_clean_drive_is_received_without_loss() -> None:
    msgs = emulate_drive(3.0, seed=4)
    rx = FrameReceiver()
    rx.feed_many(msgs)
    rx.flush()
    s = rx.stats
    assert s.frames == len(msgs)
    assert (s.lost_frames, s.crc_errors, s.duplicates, s.stm32_resets) == (0, 0, 0, 0)
    assert s.scans_complete >= 16


@pytest.mark.parametrize("later", [False, True])
def test_reset_restarts_the_stm32_side(later: bool) -> None:
    drive = EmulatedDrive(seed=0)
    before = drive.messages(1.0)
    if later:
        drive.reset(1.0 + 1e-12)  # "now", within rounding
    else:
        drive.reset()
    after = drive.messages(1.2)
    first = codec.decode(after[0])
    assert isinstance(first, Stm32Status) and first.state == Stm32State.BOOT
    assert first.counter == 0 and after[0].timestamp == pytest.approx(DRIVE_T0 + 1.0)
    odo = [codec.decode(m) for m in after if m.arbitration_id == Odometry.FRAME_ID]
    assert odo[0].counter == 0 and odo[0].tick_ms == 0  # type: ignore[union-attr]
    # the host side goes on: its counters continue across the STM32's reset
    host = [
        codec.decode(m).counter  # type: ignore[union-attr]
        for m in before + after
        if m.arbitration_id == DriveCmd.FRAME_ID
    ]
    assert all((b - a) % 16 == 1 for a, b in pairwise(host))
    rx = FrameReceiver()
    rx.feed_many(before + after)
    assert rx.stats.stm32_resets == 1 and rx.stats.lost_frames == 0
    with pytest.raises(ValueError, match=r"already at 1\.2"):
        drive.reset(0.5)


def test_scheduled_reset_and_faults_are_what_the_receiver_counts() -> None:
    drive = EmulatedDrive(seed=9, faults="drop=0.02,crc=0.01,dup=0.01,unknown=0.01")
    drive.reset(1.234, watchdog=True)
    msgs = drive.messages(4.0) + drive.flush()
    assert drive.emulator.watchdog_resets == 1
    rx = FrameReceiver()
    rx.feed_many(msgs)
    rx.flush()
    assert drive.faults is not None
    expected = drive.faults.report()["expected"]
    s = rx.stats.as_dict()
    for key in ("crc_errors", "duplicates", "unknown_ids", "stm32_resets"):
        assert s[key] == expected[key], key
    assert expected["crc_errors"] > 0 and expected["duplicates"] > 0


def test_bad_duration() -> None:
    with pytest.raises(ValueError, match="duration_s must be >= 0"):
        emulate_drive(float("nan"))
