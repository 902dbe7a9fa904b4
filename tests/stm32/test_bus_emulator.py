"""The fake STM32 on a real python-can bus (virtual; socketcan with CARSLAM_TEST_INTERFACE).

Each test runs :func:`run_on_bus` in a thread on one bus of ``bus_pair`` and plays the host on
the other.  The same bodies run on ``virtual`` and on SocketCAN ``vcan0`` (see conftest.py).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import can
import pytest
from stm32_helpers import INTERFACE, RECORDERS

from firmware_protocol.codec import decode, encode
from firmware_protocol.e2e import e2e_crc
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import (
    DriveCmd,
    LidarScanHeader,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.recording import Recording, RecordingWriter, replay
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import BusRunSummary, Stm32Emulator, run_on_bus


@contextmanager
def running(
    bus: can.BusABC, emu: Stm32Emulator, duration_s: float, **kw: object
) -> Iterator[dict[str, BusRunSummary]]:
    stop = threading.Event()
    result: dict[str, BusRunSummary] = {}

    def target() -> None:
        result["summary"] = run_on_bus(bus, emu, stop, duration_s=duration_s, **kw)  # type: ignore[arg-type]

    th = threading.Thread(target=target, daemon=True)
    th.start()
    try:
        yield result
    finally:
        th.join(timeout=duration_s + 5)
        stop.set()
        th.join(timeout=5)
        assert not th.is_alive()


def host_loop(
    bus: can.BusABC,
    until_s: float,
    command: Callable[[float], dict[str, int] | None],
    sent_at: list[float] | None = None,
) -> list[can.Message]:
    """Receive everything until ``until_s``; send ``command(t)`` every 20 ms.

    ``sent_at`` collects each command's send time on the bus timestamps' clock (wall time).

    On SocketCAN the frames are those the bus's candump recorder saw (see
    :class:`stm32_helpers.CandumpRecorder`); this loop then only sends the commands.
    """
    recorder = RECORDERS.get(id(bus))
    got: list[can.Message] = []
    t_start = time.monotonic()
    next_cmd = 0.0
    counter = 0
    while (t := time.monotonic() - t_start) < until_s:
        if t >= next_cmd:
            fields = command(t)
            if fields is not None:
                bus.send(encode(DriveCmd(counter=counter, **fields)))
                if sent_at is not None:
                    sent_at.append(time.time())
                counter = (counter + 1) % 16
            next_cmd += 0.02
        if recorder is not None:
            time.sleep(max(0.0, min(next_cmd, until_s) - t))
            continue
        m = bus.recv(timeout=max(0.0, min(0.005, next_cmd - t)))
        if m is not None:
            got.append(m)
    if recorder is not None:
        return recorder.messages()
    while (m := bus.recv(timeout=0.05)) is not None:
        got.append(m)
    return got


def statuses(msgs: list[can.Message]) -> list[Stm32Status]:
    return [
        f
        for m in msgs
        if m.arbitration_id == Stm32Status.FRAME_ID and isinstance(f := decode(m), Stm32Status)
    ]


def test_real_time_rates_counters_and_commands(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    """Rates, counters, CRCs, the schedule and the commands, in real time.

    On SocketCAN (the one-CPU UML guest) without the lidar: there the emulator at the full
    lidar rate (~780 frames/s) takes about 90 % of the guest's CPU inside this process, so a
    slow moment of the machine makes it late for seconds.  The lidar's real-time stream on
    SocketCAN is checked by tests/hil/guest_capture.py (``carslam fake-stm32`` in its own
    process, captured with candump).
    """
    stm32, host = bus_pair
    src = CircleSource(seed=1)
    lidar = INTERFACE != "socketcan"
    emu = Stm32Emulator(src, lidar=lidar)
    with running(stm32, emu, 2.0) as result:
        got = host_loop(
            host, 2.2, lambda t: {"throttle": 15, "steering": 32, "enable": int(t > 0.3)}
        )
    summary = result["summary"]
    ids = Counter(m.arbitration_id for m in got)
    assert summary.frames_sent == len(got) and summary.send_errors == 0
    assert ids[Odometry.FRAME_ID] == pytest.approx(200, abs=3)
    assert ids[Stm32Status.FRAME_ID] == pytest.approx(20, abs=1)
    if lidar:
        assert ids[LidarScanHeader.FRAME_ID] == pytest.approx(11, abs=1)
        assert ids[LidarSegment.FRAME_ID] == pytest.approx(11 * 120, abs=130)
    else:
        assert not {LidarScanHeader.FRAME_ID, LidarSegment.FRAME_ID} & set(ids)
    # alive counters of every E2E frame continue without a gap, CRCs are right
    last: dict[int, int] = {}
    for m in got:
        if m.arbitration_id == LidarSegment.FRAME_ID:
            continue
        assert m.data[7] == e2e_crc(m.arbitration_id, m.data)
        f = decode(m)
        if m.arbitration_id in last:
            assert f.counter == (last[m.arbitration_id] + 1) % 16
        last[m.arbitration_id] = f.counter
    # the schedule does not drift: each odometry frame's lateness = its arrival minus its place
    # in the schedule (the STM32 tick, the most punctual frame as origin).  A stalled loop may
    # send late for a while (a loaded machine, the one-CPU guest) but then sends the backlog at
    # once: the last quarter of the frames is on time again.  A loop that slips (sleeping a
    # fixed period after each send, say) never recovers.
    odo = [(m.timestamp, decode(m)) for m in got if m.arbitration_id == Odometry.FRAME_ID]
    tick0 = odo[0][1].tick_ms
    offset_ms = [(t - odo[0][0]) * 1000.0 - (f.tick_ms - tick0) % 2048 for t, f in odo]
    lateness_ms = sorted(x - min(offset_ms) for x in offset_ms[-len(offset_ms) // 4 :])
    assert lateness_ms[len(lateness_ms) // 2] < 100, lateness_ms
    st = statuses(got)
    assert st[0].state == Stm32State.BOOT and st[-1].state == Stm32State.DRIVING
    assert emu.rx_valid["DRIVE_CMD"] == pytest.approx(100, abs=6)  # 2 s at 50 Hz
    assert src.v_m_s > 0.3  # the car drives the circle


def test_deadman_over_the_bus(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    stm32, host = bus_pair
    emu = Stm32Emulator(CircleSource(), lidar=False)
    sent_at: list[float] = []
    with running(stm32, emu, 1.5):
        # commands for 0.6 s, then silence
        got = host_loop(
            host,
            1.6,
            lambda t: {"throttle": 10, "enable": int(t > 0.1)} if t < 0.6 else None,
            sent_at,
        )
    st = [(m.timestamp, decode(m)) for m in got if m.arbitration_id == Stm32Status.FRAME_ID]
    last_cmd = sent_at[-1]
    driving = [t for t, f in st if f.state == Stm32State.DRIVING]
    failsafe = [t - last_cmd for t, f in st if f.state == Stm32State.FAILSAFE]
    assert driving and failsafe
    # the deadman trips 200 ms after the last command; the next STATUS (10 Hz) says so
    assert 0.2 - 0.05 <= failsafe[0] <= 0.2 + 0.1 + 0.2
    assert emu.deadman_trips == 1
    assert all(f.fault_flags & 0x08 for _t, f in st if f.state == Stm32State.FAILSAFE)


def test_a_stalled_loop_takes_the_commands_that_came_meanwhile(
    bus_pair: tuple[can.BusABC, can.BusABC],
) -> None:
    """The emulator's process stalls for 0.4 s (twice the 200 ms deadman) while the host goes on
    commanding every 20 ms: the commands were on the bus in time (a firmware's receive
    interrupt takes them as they come), so the deadman must not trip."""
    stm32, host = bus_pair
    emu = Stm32Emulator(CircleSource(), lidar=False)
    stalled: list[float] = []

    def stall_once() -> None:
        if not stalled and emu.t_s > 0.6:
            stalled.append(emu.t_s)
            time.sleep(0.4)

    with running(stm32, emu, 1.5, on_tick=stall_once) as result:
        got = host_loop(host, 1.6, lambda t: {"throttle": 10, "enable": int(t > 0.1)})
    assert stalled and result["summary"].max_lateness_s > 0.3
    assert emu.deadman_trips == 0
    assert statuses(got)[-1].state == Stm32State.DRIVING


def test_bad_host_frames_on_the_bus_are_dropped(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    stm32, host = bus_pair
    emu = Stm32Emulator(CircleSource(), lidar=False)
    with running(stm32, emu, 0.6):
        time.sleep(0.1)
        good = encode(DriveCmd(enable=0, counter=0))
        bad = encode(DriveCmd(enable=0, counter=1))
        bad.data[7] ^= 0xFF
        short = can.Message(arbitration_id=DriveCmd.FRAME_ID, is_extended_id=False, data=b"\x00")
        ext = can.Message(arbitration_id=DriveCmd.FRAME_ID, is_extended_id=True, data=bytes(8))
        for m in (good, bad, short, ext):
            host.send(m)
            time.sleep(0.01)
        got = host_loop(host, 0.4, lambda t: None)
    assert emu.rx_valid == {"DRIVE_CMD": 1}
    assert emu.rx["bad_crc"] == 1 and emu.rx["bad_dlc"] == 1 and emu.rx["ignored"] == 1
    # the one good command made it IDLE; 200 ms without another one tripped the deadman
    assert [f.state for f in statuses(got)][-1] == Stm32State.FAILSAFE and emu.deadman_trips == 1


def test_faults_on_the_bus_are_what_the_report_says(
    bus_pair: tuple[can.BusABC, can.BusABC],
) -> None:
    stm32, host = bus_pair
    faults = FaultInjector("drop=0.05,dup=0.02,unknown=0.02,reset@0.8", seed=3)
    emu = Stm32Emulator(CircleSource(), faults=faults)
    with running(stm32, emu, 1.5):
        got = host_loop(host, 1.6, lambda t: None)
    rep = faults.report()
    out = sum(rep["frames_out"].values())
    assert len(got) == out
    assert sum(1 for m in got if m.arbitration_id >= 0x300) == rep["totals"]["unknown"]
    assert rep["resets"] == 1 and emu.resets == 1
    boots = [f for f in statuses(got) if f.state == Stm32State.BOOT]
    assert boots and boots[-1].counter < 8  # counters restarted at the reset


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (m := bus.recv(timeout=0.2)) is not None:
        got.append(m)
    return got


def test_replay_onto_the_bus(bus_pair: tuple[can.BusABC, can.BusABC], tmp_path) -> None:
    """Every frame, unchanged, in order, and never ahead of the recording's schedule.

    The schedule is checked on the receiver's bus timestamps (wall clock): frame i must not
    arrive before (recorded_i - recorded_0) / speed after the replay started.  Whether a replay
    keeps up with 784 frames/s depends on the host (the one-CPU UML guest does not), so
    lateness is checked by :func:`test_replay_keeps_the_speed_factor` on a sparse stream.
    """
    emu = Stm32Emulator(CircleSource(), t0=50.0)
    with RecordingWriter(tmp_path) as rec:
        for m in emu.advance(0.5):
            rec(m)
    tx, rx = bus_pair
    recorded = list(Recording.open(tmp_path))
    t0, wall0 = time.monotonic(), time.time()
    sent = replay(Recording.open(tmp_path), tx, speed=2.0)
    elapsed = time.monotonic() - t0
    got = _drain(rx)
    assert sent == len(got) == rec.count == len(recorded)
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in recorded]
    span_s = (recorded[-1].timestamp - recorded[0].timestamp) / 2.0
    assert elapsed >= span_s - 0.01
    lateness = [
        (g.timestamp - wall0) - (r.timestamp - recorded[0].timestamp) / 2.0
        for g, r in zip(got, recorded, strict=True)
    ]
    assert min(lateness) > -0.002, f"a frame went out {-min(lateness) * 1000:.1f} ms early"


def test_replay_keeps_the_speed_factor(bus_pair: tuple[can.BusABC, can.BusABC], tmp_path) -> None:
    """STATUS only (10 Hz, ``only=``), 2 s at speed 4: 0.5 s on the bus, none early or late."""
    emu = Stm32Emulator(CircleSource(), t0=50.0)
    with RecordingWriter(tmp_path) as rec:
        for m in emu.advance(2.0):
            rec(m)
    tx, rx = bus_pair

    def is_status(m: can.Message) -> bool:
        return m.arbitration_id == Stm32Status.FRAME_ID

    recorded = [m for m in Recording.open(tmp_path) if is_status(m)]
    wall0 = time.time()
    sent = replay(Recording.open(tmp_path), tx, speed=4.0, only=is_status)
    got = _drain(rx)
    assert sent == len(got) == len(recorded) >= 20

    def lateness(origin: float) -> list[float]:
        return [
            (g.timestamp - origin) - (r.timestamp - recorded[0].timestamp) / 4.0
            for g, r in zip(got, recorded, strict=True)
        ]

    assert min(lateness(wall0)) > -0.002  # never before its time
    on_time = lateness(got[0].timestamp)  # the first frame's start-up cost aside
    assert sorted(on_time)[len(on_time) // 2] < 0.02  # on time (median), so not speed 2
    assert on_time[-1] < 0.25  # and no drift


def test_live_recording_is_one_bus_in_time_order(
    bus_pair: tuple[can.BusABC, can.BusABC], tmp_path
) -> None:
    """Both directions of a live run: one channel name, sent frames at their send time."""
    stm32, host = bus_pair
    emu = Stm32Emulator(CircleSource(seed=4))
    with RecordingWriter(tmp_path, channel="can1") as rec:
        t_before = time.time()
        with running(stm32, emu, 1.0, on_sent=rec, on_received=rec) as result:
            got = host_loop(host, 1.2, lambda t: {"throttle": 10, "steering": 0, "enable": 0})
        t_after = time.time()
    summary = result["summary"]
    assert summary.frames_received > 30  # the host's DRIVE_CMDs at 50 Hz
    lines = (tmp_path / "can.log").read_text().splitlines()
    assert len(lines) == summary.frames_sent + summary.frames_received == rec.count
    # received frames carry the bus's channel name, sent ones none: the file names one bus
    assert {line.split()[1] for line in lines} == {"can1"}
    msgs = list(Recording.open(tmp_path))
    n_cmds = sum(1 for m in msgs if m.arbitration_id == DriveCmd.FRAME_ID)
    assert n_cmds == summary.frames_received
    # sent frames are stamped when they went out, on the clock of the received ones
    stamps = [m.timestamp for m in msgs]
    assert t_before <= stamps[0] and stamps[-1] <= t_after + 1e-3
    host_seen = {bytes(m.data) for m in got}
    assert {bytes(m.data) for m in msgs if m.arbitration_id != DriveCmd.FRAME_ID} == host_seen
    meta = Recording.open(tmp_path).meta["can_log"]
    assert meta["frames"] == rec.count and meta["channel"] == "can1"
    assert meta["timestamps_adjusted"] == rec.timestamps_adjusted
    # only a frame received while the loop was sending can arrive out of order (stamped by the
    # bus when it arrived, taken by the loop after sends stamped later): a host frame, and by
    # no more than a loop turn of a loaded machine (a 1-CPU UML guest: ~0.15 s)
    assert rec.timestamps_adjusted <= summary.frames_received
    assert rec.timestamps_adjusted_max_s < 1.0
