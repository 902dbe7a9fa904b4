"""FrameReceiver: the whole pipeline on emulated drives with exactly known faults."""

from __future__ import annotations

import itertools

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.frames import (
    DriveCmd,
    LidarScanHeader,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.receiver import FrameEvent, FrameReceiver, Stm32ResetEvent
from firmware_protocol.scan import ReassembledScan
from firmware_protocol.stats import STATS_KEYS
from firmware_protocol.stm32 import EmulatedDrive, emulate_drive

REQUIRED_KEYS = [
    "frames", "crc_errors", "dlc_errors", "duplicates", "counter_values_missing",
    "lost_frames", "unknown_ids", "error_frames", "stm32_resets", "scans_complete",
    "scans_partial", "scans_dropped", "checksum_mismatches",
]  # fmt: skip


@pytest.fixture(scope="module")
def drive() -> list[can.Message]:
    """3 s of traffic, cut after the last complete revolution."""
    msgs = emulate_drive(3.0, seed=4)
    last_trailer = max(i for i, m in enumerate(msgs) if m.arbitration_id == 0x202)
    return msgs[: last_trailer + 1]


def _copy(msg: can.Message, data: bytes | None = None) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=False,
        data=msg.data if data is None else data,
    )


def test_stats_names() -> None:
    assert list(STATS_KEYS[: len(REQUIRED_KEYS)]) == REQUIRED_KEYS
    assert set(REQUIRED_KEYS) <= set(FrameReceiver().stats.as_dict())


def test_clean_drive(drive: list[can.Message]) -> None:
    rx = FrameReceiver()
    events = rx.feed_many(drive)
    scans = [e for e in events if isinstance(e, ReassembledScan)]
    frames = [e for e in events if isinstance(e, FrameEvent)]
    n_rev = sum(1 for m in drive if m.arbitration_id == LidarScanHeader.FRAME_ID)
    assert len(scans) == n_rev >= 16
    assert all(s.complete for s in scans)
    assert [s.scan_id for s in scans] == list(range(n_rev))
    odo = [e for e in frames if isinstance(e.frame, Odometry)]
    assert len(odo) == sum(1 for m in drive if m.arbitration_id == 0x100)
    assert all(a.timestamp < b.timestamp for a, b in itertools.pairwise(odo))
    # no lidar frames as events by default; host frames are decoded too
    assert not any(isinstance(e.frame, LidarSegment | LidarScanHeader) for e in frames)
    assert any(isinstance(e.frame, DriveCmd) for e in frames)
    d = rx.stats.as_dict()
    assert d["frames"] == len(drive)
    assert d["scans_complete"] == n_rev
    bad = {k: v for k, v in d.items() if k not in ("frames", "scans_complete") and v}
    assert bad == {}


def test_lidar_frames_option(drive: list[can.Message]) -> None:
    events = FrameReceiver(lidar_frames=True).feed_many(drive[:300])
    kinds = {type(e.frame) for e in events if isinstance(e, FrameEvent)}
    assert LidarSegment in kinds and LidarScanHeader in kinds


def test_injected_faults_are_counted_exactly(drive: list[can.Message]) -> None:
    """Drops, CRC, DLC, duplicates, unknown ids, error frames: every count exact."""
    rng = np.random.default_rng(11)
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    for i, m in enumerate(drive):
        first.setdefault(m.arbitration_id, i)
        last[m.arbitration_id] = i
    out: list[can.Message] = []
    n = dict.fromkeys(("drop", "crc", "dlc", "dup", "unknown", "error", "seg_drop"), 0)
    prev_bad: dict[int, bool] = {}
    for i, msg in enumerate(drive):
        fid = msg.arbitration_id
        u = rng.random()
        if fid == 0x201:
            if u < 0.01:
                n["seg_drop"] += 1
                continue
            out.append(msg)
            continue
        # E2E frames: the first and last of each id stay intact (a gap needs a good frame on
        # both sides), lidar header/trailer only get duplicated, never two faults in a row
        protected = i in (first[fid], last[fid]) or prev_bad.get(fid, False)
        prev_bad[fid] = False
        if not protected and fid not in (0x200, 0x202) and u < 0.05:
            prev_bad[fid] = True
            if u < 0.02:
                n["drop"] += 1
            elif u < 0.04:
                data = bytearray(msg.data)
                data[7] ^= 0x5A
                out.append(_copy(msg, bytes(data)))
                n["crc"] += 1
            else:
                out.append(_copy(msg, bytes(msg.data[:5])))
                n["dlc"] += 1
            continue
        out.append(msg)
        if u < 0.06:
            out.append(_copy(msg))
            n["dup"] += 1
        elif u < 0.07:
            out.append(
                can.Message(
                    timestamp=msg.timestamp,
                    arbitration_id=0x3F1,
                    data=bytes(8),
                    is_extended_id=False,
                )
            )
            n["unknown"] += 1
        elif u < 0.08:
            out.append(
                can.Message(
                    timestamp=msg.timestamp,
                    is_error_frame=True,
                    arbitration_id=0x20000080,
                    data=bytes(8),
                )
            )
            n["error"] += 1
    assert min(n.values()) > 0  # the seed exercises every kind
    rx = FrameReceiver()
    rx.feed_many(out)
    s = rx.stats
    assert s.frames == len(out)
    assert s.crc_errors == n["crc"]
    assert s.dlc_errors == n["dlc"]
    assert s.duplicates == n["dup"]
    assert s.unknown_ids == n["unknown"]
    assert s.error_frames == n["error"]
    assert s.lost_frames == n["drop"]
    assert s.counter_values_missing == n["drop"] + n["crc"] + n["dlc"]
    assert s.segments_missing == n["seg_drop"]
    assert s.scans_headerless == 0 and s.stm32_resets == 0
    n_rev = sum(1 for m in drive if m.arbitration_id == 0x200)
    assert s.scans_complete + s.scans_partial == n_rev
    assert s.scans_dropped == 0


@pytest.mark.parametrize("status_first", [True, False])
def test_reset_is_not_mass_loss(status_first: bool) -> None:
    car = EmulatedDrive(seed=1)
    msgs = car.messages(2.05)
    car.reset(2.05)
    after = car.messages(4.0)
    if not status_first:
        # a firmware that sends a few ODOMETRY frames before its first BOOT status
        first_status = next(i for i, m in enumerate(after) if m.arbitration_id == 0x0A0)
        status = after.pop(first_status)
        after.insert(first_status + 8, status)
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many(msgs + after)
    s = rx.stats
    assert s.stm32_resets == 1
    assert s.lost_frames == 0 and s.counter_values_missing == 0
    assert s.duplicates == 0
    resets = [e for e in events if isinstance(e, Stm32ResetEvent)]
    assert len(resets) == 1 and not resets[0].watchdog
    # scan ids restart and the receiver follows
    scans = [e for e in events if isinstance(e, ReassembledScan)]
    ids = [sc.scan_id for sc in scans]
    drops = [i for i in range(1, len(ids)) if ids[i] < ids[i - 1]]
    assert len(drops) == 1 and ids[drops[0]] == 0
    assert ids[: drops[0]] == list(range(drops[0]))
    assert s.scans_complete >= len(scans) - 1


def test_boot_at_start_is_not_a_reset(drive: list[can.Message]) -> None:
    rx = FrameReceiver()
    rx.feed_many(drive)
    statuses = [m for m in drive if m.arbitration_id == 0x0A0]
    assert codec.decode(statuses[0]).state == Stm32State.BOOT  # type: ignore[union-attr]
    assert rx.stats.stm32_resets == 0


def test_loss_after_reset_still_counted() -> None:
    car = EmulatedDrive(seed=2)
    msgs = car.messages(1.0)
    car.reset(1.0)
    after = car.messages(2.0)
    odo = [i for i, m in enumerate(after) if m.arbitration_id == 0x100]
    del after[odo[20]], after[odo[40] - 1]  # two odometry frames lost after the reset
    rx = FrameReceiver()
    rx.feed_many(msgs + after)
    assert rx.stats.stm32_resets == 1 and rx.stats.lost_frames == 2


def test_bad_input_is_counted() -> None:
    rx = FrameReceiver()
    msgs = [
        can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(8)),
        can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x201, data=bytes(3), is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False, is_fd=True),
    ]
    bad_state = bytearray(codec.encode_data(Stm32Status()))
    bad_state[0] = 0x0C  # state 12 is not in the table
    bad_state[7] = codec.e2e_crc(0x0A0, bad_state)
    msgs.append(can.Message(arbitration_id=0x0A0, data=bytes(bad_state), is_extended_id=False))
    wrong_version = codec.encode(Stm32Status(state=1, protocol_version=2, counter=1))
    msgs.append(wrong_version)
    events = [e for m in msgs for e in rx.feed(m)]
    s = rx.stats
    assert (s.unknown_ids, s.remote_frames, s.dlc_errors_segment) == (3, 1, 1)
    assert s.malformed_frames == 1 and s.protocol_version_mismatches == 1
    assert len(events) == 1  # the wrong-version status is still delivered
    assert len(s.problems) == len(msgs)
    assert "0x0A0" in s.problems[-2]


_ids = st.sampled_from([0x080, 0x081, 0x090, 0x0A0, 0x100, 0x200, 0x201, 0x202, 0x123])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            _ids | st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans(), st.floats(0, 10)
        ),
        max_size=60,
    )
)
def test_random_bytes_never_raise(items: list[tuple[int, bytes, bool, float]]) -> None:
    rx = FrameReceiver()
    for fid, data, fix_crc, t in sorted(items, key=lambda x: x[3]):
        if fix_crc and len(data) == 8 and fid != 0x201:
            data = data[:7] + bytes([codec.e2e_crc(fid, data)])
        for ev in rx.feed(
            can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=False)
        ):
            assert isinstance(ev, FrameEvent | ReassembledScan)
    rx.flush()
    assert rx.stats.frames == len(items)


# -- resets: which frames make a restart recognisable (module doc of receiver.py) ----------------


def _status_after(msgs: list[can.Message], moved_by: int) -> list[can.Message]:
    """A firmware that sends ``moved_by`` frames before its first (BOOT) status."""
    first_status = next(i for i, m in enumerate(msgs) if m.arbitration_id == 0x0A0)
    status = msgs.pop(first_status)
    msgs.insert(first_status + moved_by, status)
    return msgs


def test_boot_status_after_a_status_with_counter_0_is_a_reset() -> None:
    # the STATUS at 1.6 s is the 17th: counter 0; the BOOT status at 1.65 s restarts at 0
    car = EmulatedDrive(seed=3)
    msgs = car.messages(1.65)
    last_status = [m for m in msgs if m.arbitration_id == 0x0A0][-1]
    assert codec.decode(last_status).counter == 0  # type: ignore[union-attr]
    car.reset(1.65)
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many(msgs + car.messages(3.0))
    s = rx.stats
    assert s.stm32_resets == 1
    assert (s.duplicates, s.counter_values_missing, s.lost_frames) == (0, 0, 0)
    boots = [
        e
        for e in events
        if isinstance(e, FrameEvent)
        and isinstance(e.frame, Stm32Status)
        and e.frame.state == Stm32State.BOOT
    ]
    # the first STATUS after the start and after the reset (the host arms the STM32 with its
    # next command): both delivered
    assert [round(e.timestamp - car.t0, 3) for e in boots] == [0.0, 1.65]
    assert sum(isinstance(e, Stm32ResetEvent) for e in events) == 1


def test_repeated_boot_status_is_a_duplicate_not_a_reset() -> None:
    boot = codec.encode(Stm32Status(state=Stm32State.BOOT, battery_mv=7400), 0.0)
    again = _copy(boot)
    again.timestamp = 0.001
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many([boot, again])
    assert rx.stats.duplicates == 1 and rx.stats.stm32_resets == 0
    assert not any(isinstance(e, Stm32ResetEvent) for e in events)
    # same counter, other payload, but not BOOT: still a duplicate (no restart content)
    rx = FrameReceiver()
    idle = codec.encode(Stm32Status(state=Stm32State.IDLE, counter=1), 0.1)
    idle2 = codec.encode(Stm32Status(state=Stm32State.DRIVING, counter=1), 0.11)
    rx.feed_many([boot, idle, idle2])
    assert rx.stats.duplicates == 1 and rx.stats.stm32_resets == 0


def test_odometry_repeat_with_other_payload_needs_restart_content() -> None:
    def odo(t: float, tick_ms: int, counter: int, gyro: int = 0) -> can.Message:
        return codec.encode(Odometry(gyro_z=gyro, tick_ms=tick_ms, counter=counter), t)

    rx = FrameReceiver()
    # counter 0 again with another tick, but a tick far from a restart: a (bad) repeat
    rx.feed_many([odo(0.0, 1600, 0), odo(0.01, 1610, 0)])
    assert rx.stats.duplicates == 1
    rx = FrameReceiver()
    # counter 0 again with a small tick: the restarted odometry stream, accepted
    events = rx.feed_many([odo(0.0, 1600, 0), odo(0.01, 0, 0), odo(0.02, 10, 1)])
    assert rx.stats.duplicates == 0 and rx.stats.counter_values_missing == 0
    assert [e.frame.tick_ms for e in events if isinstance(e, FrameEvent)] == [1600, 0, 10]  # type: ignore[union-attr]
    # a bit-identical repeat stays a repeat whatever its content
    rx = FrameReceiver()
    rx.feed_many([odo(0.0, 0, 0), odo(0.001, 0, 0)])
    assert rx.stats.duplicates == 1


def test_frames_before_the_boot_status_after_a_skip_to_counter_0() -> None:
    # ODOMETRY at 0.31 s is lost, so the one at 0.32 s (counter 0) ends a real skip; the
    # reset at 0.325 s restarts the odometry at counter 0 *before* the BOOT status: the
    # restart is not a repeat of 0.32 s, and the real loss stays counted
    car = EmulatedDrive(seed=5)
    msgs = car.messages(0.321)
    lost = [i for i, m in enumerate(msgs) if m.arbitration_id == 0x100][-2]
    del msgs[lost]
    last_odo = [m for m in msgs if m.arbitration_id == 0x100][-1]
    assert codec.decode(last_odo).counter == 0  # type: ignore[union-attr]
    car.reset(0.325)
    after = _status_after(car.messages(1.5), moved_by=8)
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many(msgs + after)
    s = rx.stats
    assert s.stm32_resets == 1
    assert (s.duplicates, s.counter_values_missing, s.lost_frames) == (0, 1, 1)
    ticks = [
        e.frame.tick_ms
        for e in events
        if isinstance(e, FrameEvent) and isinstance(e.frame, Odometry)
    ]
    assert ticks.count(0) == 2  # boot and restart: both delivered


def test_reset_after_a_real_skip_where_the_tick_wraps_to_0() -> None:
    # ODOMETRY n = 1024 (10.24 s) has counter 0 AND tick 0 without any reset (10240 mod
    # 2048 = 0); n = 1023 is dropped, then the STM32 resets at 10.245 s.  The frame of 10.24 s
    # looks like a restart by counter and tick alone; the tick continuity says it is not.
    stm32 = pytest.importorskip("firmware_protocol.stm32")
    faults = pytest.importorskip("firmware_protocol.faults")
    source = pytest.importorskip("firmware_protocol.source")
    injector = faults.FaultInjector("drop@10.225/odometry,reset@10.245", seed=1)
    emu = stm32.Stm32Emulator(source.CircleSource(), faults=injector, lidar=False)
    msgs: list[can.Message] = []
    for k in range(1, 551):
        t = k * 0.02
        emu.handle(codec.encode(DriveCmd(enable=0, counter=k & 0xF), t), t)
        msgs.extend(emu.advance(t))
    rep = injector.report()
    assert rep["injected"] == {"drop": {"ODOMETRY": 1}} and rep["resets"] == 1
    odo = [
        codec.decode(m) for m in msgs if m.arbitration_id == 0x100 and 10.235 < m.timestamp < 10.242
    ]
    assert [(o.counter, o.tick_ms) for o in odo] == [(0, 0)]  # type: ignore[union-attr]
    rx = FrameReceiver()
    rx.feed_many(msgs)
    s = rx.stats
    assert s.stm32_resets == 1
    assert (s.duplicates, s.counter_values_missing, s.lost_frames) == (0, 1, 1)


def test_restart_frame_before_the_boot_status_keeps_its_counter() -> None:
    # ODOMETRY counter 15 before the reset, the restarted one (counter 0, tick 0) continues
    # the counter but not the tick; it comes before the BOOT status, so the receiver keeps
    # following the restarted counter: the loss of counter 1 after the reset is counted
    def odo(t: float, tick_ms: int, counter: int) -> can.Message:
        return codec.encode(Odometry(tick_ms=tick_ms, counter=counter), t)

    msgs = [
        codec.encode(Stm32Status(state=Stm32State.IDLE, counter=3), 0.0),
        odo(0.01, 2000, 15),
        odo(0.015, 0, 0),  # restarted
        codec.encode(Stm32Status(state=Stm32State.BOOT, counter=0), 0.016),
        odo(0.035, 20, 2),  # counter 1 lost
    ]
    rx = FrameReceiver()
    rx.feed_many(msgs)
    s = rx.stats
    assert s.stm32_resets == 1
    assert (s.duplicates, s.counter_values_missing, s.lost_frames) == (0, 1, 1)
    # the same counter 0 with the tick continuing is no restart: the counter is forgotten at
    # the reset (the real restart is still to come), so the skip after it is not seen
    msgs[2] = odo(0.015, 2010, 0)
    rx = FrameReceiver()
    rx.feed_many(msgs)
    assert rx.stats.stm32_resets == 1 and rx.stats.lost_frames == 0
