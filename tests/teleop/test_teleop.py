"""TeleopController: 20 ms DRIVE_CMD grid, 250 ms deadman, estop latch, AUX_CMD, heartbeat."""

from __future__ import annotations

import itertools

import pytest

from carslam.config import build
from carslam.errors import ConfigError
from carslam.teleop import HeartbeatInfo, TeleopCommand, TeleopConfig, TeleopController
from firmware_protocol.frames import AuxCmd, DriveCmd, HostHeartbeat, HostState


def _ctl(**over: object) -> TeleopController:
    return TeleopController(build(TeleopConfig, dict(over)))


def _run(ctl: TeleopController, t0: float, t1: float, step: float = 0.001, status_at: float = -1.0):
    """Call due() every ``step`` like the daemon loop; return (t, frame) sent.  An STM32_STATUS
    stamped ``status_at`` (if >= t0) is reported when the loop gets there."""
    out = []
    n = round((t1 - t0) / step)
    for i in range(n + 1):
        t = t0 + i * step
        if t0 <= status_at <= t < status_at + step:
            ctl.status_seen(status_at)
        out += [(t, f) for f in ctl.due(t)]
    return out


def _rise(ctl: TeleopController, t: float) -> DriveCmd:
    """The frame at ``t`` raises enable 0 -> 1: it is withheld (None; enable 0 when no DRIVE_CMD
    went out yet) until an STM32_STATUS stamped after the last DRIVE_CMD comes in (stamped
    6 ms after ``t``, past :data:`RISE_SEND_MARGIN_S`); then the frame 1 ms later drives."""
    held = ctl.drive_frame(t)
    assert held is None or (held.enable, held.throttle, held.estop) == (0, 0, 0)
    ctl.status_seen(t + 0.006)
    f = ctl.drive_frame(t + 0.007)
    assert f is not None
    return f


def _frame(ctl: TeleopController, t: float) -> DriveCmd:
    """The DRIVE_CMD at ``t``, which must not be withheld."""
    f = ctl.drive_frame(t)
    assert f is not None, f"the DRIVE_CMD at {t} was withheld"
    return f


def test_drive_every_20_ms_and_heartbeat_every_100_ms() -> None:
    ctl = _ctl()
    frames = _run(ctl, 0.0, 1.001)
    drive_t = [t for t, f in frames if isinstance(f, DriveCmd)]
    hb_t = [t for t, f in frames if isinstance(f, HostHeartbeat)]
    aux_t = [t for t, f in frames if isinstance(f, AuxCmd)]
    assert len(drive_t) == 51 and drive_t[1] - drive_t[0] == pytest.approx(0.02)
    assert len(hb_t) == 11
    assert len(aux_t) == 3  # at 0, 0.5, 1.0: no change, only the 500 ms repeat


def test_deadman_zeroes_throttle_within_250_ms() -> None:
    ctl = _ctl()
    for i in range(10):  # a client at 20 Hz, then it vanishes at t = 0.45
        ctl.command(TeleopCommand(seq=i, throttle_pct=30, steering_pct=-20, enable=True), i * 0.05)
    frames = _run(ctl, 0.45, 1.0, status_at=0.46)  # the rise at 0.45 waits for a STATUS
    drives = [(t, f) for t, f in frames if isinstance(f, DriveCmd)]
    assert drives[0][1] == DriveCmd(throttle=0, steering=0, enable=0, estop=0)
    assert drives[1][1] == DriveCmd(throttle=30, steering=-20, enable=1, estop=0)
    last_cmd = 0.45
    for t, f in drives:
        if t - last_cmd >= 0.25 - 1e-9:
            assert f.throttle == 0 and f.enable == 0
    assert any(f.throttle == 30 for t, f in drives if t < 0.69)
    assert ctl.counters.deadman_trips == 1


def test_late_ticks_make_the_deadman_fire_earlier_up_to_half_of_it() -> None:
    ctl = _ctl()
    ctl.command(TeleopCommand(seq=1, throttle_pct=30, enable=False), 0.0)
    ctl.command(TeleopCommand(seq=2, throttle_pct=30, enable=True), 0.01)
    assert ctl.live(0.01 + 0.2) and not ctl.live(0.01 + 0.21)  # 250 ms - two 20 ms periods
    ctl.tick_lateness_s = 0.06  # the caller's ticks came up to 60 ms late lately
    assert ctl.live(0.01 + 0.14) and not ctl.live(0.01 + 0.151)
    ctl.tick_lateness_s = 5.0  # capped: a live command still drives for half the deadman
    assert ctl.live(0.01 + 0.12) and not ctl.live(0.01 + 0.126)


def test_a_daemon_that_reads_the_bus_late_holds_the_car() -> None:
    ctl = _ctl()
    ctl.command(TeleopCommand(seq=1, enable=False), 0.0)
    ctl.command(TeleopCommand(seq=2, throttle_pct=30, enable=True), 0.01)
    assert _rise(ctl, 0.02).enable == 1
    ctl.bus_late = True  # a fresh command, but the STM32's state is seen late
    assert ctl.drive_frame(0.03) == DriveCmd(throttle=0, steering=0, enable=0, estop=0)
    assert ctl.drive_frame(0.04).enable == 0 and ctl.counters.bus_lag_holds == 1
    ctl.bus_late = False
    ctl.command(TeleopCommand(seq=3, throttle_pct=30, enable=True), 0.05)
    assert _rise(ctl, 0.06).throttle == 30
    ctl.command(TeleopCommand(seq=4, estop=True), 0.07)
    ctl.bus_late = True  # the e-stop frame is never replaced by a plain stop
    assert ctl.drive_frame(0.08).estop == 1 and ctl.counters.bus_lag_holds == 2


def test_lateness_window_keeps_the_largest_of_its_window() -> None:
    from carslam.daemon.transmit import LatenessWindow

    w = LatenessWindow(10.0)
    assert w.max_s(0.0) == 0.0
    for t, late in ((0.0, 0.03), (1.0, 0.08), (2.0, -0.01), (3.0, 0.05), (4.0, 0.02)):
        w.note(t, late)
    assert w.max_s(4.0) == 0.08
    assert w.max_s(11.5) == 0.05  # the 80 ms at t = 1 is out of the window
    assert w.max_s(13.5) == 0.02
    assert w.max_s(14.5) == 0.0
    assert len(w._items) == 0


def test_estop_latches_until_enable_goes_zero() -> None:
    ctl = _ctl()
    ctl.command(TeleopCommand(seq=1, throttle_pct=20, enable=True), 0.0)
    assert _rise(ctl, 0.01).throttle == 20
    ctl.command(TeleopCommand(seq=2, estop=True, enable=True, throttle_pct=20), 0.02)
    f = ctl.drive_frame(0.03)
    assert (f.estop, f.enable, f.throttle) == (1, 0, 0)
    ctl.command(TeleopCommand(seq=3, enable=True, throttle_pct=20), 0.04)  # still latched
    assert ctl.drive_frame(0.05).estop == 1
    ctl.command(TeleopCommand(seq=4, enable=False), 0.06)  # release
    assert ctl.drive_frame(0.07) == DriveCmd(throttle=0, steering=0, enable=0, estop=0)
    ctl.command(TeleopCommand(seq=5, enable=True, throttle_pct=20), 0.08)
    assert _rise(ctl, 0.09).throttle == 20
    assert ctl.counters.estops == 1


def test_stale_sequence_refused_per_client() -> None:
    ctl = _ctl()
    assert ctl.command(TeleopCommand(seq=5, client="a"), 0.0)
    assert not ctl.command(TeleopCommand(seq=5, client="a"), 0.01)
    assert not ctl.command(TeleopCommand(seq=4, client="a"), 0.02)
    assert ctl.command(TeleopCommand(seq=1, client="b"), 0.03)
    ctl.forget_client("a")
    assert ctl.command(TeleopCommand(seq=0, client="a"), 0.04)
    assert ctl.counters.refused_stale == 2


def test_disabled_teleop_never_drives() -> None:
    ctl = _ctl(enabled=False)
    assert not ctl.command(TeleopCommand(seq=1, throttle_pct=50, enable=True), 0.0)
    assert ctl.drive_frame(0.01).enable == 0
    ctl.status_seen(0.011)  # not a held rise: no STATUS makes it drive
    assert ctl.drive_frame(0.012).enable == 0
    assert ctl.counters.refused_disabled == 1 and ctl.counters.rise_holds == 0


def test_clamping_to_configured_limits() -> None:
    ctl = _ctl(max_throttle_pct=40, max_steering_pct=80)
    ctl.command(TeleopCommand(seq=1, throttle_pct=-300, steering_pct=95.4, enable=True), 0.0)
    f = _rise(ctl, 0.0)
    assert (f.throttle, f.steering) == (-40, 80)


def test_aux_sent_on_change_and_heartbeat_values() -> None:
    ctl = _ctl()
    ctl.heartbeat = lambda: HeartbeatInfo(HostState.RUNNING, 47.34, 300)
    first = ctl.due(0.0)
    hb = next(f for f in first if isinstance(f, HostHeartbeat))
    assert (hb.host_state, hb.cpu_load, hb.particles) == (HostState.RUNNING, 473, 255)
    ctl.command(TeleopCommand(seq=1, headlights=True, buzzer=2), 0.1)
    out = ctl.due(0.1)
    aux = [f for f in out if isinstance(f, AuxCmd)]
    assert len(aux) == 1 and aux[0].headlights == 1 and aux[0].buzzer == 2
    assert not any(isinstance(f, AuxCmd) for f in ctl.due(0.12))
    # lights stay on without fresh commands (only driving has a deadman)
    later = [f for t, f in _run(ctl, 0.2, 0.7) if isinstance(f, AuxCmd)]
    assert later and all(f.headlights == 1 for f in later)


def test_next_due_and_fallen_behind_loop() -> None:
    ctl = _ctl()
    ctl.due(0.0)
    assert ctl.next_due_s() == pytest.approx(0.02)
    out = ctl.due(0.5)  # the loop stalled 0.5 s: one DRIVE_CMD, not a burst of 25
    assert sum(isinstance(f, DriveCmd) for f in out) == 1
    assert ctl.next_due_s() == pytest.approx(0.52)


def test_config_ranges() -> None:
    with pytest.raises(ConfigError, match=r"teleop\.deadman_s"):
        build(TeleopConfig, {"deadman_s": 10.0}, "teleop")


def test_stm32_restart_requires_rearm() -> None:
    ctl = _ctl()
    ctl.command(TeleopCommand(seq=1, throttle_pct=20, enable=True), 0.0)
    assert _rise(ctl, 0.01).enable == 1
    ctl.stm32_restarted()
    ctl.command(TeleopCommand(seq=2, throttle_pct=20, enable=True), 0.02)
    assert ctl.drive_frame(0.03) == DriveCmd(throttle=0, steering=0, enable=0, estop=0)
    ctl.command(TeleopCommand(seq=3, enable=False), 0.04)
    ctl.command(TeleopCommand(seq=4, throttle_pct=20, enable=True), 0.05)
    assert _rise(ctl, 0.06).throttle == 20
    assert ctl.counters.rearms == 1


def test_firmware_deadman_while_driving_requires_rearm() -> None:
    ctl = _ctl()
    assert not ctl.firmware_failsafe()  # standing: FAILSAFE clears with our enable 0
    ctl.command(TeleopCommand(seq=1, throttle_pct=20, enable=True), 0.0)
    assert not any(isinstance(f, DriveCmd) and f.enable for f in ctl.due(0.0))  # the rise waits
    ctl.status_seen(0.006)  # stamped after that enable-0 frame (and the send margin)
    assert any(isinstance(f, DriveCmd) and f.enable for f in ctl.due(0.02))
    assert ctl.firmware_failsafe()  # the host was driving and went silent
    assert not ctl.firmware_failsafe()  # counted once
    ctl.command(TeleopCommand(seq=2, throttle_pct=20, enable=True), 0.05)
    assert _frame(ctl, 0.06).enable == 0
    ctl.command(TeleopCommand(seq=3, enable=False), 0.07)
    ctl.command(TeleopCommand(seq=4, throttle_pct=20, enable=True), 0.08)
    assert _rise(ctl, 0.09).enable == 1
    assert ctl.counters.rearms == 1


@pytest.mark.parametrize("t0", [0.0, 0.013, 1_765_500_000.0, 1_765_500_000.123])
@pytest.mark.parametrize("accumulate", [False, True])
def test_exact_tick_grid_never_slips_a_tick(t0: float, accumulate: bool) -> None:
    """Called exactly every 20 ms (a simulated clock): one DRIVE_CMD per tick, a heartbeat
    every 5th tick, the AUX repeat every 25th -- float rounding never pushes a deadline past
    its tick (the ticks are t0 + k * 20 ms, or a running sum of 20 ms steps)."""
    ctl = _ctl()
    per_tick: list[list[type]] = []
    t = t0
    for k in range(3000):
        if not accumulate:
            t = t0 + k * 0.02
        per_tick.append([type(f) for f in ctl.due(t)])
        if accumulate:
            t += 0.02
    drive = [k for k, kinds in enumerate(per_tick) if DriveCmd in kinds]
    hb = [k for k, kinds in enumerate(per_tick) if HostHeartbeat in kinds]
    aux = [k for k, kinds in enumerate(per_tick) if AuxCmd in kinds]
    assert drive == list(range(3000))
    assert hb == list(range(0, 3000, 5))
    assert aux == list(range(0, 3000, 25))
    assert all(kinds.count(DriveCmd) == 1 for kinds in per_tick)


def test_grid_tolerance_is_tiny_and_a_late_loop_restarts_the_grid() -> None:
    ctl = _ctl()
    assert [type(f) for f in ctl.due(10.0)] == [DriveCmd, AuxCmd, HostHeartbeat]
    assert ctl.due(10.019) == []  # 1 ms early is early: nothing
    assert [type(f) for f in ctl.due(10.02 - 1e-7)] == [DriveCmd]  # rounding-close: on time
    assert ctl.next_due_s() == pytest.approx(10.04)
    assert [type(f) for f in ctl.due(10.095)] == [DriveCmd]  # the loop stalled 55 ms
    assert ctl.next_due_s() == pytest.approx(10.1)  # heartbeat still on its grid
    assert [type(f) for f in ctl.due(10.1)] == [HostHeartbeat]
    assert ctl.due(10.114) == []  # the drive grid restarted at 10.095: next at 10.115
    assert [type(f) for f in ctl.due(10.115)] == [DriveCmd]


def test_estop_release_only_by_who_pressed_it_or_a_safety_key() -> None:
    ctl = _ctl(estop_release_keys=["safety"])
    changes: list[tuple[bool, str]] = []
    ctl.on_latch = lambda latched, by: changes.append((latched, by))
    assert ctl.command(TeleopCommand(seq=1, estop=True, client="op", session="op-1"), 0.0)
    assert ctl.estop_latched and ctl.estop_by == "op" and changes == [(True, "op")]
    # the lease holder (or anyone else) sending enable = false does not release it
    assert ctl.command(TeleopCommand(seq=5, enable=False, client="driver", session="d-1"), 0.1)
    assert ctl.estop_latched and ctl.counters.refused_release == 1
    # the presser does, from a new connection (a restarted viewer) with seq from 1 again
    assert ctl.command(TeleopCommand(seq=1, enable=False, client="op", session="op-2"), 0.2)
    assert not ctl.estop_latched and changes[-1] == (False, "op")
    # an allow-listed safety key releases anyone's e-stop
    ctl.command(TeleopCommand(seq=2, estop=True, client="driver", session="d-1"), 0.3)
    assert ctl.command(TeleopCommand(seq=1, enable=False, client="safety", session="s-1"), 0.4)
    assert not ctl.estop_latched


def test_estop_accepted_with_stale_seq_and_teleop_disabled() -> None:
    ctl = _ctl()
    assert ctl.command(TeleopCommand(seq=9, throttle_pct=20, enable=True, client="a"), 0.0)
    assert ctl.command(TeleopCommand(seq=1, estop=True, client="a"), 0.01)  # stale seq
    assert ctl.estop_latched
    off = _ctl(enabled=False)
    assert off.command(TeleopCommand(seq=1, estop=True, client="a"), 0.0)
    assert off.estop_latched and off.drive_frame(0.0).estop == 1


# -- a rise of enable waits for a STATUS stamped after the last DRIVE_CMD ----------------------


def _armed(t: float = 0.0, **over: object) -> TeleopController:
    """A controller that has seen the STM32's STATUS at 10 Hz up to ``t`` and a client's
    enable = 0 (armed, standing), its last DRIVE_CMD (enable 0) sent at ``t``."""
    ctl = _ctl(**over)
    for k in range(round(t / 0.1) + 1):
        ctl.status_seen(k * 0.1)
    ctl.command(TeleopCommand(seq=1, enable=False), t)
    assert _frame(ctl, t).enable == 0
    return ctl


def _go(ctl: TeleopController, seq: int, t: float) -> None:
    ctl.command(TeleopCommand(seq=seq, throttle_pct=25, enable=True), t)


def test_a_rise_waits_for_a_status_stamped_after_the_last_drive_cmd() -> None:
    ctl = _armed(1.0)
    _go(ctl, 2, 1.01)
    assert ctl.drive_frame(1.02) is None  # the rise is due: withheld, waiting for a STATUS
    assert ctl.rise_waiting and ctl.counters.rise_holds == 1
    ctl.status_seen(1.003)  # stamped within the send margin of the last frame: no proof
    _go(ctl, 3, 1.03)
    assert ctl.drive_frame(1.04) is None
    ctl.status_seen(1.1)  # stamped after it, read late: no frame went out meanwhile
    _go(ctl, 4, 1.11)
    f = _frame(ctl, 1.12)
    assert (f.enable, f.throttle) == (1, 25) and not ctl.rise_waiting
    assert ctl.rise_wait_last_s == pytest.approx(0.1)
    _go(ctl, 5, 1.13)
    assert _frame(ctl, 1.14).enable == 1  # driving on: no new hold
    assert ctl.counters.rise_holds == 1 and ctl.counters.rise_refusals == 0
    assert ctl.counters.rise_withheld_frames == 2


def test_a_boot_status_confirms_nothing() -> None:
    ctl = _armed(1.0)
    _go(ctl, 2, 1.01)
    assert ctl.drive_frame(1.02) is None
    ctl.status_seen(1.05, ready=False)  # BOOT (the caller reports a restart it reveals first)
    assert ctl.drive_frame(1.06) is None
    ctl.status_seen(1.09)
    assert _frame(ctl, 1.1).enable == 1


def test_withheld_frames_never_starve_the_firmware_deadman() -> None:
    """While a rise waits, DRIVE_CMD (enable 0) still go out at most RISE_MAX_GAP_S apart:
    the firmware's 200 ms deadman never trips on the wait."""
    from carslam.teleop import RISE_MAX_GAP_S

    ctl = _armed(1.0)
    _go(ctl, 2, 1.005)
    sent = [1.0]
    for k in range(1, 20):  # 20 ms ticks, no STATUS
        t = 1.0 + 0.02 * k
        for f in ctl.due(t):
            if isinstance(f, DriveCmd):
                assert f.enable == 0
                sent.append(t)
    gaps = [b - a for a, b in itertools.pairwise(sent)]
    assert gaps and max(gaps) <= RISE_MAX_GAP_S + 1e-9 and max(gaps) > 0.1
    assert ctl.counters.rise_withheld_frames > 0 and not ctl.rearm_required


def test_a_restart_seen_while_a_rise_waits_requires_a_rearm() -> None:
    ctl = _armed(1.0)
    _go(ctl, 2, 1.01)
    assert ctl.drive_frame(1.02) is None
    ctl.stm32_restarted()  # the BOOT status (stamped 1.05, read late) reveals a restart ...
    ctl.status_seen(1.05, ready=False)  # ... and is reported after that: it confirms nothing
    for i, t in enumerate((1.06, 1.08, 1.2, 1.5)):
        _go(ctl, 3 + i, t - 0.005)
        ctl.status_seen(t - 0.001)
        assert _frame(ctl, t).enable == 0  # the client's enable 1 does not drive
    assert ctl.rearm_required and ctl.counters.rearms == 1
    ctl.command(TeleopCommand(seq=10, enable=False), 1.52)  # the re-arm
    _go(ctl, 11, 1.53)
    assert ctl.drive_frame(1.54) is None  # and the rise after it waits too
    ctl.status_seen(1.6)
    _go(ctl, 12, 1.6)
    assert _frame(ctl, 1.62).enable == 1


def test_every_rise_waits_after_the_deadman_bus_late_and_an_estop_release() -> None:
    ctl = _armed(0.0)
    t, seq = 0.0, 2
    for holds, cause in enumerate(("first", "deadman", "bus_late", "estop"), start=1):
        ctl.status_seen(t + 0.005)
        if cause == "deadman":
            t += 0.5  # the client paused: the daemon's deadman stopped the car
            ctl.status_seen(t - 0.01)
        elif cause == "bus_late":
            ctl.bus_late = True
        elif cause == "estop":
            ctl.command(TeleopCommand(seq=seq, estop=True), t)
            assert _frame(ctl, t + 0.005).estop == 1  # at once, rise or not
            ctl.command(TeleopCommand(seq=seq + 1, enable=False), t + 0.01)  # release
            seq += 2
        assert _frame(ctl, t + 0.01).enable == 0  # the last enable 0 before the rise
        ctl.bus_late = False
        _go(ctl, seq, t + 0.015)
        assert ctl.drive_frame(t + 0.02) is None, cause  # no STATUS since: withheld
        assert ctl.counters.rise_holds == holds
        ctl.status_seen(t + 0.03)
        _go(ctl, seq + 1, t + 0.035)
        assert _frame(ctl, t + 0.04).enable == 1, cause
        seq, t = seq + 2, t + 0.05
    assert ctl.counters.rise_refusals == 0 and ctl.counters.estops == 1
    assert ctl.counters.deadman_trips == 1 and ctl.counters.bus_lag_holds == 1


def test_a_status_after_the_last_enable_0_frame_lets_the_rise_go_at_once() -> None:
    """An STM32 that reset after that STATUS has seen no enable 0 since: it ignores enable 1."""
    ctl = _armed(1.0)
    assert _frame(ctl, 1.02).enable == 0
    ctl.status_seen(1.03)  # 10 ms after the last (enable 0) frame went out
    _go(ctl, 2, 1.035)
    assert _frame(ctl, 1.04).enable == 1
    assert ctl.counters.rise_holds == 0 and ctl.rise_wait_last_s == 0.0
    ctl = _armed(1.0)
    assert _frame(ctl, 1.02).enable == 0
    ctl.status_seen(1.022)  # within the send margin: the frame may not have been out yet
    _go(ctl, 2, 1.035)
    assert ctl.drive_frame(1.04) is None and ctl.counters.rise_holds == 1


def test_an_estop_while_a_rise_waits_is_sent_at_once() -> None:
    ctl = _armed(0.0)
    _go(ctl, 2, 0.01)
    assert not [f for f in ctl.due(0.02) if isinstance(f, DriveCmd)]  # withheld: the rise waits
    ctl.command(TeleopCommand(seq=3, estop=True), 0.025)
    ctl.status_seen(0.03)  # the STATUS that would have confirmed the rise
    _go(ctl, 4, 0.035)
    drive = [f for f in ctl.due(0.04) if isinstance(f, DriveCmd)]
    assert drive == [DriveCmd(throttle=0, steering=0, enable=0, estop=1)]
    assert not ctl.rise_waiting


def test_no_status_within_the_bound_refuses_the_rise() -> None:
    ctl = _armed(1.0, rise_max_status_gap_s=0.3)
    _go(ctl, 2, 1.05)
    assert ctl.drive_frame(1.06) is None  # the rise is due at 1.06
    for i, t in enumerate((1.1, 1.2, 1.29, 1.35)):  # no STATUS since the one at 1.0
        _go(ctl, 3 + i, t)
        f = ctl.drive_frame(t)
        assert (f is None or f.enable == 0) and not ctl.rearm_required
    _go(ctl, 9, 1.37)
    assert _frame(ctl, 1.37).enable == 0
    assert ctl.rearm_required and ctl.counters.rise_refusals == 1  # a reset may hide there
    ctl.status_seen(1.4)  # the stream is back: the client must re-arm all the same
    _go(ctl, 10, 1.41)
    assert _frame(ctl, 1.42).enable == 0
    # a STATUS after the rise that came too long after the one before: refused as well
    ctl = _armed(1.0, rise_max_status_gap_s=0.3)
    _go(ctl, 2, 1.05)
    assert ctl.drive_frame(1.06) is None
    ctl.status_seen(1.35)  # 350 ms after the one before (a reset's BOOT may have been lost)
    _go(ctl, 3, 1.36)
    assert _frame(ctl, 1.36).enable == 0 and ctl.counters.rise_refusals == 1
    # a stream silent before the rise was due: its first STATUS after the gap refuses it
    ctl = _armed(1.0, rise_max_status_gap_s=0.3)
    _go(ctl, 2, 1.4)
    assert _frame(ctl, 1.4).enable == 0  # 0.4 s since the last frame: not withheld
    ctl.status_seen(1.45)
    assert _frame(ctl, 1.46).enable == 0 and ctl.counters.rise_refusals == 1


@pytest.mark.parametrize("lag_s", [0.0, 0.015, 0.035, 0.06, 0.09])
def test_no_drive_cmd_between_the_confirming_status_and_the_rise(lag_s: float) -> None:
    """The invariant the rule is for, on a 20 ms tick grid with STATUS every 100 ms read
    ``lag_s`` late: before every rising edge of enable, a STATUS (not BOOT) stamped after the
    last DRIVE_CMD came in -- so an STM32 reset after that STATUS has had no enable 0 since and
    ignores the enable 1.  The rise still comes, and the DRIVE_CMD never pause 200 ms."""
    ctl = _ctl()
    statuses = [0.0305 + 0.1 * k for k in range(40)]  # stamps; read at stamp + lag_s
    read = 0
    sent: list[tuple[float, DriveCmd]] = []
    rises = []
    for k in range(150):  # 3 s
        t = 0.02 * k
        while read < len(statuses) and statuses[read] + lag_s <= t:
            ctl.status_seen(statuses[read])
            read += 1
        if k % 50 == 0:  # every second: the client re-arms (enable 0), then drives
            ctl.command(TeleopCommand(seq=2 * k + 1, enable=False), t)
        else:
            ctl.command(TeleopCommand(seq=2 * k + 2, throttle_pct=20, enable=True), t)
        f = ctl.drive_frame(t)
        if f is None:
            continue
        if f.enable and sent and not sent[-1][1].enable:
            last_s = sent[-1][0]
            seen = statuses[:read]
            assert any(last_s < s <= t for s in seen), (lag_s, t, last_s)
            rises.append(t)
        sent.append((t, f))
    assert len(rises) == 3, rises  # one after each re-arm
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(sent)]
    assert max(gaps) < 0.2 - 0.02
    assert ctl.counters.rise_refusals == 0
