"""The fake STM32's firmware behaviour: state machine, frame timing, segments, resets."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from stm32_helpers import Host, run

from firmware_protocol.codec import decode, encode
from firmware_protocol.e2e import crc16_ccitt_false, e2e_crc
from firmware_protocol.frames import (
    AuxCmd,
    DriveCmd,
    FaultFlag,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.source import CircleSource, LidarReading, OdometryReading, StatusReading
from firmware_protocol.stm32 import Stm32Emulator


class RecordingSource:
    """A source that records what the emulator does to it and returns known values."""

    def __init__(self) -> None:
        self.t_s = 0.0
        self.commands: list[tuple[float, float, float, bool]] = []
        self.resets = 0
        self.pulses = 0
        self.revolutions: list[float] = []

    def step(self, t_s: float) -> None:
        assert t_s >= self.t_s - 1e-12, "step went back in time"
        self.t_s = t_s

    def apply_command(self, throttle_pct: float, steering_pct: float, enabled: bool) -> None:
        self.commands.append((self.t_s, throttle_pct, steering_pct, enabled))

    def odometry(self) -> OdometryReading:
        self.pulses += 3
        return OdometryReading(-1234, 42, self.pulses, 2 * self.pulses, False)

    def lidar_revolution(self, tick_t_s: float, n_bins: int) -> LidarReading:
        self.revolutions.append(tick_t_s)
        k = np.arange(n_bins)
        return LidarReading((1000 + 7 * k + len(self.revolutions)).astype(np.uint16), 5)

    def status(self) -> StatusReading:
        return StatusReading(7321, -5, int(FaultFlag.LOW_VOLTAGE))

    def reset(self) -> None:
        self.resets += 1
        self.pulses = 0


def decoded(msgs):
    return [(m.timestamp, decode(m)) for m in msgs]


def states(msgs):
    return [(t, f.state) for t, f in decoded(msgs) if isinstance(f, Stm32Status)]


def last_state(emu: Stm32Emulator) -> Stm32State:
    return Stm32State(emu.state)


# -- timing -----------------------------------------------------------------------------------


def test_frame_rates_are_exact_over_simulated_time() -> None:
    emu = Stm32Emulator(RecordingSource())
    msgs = emu.advance(10.0)
    count = Counter(type(decode(m)) for m in msgs)
    assert count[Odometry] == 1001  # t = 0, 0.01, ..., 10.00
    assert count[Stm32Status] == 101
    # revolutions start at k * 0.18182 s: 55 of them start at or before 10 s
    n_rev = int(10.0 // 0.18182) + 1
    assert count[LidarScanHeader] == n_rev
    # a trailer follows the last segment, at r * P + 359 / 360 * P
    n_trailers = sum(1 for r in range(60) if r * 0.18182 + 359 / 360 * 0.18182 <= 10.0)
    assert n_trailers == 55 and count[LidarScanTrailer] == n_trailers
    assert count[LidarSegment] == 120 * n_trailers + sum(
        1 for i in range(120) if 55 * 0.18182 + (3 * i + 2) * 0.18182 / 360 <= 10.0
    )
    ts = [m.timestamp for m in msgs]
    assert ts == sorted(ts)
    odo = [f for _t, f in decoded(msgs) if isinstance(f, Odometry)]
    assert [o.tick_ms for o in odo[:5]] == [0, 10, 20, 30, 40]
    assert odo[300].tick_ms == 3000 % 2048
    assert [o.counter for o in odo[:18]] == [*range(16), 0, 1]


def test_advance_in_any_steps_gives_the_same_frames() -> None:
    a = Stm32Emulator(CircleSource(seed=3))
    b = Stm32Emulator(CircleSource(seed=3))
    one = a.advance(3.0)
    many: list = []
    rng = np.random.default_rng(0)
    t = 0.0
    while t < 3.0:
        t = min(3.0, t + float(rng.uniform(0, 0.05)))
        many += b.advance(t)
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in one] == [
        (m.timestamp, m.arbitration_id, bytes(m.data)) for m in many
    ]


def test_timestamps_are_t0_plus_emulator_time() -> None:
    emu = Stm32Emulator(RecordingSource(), t0=1000.0)
    msgs = emu.advance(0.05)
    odo = [m for m in msgs if m.arbitration_id == Odometry.FRAME_ID]
    assert [round(m.timestamp - 1000.0, 9) for m in odo] == [0.0, 0.01, 0.02, 0.03, 0.04, 0.05]
    assert all(not m.is_rx and m.dlc == 8 for m in msgs)


def test_segments_are_spread_over_the_revolution() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    msgs = emu.advance(0.4)
    frames = decoded(msgs)
    header_t = [t for t, f in frames if isinstance(f, LidarScanHeader)]
    assert header_t[:2] == pytest.approx([0.0, 0.18182])
    seg = [(t, f) for t, f in frames if isinstance(f, LidarSegment) and f.scan_id == 0]
    assert [f.segment for _t, f in seg] == list(range(120))
    period = 0.18182
    for t, f in seg:
        assert t == pytest.approx((3 * f.segment + 2) * period / 360, abs=1e-9)
    trailer = next((t, f) for t, f in frames if isinstance(f, LidarScanTrailer))
    assert trailer[0] == pytest.approx(seg[-1][0])
    # order within the revolution: header, 120 segments, trailer
    lidar = [
        f for _t, f in frames if isinstance(f, LidarScanHeader | LidarSegment | LidarScanTrailer)
    ]
    assert isinstance(lidar[0], LidarScanHeader) and isinstance(lidar[121], LidarScanTrailer)
    assert isinstance(lidar[122], LidarScanHeader) and lidar[122].scan_id == 1
    # ranges and checksum are the source's
    expected = (1000 + 7 * np.arange(360) + 1).astype(np.uint16)
    got = np.array([r for _t, f in seg for r in f.ranges_mm], dtype=np.uint16)
    assert np.array_equal(got, expected)
    assert trailer[1].checksum == crc16_ccitt_false(expected.astype("<u2").tobytes())
    assert trailer[1].segments_sent == 120 and trailer[1].invalid_samples == 5
    header = next(f for _t, f in frames if isinstance(f, LidarScanHeader) and f.scan_id == 1)
    assert header.tick_ms == 181 and header.period == 18182 and header.n_bins == 360


def test_odd_bin_count_pads_the_last_segment() -> None:
    emu = Stm32Emulator(RecordingSource(), n_bins=100)
    frames = [f for _t, f in decoded(emu.advance(0.181))]
    seg = [f for f in frames if isinstance(f, LidarSegment)]
    assert len(seg) == 34 and seg[-1].range_1 == 0 and seg[-1].range_2 == 0
    assert next(f for f in frames if isinstance(f, LidarScanTrailer)).segments_sent == 34


def test_status_carries_source_and_firmware_flags() -> None:
    emu = Stm32Emulator(RecordingSource())
    st = next(f for _t, f in decoded(emu.advance(0.0)) if isinstance(f, Stm32Status))
    assert st.state == Stm32State.BOOT and st.protocol_version == 1
    assert st.battery_mv == 7321 and st.imu_temp == -5
    assert st.fault_flags == FaultFlag.LOW_VOLTAGE


def test_odometry_wraps_pulses_and_saturates() -> None:
    class Wild(RecordingSource):
        def odometry(self) -> OdometryReading:
            return OdometryReading(99999, 300, 1000, 256, True)

    odo = next(
        f for _t, f in decoded(Stm32Emulator(Wild()).advance(0.0)) if isinstance(f, Odometry)
    )
    assert (odo.gyro_z, odo.wheel_speed, odo.pulses_left, odo.pulses_right, odo.reverse) == (
        32767,
        255,
        1000 % 256,
        0,
        1,
    )


# -- state machine ----------------------------------------------------------------------------


def test_boot_until_first_enable_0_command() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    # no host: stays BOOT, no deadman
    run(emu, 1.0)
    assert last_state(emu) == Stm32State.BOOT and emu.deadman_trips == 0
    # enable=1 in BOOT does not start the motor
    run(emu, 1.2, lambda t: {"throttle": 30, "enable": 1})
    assert last_state(emu) == Stm32State.BOOT and emu.applied == (0, 0, False)
    run(emu, 1.3, lambda t: {"throttle": 30, "enable": 0})
    assert last_state(emu) == Stm32State.IDLE


def test_idle_driving_and_back() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    host = Host()
    run(emu, 0.1, lambda t: {"enable": 0}, host)
    run(emu, 0.5, lambda t: {"throttle": 20, "steering": -30, "enable": 1}, host)
    assert last_state(emu) == Stm32State.DRIVING
    assert src.commands[-1][1:] == (20, -30, True)
    assert src.commands[-1][0] == pytest.approx(0.12)  # the first enable=1 command's time
    msgs = run(emu, 0.7, lambda t: {"throttle": 20, "enable": 0}, host)
    assert last_state(emu) == Stm32State.IDLE and src.commands[-1][1:] == (0, 0, False)
    assert [s for _t, s in states(msgs)] == [Stm32State.IDLE, Stm32State.IDLE]


def test_clamping() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    host = Host()
    run(emu, 0.1, lambda t: {"enable": 0}, host)
    emu.handle(
        encode(
            DriveCmd(throttle=127, steering=-128, enable=1, counter=host.counter), 0.1, strict=False
        )
    )
    assert src.commands[-1][1:] == (100, -100, True)
    assert emu.commands_clamped == 1


def test_deadman_trips_after_200_ms_and_recovers_with_enable_0() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    host = Host()
    run(emu, 1.0, lambda t: {"throttle": 20, "enable": 1 if t > 0.1 else 0}, host)
    assert last_state(emu) == Stm32State.DRIVING
    # the host goes silent at 1.0 s: FAILSAFE exactly at 1.2 s
    emu.advance(1.199)
    assert last_state(emu) == Stm32State.DRIVING
    msgs = emu.advance(1.3)
    assert last_state(emu) == Stm32State.FAILSAFE and emu.deadman_trips == 1
    assert src.commands[-1] == (pytest.approx(1.2), 0, 0, False)
    st = [f for _t, f in decoded(msgs) if isinstance(f, Stm32Status)][-1]
    assert st.state == Stm32State.FAILSAFE and st.fault_flags & FaultFlag.CMD_TIMEOUT
    # commands resume with enable=1: stays FAILSAFE; enable=0 -> IDLE, flag cleared
    run(emu, 1.5, lambda t: {"throttle": 20, "enable": 1}, host)
    assert last_state(emu) == Stm32State.FAILSAFE and emu.applied == (0, 0, False)
    run(emu, 1.6, lambda t: {"enable": 0}, host)
    assert last_state(emu) == Stm32State.IDLE
    assert not emu.fault_flags() & FaultFlag.CMD_TIMEOUT
    run(emu, 1.8, lambda t: {"throttle": 10, "enable": 1}, host)
    assert last_state(emu) == Stm32State.DRIVING and emu.deadman_trips == 1


def test_commands_every_20_ms_never_trip_the_deadman() -> None:
    emu = Stm32Emulator(RecordingSource())
    run(emu, 20.0, lambda t: {"throttle": 5, "enable": 1 if t > 0.1 else 0})
    assert emu.deadman_trips == 0 and last_state(emu) == Stm32State.DRIVING


def test_estop_latches_until_enable_0_then_1() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    host = Host()
    run(emu, 0.2, lambda t: {"throttle": 20, "enable": 1 if t > 0.05 else 0}, host)
    assert last_state(emu) == Stm32State.DRIVING
    run(emu, 0.24, lambda t: {"throttle": 20, "enable": 1, "estop": 1}, host)
    assert last_state(emu) == Stm32State.FAILSAFE and emu.applied == (0, 0, False)
    assert emu.estops == 1
    # estop released but enable still 1: latched
    run(emu, 0.4, lambda t: {"throttle": 20, "enable": 1}, host)
    assert last_state(emu) == Stm32State.FAILSAFE
    run(emu, 0.5, lambda t: {"enable": 0}, host)
    assert last_state(emu) == Stm32State.FAILSAFE
    run(emu, 0.52, lambda t: {"throttle": 20, "enable": 1}, host)
    assert last_state(emu) == Stm32State.DRIVING and src.commands[-1][1:] == (20, 0, True)


def test_bad_host_frames_are_dropped_and_counted() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    good = encode(DriveCmd(enable=0, counter=0), 0.0)
    bad_crc = encode(DriveCmd(enable=0, counter=1), 0.0)
    bad_crc.data[7] ^= 0x55
    short = encode(DriveCmd(enable=0, counter=2), 0.0)
    short.data = short.data[:6]
    short.dlc = 6
    assert emu.handle(good)
    assert not emu.handle(bad_crc)
    assert not emu.handle(short)
    assert not emu.handle(good)  # repeated counter: stale
    unknown = encode(DriveCmd(counter=3), 0.0)
    unknown.arbitration_id = 0x123
    assert not emu.handle(unknown)
    assert emu.stats()["rx_dropped"] == {
        "bad_crc": 1,
        "bad_dlc": 1,
        "duplicate": 1,
        "unknown_ids": 1,
    }
    assert emu.stats()["rx_valid"] == {"DRIVE_CMD": 1}
    assert last_state(emu) == Stm32State.IDLE


def test_aux_cmd_is_accepted() -> None:
    emu = Stm32Emulator(RecordingSource())
    assert emu.handle(encode(AuxCmd(headlights=1, buzzer=2, counter=0), 0.0))
    assert emu.aux is not None and emu.aux.headlights == 1 and emu.aux.buzzer == 2


def test_future_command_takes_effect_at_its_time() -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    emu.advance(0.1)
    emu.handle(encode(DriveCmd(enable=0, counter=0), 0.15))
    emu.handle(encode(DriveCmd(throttle=10, enable=1, counter=1), 0.17))
    assert last_state(emu) == Stm32State.BOOT
    emu.advance(0.2)
    assert last_state(emu) == Stm32State.DRIVING
    assert src.commands[-1] == (pytest.approx(0.17), 10, 0, True)


# -- resets -----------------------------------------------------------------------------------


@pytest.mark.parametrize("watchdog", [False, True])
def test_reset_restarts_counters_tick_scan_id_and_pulses(watchdog: bool) -> None:
    src = RecordingSource()
    emu = Stm32Emulator(src)
    run(emu, 3.0, lambda t: {"throttle": 10, "enable": 1 if t > 0.1 else 0})
    assert last_state(emu) == Stm32State.DRIVING
    emu.request_reset(3.005, watchdog=watchdog)
    msgs = emu.advance(3.5)
    assert src.resets == 1 and emu.resets == 1
    assert src.commands[-1][1:] == (0, 0, False)
    after = [(t, f) for t, f in decoded(msgs) if t >= 3.005 - 1e-9]
    first_t, first = after[0]
    assert isinstance(first, Stm32Status) and first.state == Stm32State.BOOT
    assert first.counter == 0 and first_t == pytest.approx(3.005)
    assert bool(first.fault_flags & FaultFlag.WATCHDOG_RESET) == watchdog
    odo = [f for _t, f in after if isinstance(f, Odometry)]
    assert [o.tick_ms for o in odo[:3]] == [0, 10, 20]
    assert [o.counter for o in odo[:3]] == [0, 1, 2]
    assert odo[0].pulses_left == 3  # the source's counter restarted
    hdr = [f for _t, f in after if isinstance(f, LidarScanHeader)]
    assert hdr[0].scan_id == 0 and hdr[0].tick_ms == 0 and hdr[0].counter == 0
    # the revolution in progress was abandoned: no trailer for it after the reset
    lidar_after = [
        (t, f) for t, f in after if isinstance(f, LidarSegment | LidarScanTrailer | LidarScanHeader)
    ]
    assert isinstance(lidar_after[0][1], LidarScanHeader)  # nothing of the old revolution
    first_trailer = next((t, f) for t, f in after if isinstance(f, LidarScanTrailer))
    assert first_trailer[1].scan_id == 0
    assert first_trailer[0] == pytest.approx(3.005 + 359 / 360 * 0.18182)
    # BOOT again: the host must send enable=0 first
    assert last_state(emu) == Stm32State.BOOT


def test_watchdog_flag_cleared_by_ordinary_reset() -> None:
    emu = Stm32Emulator(RecordingSource())
    emu.advance(0.5)
    emu.reset(watchdog=True)
    assert emu.fault_flags() & FaultFlag.WATCHDOG_RESET
    emu.advance(1.0)
    emu.reset()
    assert not emu.fault_flags() & FaultFlag.WATCHDOG_RESET
    assert emu.watchdog_resets == 1 and emu.resets == 2


def test_reset_forgets_host_counters() -> None:
    emu = Stm32Emulator(RecordingSource())
    assert emu.handle(encode(DriveCmd(enable=0, counter=5), 0.0))
    emu.reset()
    # the host restarting its counters, or repeating the last one, is accepted after a reset
    assert emu.handle(encode(DriveCmd(enable=0, counter=5), 0.0))


def test_e2e_fields_of_sent_frames_are_valid() -> None:
    emu = Stm32Emulator(CircleSource())
    for m in emu.advance(1.0):
        if m.arbitration_id != LidarSegment.FRAME_ID:
            assert m.data[7] == e2e_crc(m.arbitration_id, m.data)


def test_bad_source_reading_is_a_clear_error() -> None:
    class Short(RecordingSource):
        def lidar_revolution(self, tick_t_s: float, n_bins: int) -> LidarReading:
            return LidarReading(np.zeros(10, dtype=np.uint16))

    with pytest.raises(ValueError, match=r"Short.lidar_revolution returned ranges of shape"):
        Stm32Emulator(Short()).advance(0.1)


def test_advance_refuses_to_go_back() -> None:
    emu = Stm32Emulator(RecordingSource())
    emu.advance(1.0)
    with pytest.raises(ValueError, match="back in time"):
        emu.advance(0.5)


def test_run_on_bus_survives_a_failing_bus() -> None:
    import threading

    import can

    class FlakyBus(can.BusABC):
        """Refuses every 3rd send and fails every receive."""

        def __init__(self) -> None:
            super().__init__(channel="flaky")
            self.sent = 0
            self.calls = 0

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self.calls += 1
            if self.calls % 3 == 0:
                raise can.CanOperationError("No buffer space available")
            self.sent += 1

        def _recv_internal(self, timeout: float | None):  # type: ignore[override]
            raise can.CanOperationError("Network is down")

    from firmware_protocol.stm32 import run_on_bus

    bus = FlakyBus()
    emu = Stm32Emulator(RecordingSource(), lidar=False)
    summary = run_on_bus(bus, emu, threading.Event(), duration_s=0.3)
    assert summary.send_errors == bus.calls // 3 > 0
    assert summary.frames_sent == bus.sent and summary.receive_errors > 0
    assert 0.3 <= summary.duration_s < 0.35
    bus.shutdown()
