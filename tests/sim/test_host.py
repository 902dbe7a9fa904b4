"""The simulated host (SimHost on the daemon's TeleopController): schedule, counters, re-arm."""

from __future__ import annotations

import math
import threading
import time

import can
import numpy as np
import pytest

from carslam.sim.drives import DriveCommand
from carslam.sim.host import SimHost
from carslam.sim.model import CarModel
from carslam.sim.source import SimSource
from firmware_protocol.codec import encode
from firmware_protocol.frames import (
    AuxCmd,
    DriveCmd,
    FaultFlag,
    HostHeartbeat,
    HostState,
    Stm32State,
    Stm32Status,
)

from .helpers import box_world


def _ticks(n: int, phase_s: float = 0.0025) -> np.ndarray:
    return phase_s + 0.02 * np.arange(n)


def test_schedule_on_the_simulated_clock_never_slips_a_tick() -> None:
    host = SimHost()
    seen: dict[type, list[float]] = {DriveCmd: [], AuxCmd: [], HostHeartbeat: []}
    counters: dict[type, list[int]] = {DriveCmd: [], AuxCmd: [], HostHeartbeat: []}
    for i, t in enumerate(_ticks(3000).tolist()):  # 60 s: float rounding must not matter
        if i % 5 == 1:  # the STM32's STATUS at 10 Hz (a rise of enable waits for one)
            host.observe(_status(Stm32State.IDLE, t=t - 0.001))
        for f in host.frames(DriveCommand(20, 10, True), t):
            seen[type(f)].append(t)
            counters[type(f)].append(f.counter)
    assert len(seen[DriveCmd]) == 3000
    np.testing.assert_allclose(np.diff(seen[HostHeartbeat]), 0.1, atol=1e-9)
    np.testing.assert_allclose(np.diff(seen[AuxCmd]), 0.5, atol=1e-9)  # unchanged lights
    for kind, values in counters.items():
        assert values == [k % 16 for k in range(len(values))], kind


def test_frames_carry_the_drive_and_lights() -> None:
    host = SimHost()
    frames = host.frames(DriveCommand(0, 80, True), 0.0025)
    drive = next(f for f in frames if isinstance(f, DriveCmd))
    aux = next(f for f in frames if isinstance(f, AuxCmd))
    hb = next(f for f in frames if isinstance(f, HostHeartbeat))
    # the rise of enable waits for a STATUS stamped after it (the daemon's rule)
    assert (drive.throttle, drive.steering, drive.enable, drive.estop) == (0, 0, 0, 0)
    host.observe(_status(Stm32State.IDLE, t=0.01))
    assert (aux.brake_light, aux.indicator_left, aux.indicator_right) == (1, 1, 0)
    assert hb.host_state == HostState.RUNNING
    # a change of the lights goes out at once, not at the 500 ms repeat
    frames = host.frames(DriveCommand(30, -70, True), 0.0225)
    aux = next(f for f in frames if isinstance(f, AuxCmd))
    assert (aux.brake_light, aux.indicator_left, aux.indicator_right) == (0, 0, 1)
    assert not any(isinstance(f, HostHeartbeat) for f in frames)
    drive = next(f for f in frames if isinstance(f, DriveCmd))
    assert (drive.throttle, drive.steering, drive.enable) == (30, -70, 1)  # no teleop clamping


def _status(state: Stm32State, flags: int = 0, t: float = 0.0) -> can.Message:
    return encode(Stm32Status(state=state, fault_flags=flags), timestamp=t)


def _drive(host: SimHost, t: float) -> DriveCmd | None:
    """The DRIVE_CMD the host sends at ``t`` (None: withheld while a rise of enable waits)."""
    frames = host.frames(DriveCommand(20, 0, True), t)
    return next((f for f in frames if isinstance(f, DriveCmd)), None)


def _enable(host: SimHost, t: float) -> int:
    f = _drive(host, t)
    assert f is not None, f"the DRIVE_CMD at {t} was withheld"
    return f.enable


def _start(host: SimHost) -> None:
    """Drive from t = 0: the rise is confirmed by the STATUS stamped 0.01."""
    assert _enable(host, 0.0) == 0
    host.observe(_status(Stm32State.IDLE, t=0.01))
    assert _enable(host, 0.02) == 1


def test_deadman_failsafe_is_answered_with_one_enable_0() -> None:
    host = SimHost()
    _start(host)
    host.observe(_status(Stm32State.FAILSAFE, FaultFlag.CMD_TIMEOUT, t=0.03))
    assert host.rearms == 1
    assert _enable(host, 0.04) == 0  # FAILSAFE -> IDLE
    host.observe(_status(Stm32State.FAILSAFE, FaultFlag.CMD_TIMEOUT, t=0.045))  # not yet seen
    assert host.rearms == 1
    # the drive goes on: that STATUS came after the enable 0 (no reset since can obey enable 1)
    assert _enable(host, 0.06) == 1


def test_a_restart_while_driving_is_answered_with_enable_0() -> None:
    host = SimHost()
    host.observe(_status(Stm32State.BOOT))  # boot before driving: nothing to do
    _start(host)
    assert host.rearms == 0
    host.observe(_status(Stm32State.BOOT, t=0.03))  # restarted while we drove
    assert host.rearms == 1
    assert _enable(host, 0.04) == 0  # BOOT -> IDLE
    assert _drive(host, 0.06) is None  # the rise waits for a STATUS after the last frame
    host.observe(_status(Stm32State.IDLE, t=0.07))
    assert _enable(host, 0.08) == 1


def test_a_restart_while_a_rise_waits_is_answered_with_enable_0() -> None:
    host = SimHost()
    host.observe(_status(Stm32State.IDLE, t=0.0))
    assert _enable(host, 0.02) == 0  # the rise waits ...
    host.observe(_status(Stm32State.BOOT, t=0.015))  # ... and a restart (stamped before) shows
    assert host.rearms == 1 and host.teleop.rearm_required
    assert _enable(host, 0.04) == 0  # the re-arm: enable 0 once
    assert _drive(host, 0.06) is None  # the new rise waits for a STATUS after it
    host.observe(_status(Stm32State.IDLE, t=0.1))
    assert _enable(host, 0.12) == 1


def test_pose_snapshot_is_whole_while_another_thread_steps_the_car() -> None:
    """The host thread's pose is one the car had (no coordinates mixed from different steps)."""
    src = SimSource(box_world(6.0, 6.0, start=(3.0, 3.0, 0.0)), CarModel.from_profile("ideal"))
    src.apply_command(40, 60, True)  # a circle of ~0.5 m radius: x, y and yaw all change
    stop = threading.Event()
    seen: set[tuple[float, tuple[float, float, float]]] = set()

    def reader() -> None:
        while not stop.is_set():
            seen.add(src.snapshot())

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for k in range(1, 150):  # 7.5 s in 50 ms steps (50 integrator steps each, without GIL)
            src.step(0.05 * k)
            time.sleep(0)  # let the reader in between steps too
    finally:
        stop.set()
        thread.join()
    assert len(seen) > 10
    for t_s, (x, y, yaw) in seen:
        ex, ey, eyaw = src.pose_at(t_s)
        assert (x, y) == pytest.approx((ex, ey), abs=1e-9)
        assert math.remainder(yaw - eyaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
