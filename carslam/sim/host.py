"""The simulated host's side of the bus, on the daemon's teleop controller.

A drive (command script, route driver, recorded commands) plays the *client*: every 20 ms its
:class:`~carslam.sim.drives.DriveCommand` becomes a :class:`~carslam.teleop.TeleopCommand`
(brake light while the throttle is 0, the indicator of a steering beyond +-50 %), and the
daemon's controller turns it into the frames carslam's daemon would send (docs/protocol.md):
DRIVE_CMD every 20 ms, AUX_CMD on change and every 500 ms, HOST_HEARTBEAT (RUNNING) every
100 ms.  The controller's rules therefore hold in the simulator too: clamping, the deadman,
and the re-arm after the STM32's deadman tripped (STATUS FAILSAFE + cmd_timeout, e.g. this
process stalled) or after an STM32 restart (STATUS BOOT while the host was driving): the host
sends enable = 0 once (FAILSAFE -> IDLE, BOOT -> IDLE), then the drive's commands again.
Every STATUS is reported to the controller with its timestamp (:meth:`SimHost.observe`), so a
rise of enable waits for a STATUS stamped after it, as in the daemon: a drive starts up to one
STATUS period (100 ms) after its first enable = 1.
:class:`SimHost` numbers the frames (E2E alive counters, as the daemon's sender does) and
encodes them.  Offline (:mod:`carslam.sim.runner`) and online (:mod:`carslam.sim.online`) use
the same object; only the clock differs.

Timing on the simulated clock: :meth:`TeleopController.due` keeps its DRIVE_CMD and
HOST_HEARTBEAT deadlines on the grid of its first call and repeats AUX_CMD ``aux_period_s``
after the last one; a deadline counts as met a rounding error early
(:data:`carslam.teleop.GRID_TOLERANCE_S`), so on the exact 20 ms tick grid every tick gets its
DRIVE_CMD, every 5th its heartbeat and every 25th the AUX repeat.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import can

from carslam.sim.drives import DriveCommand
from carslam.teleop import HeartbeatInfo, TeleopCommand, TeleopConfig, TeleopController
from firmware_protocol.codec import decode, encode
from firmware_protocol.errors import ProtocolError
from firmware_protocol.frames import (
    AuxCmd,
    DriveCmd,
    FaultFlag,
    HostHeartbeat,
    HostState,
    Stm32State,
    Stm32Status,
)

DRIVE_PERIOD_S = 0.020  #: DRIVE_CMD period; the host's loop runs at this tick
HEARTBEAT_PERIOD_S = 0.100
AUX_PERIOD_S = 0.500

#: the daemon's controller with the contract's periods; the sim's drives may use full range
SIM_TELEOP = TeleopConfig(
    drive_period_s=DRIVE_PERIOD_S,
    heartbeat_period_s=HEARTBEAT_PERIOD_S,
    aux_period_s=AUX_PERIOD_S,
    max_throttle_pct=100,
    max_steering_pct=100,
)
_RUNNING = HeartbeatInfo(host_state=HostState.RUNNING)
HostFrame = DriveCmd | AuxCmd | HostHeartbeat


class SimHost:
    """The simulated host (see the module docstring); call :meth:`tick` every 20 ms."""

    def __init__(self, channel: str = "can0") -> None:
        self.channel = channel
        self.teleop = TeleopController(SIM_TELEOP, heartbeat=lambda: _RUNNING)
        self._seq = 0
        self._counters: dict[int, int] = {}
        self._driving = False  #: the last DRIVE_CMD had enable = 1
        self.rearms = 0  #: deadman trips / STM32 restarts answered with enable = 0
        self.last_command = DriveCommand(0, 0, False)

    @staticmethod
    def clock_offset_s(mono_start_s: float) -> float:
        """The ``clock_offset_s`` of :meth:`observe` for a host whose ``now_s`` counts from
        ``mono_start_s`` on the monotonic clock while frames are stamped on the wall clock."""
        return time.time() - (time.monotonic() - mono_start_s)

    def observe(self, msg: can.Message, clock_offset_s: float = 0.0) -> None:
        """A frame from the bus: STATUS FAILSAFE + cmd_timeout or BOOT -> re-arm.

        Every STATUS is then reported to the controller, stamped ``msg.timestamp -
        clock_offset_s`` on the clock of :meth:`frames`' ``now_s`` (offline both are the
        simulation time: 0; on a bus, the wall clock minus the host loop's clock)."""
        if msg.arbitration_id != Stm32Status.FRAME_ID or len(msg.data) != 8:
            return
        try:
            status = decode(msg)
        except ProtocolError:
            return
        if not isinstance(status, Stm32Status):
            return
        timed_out = status.state == Stm32State.FAILSAFE and bool(
            status.fault_flags & FaultFlag.CMD_TIMEOUT
        )
        if timed_out and self.teleop.firmware_failsafe():
            self.rearms += 1
        elif (
            status.state == Stm32State.BOOT
            and (self._driving or self.teleop.rise_waiting)
            and not self.teleop.rearm_required
        ):
            self.teleop.stm32_restarted()
            self.rearms += 1
        ready = status.state != Stm32State.BOOT
        self.teleop.status_seen(msg.timestamp - clock_offset_s, ready=ready)

    def frames(self, cmd: DriveCommand, now_s: float) -> list[HostFrame]:
        """The numbered frames the host sends at ``now_s`` for the drive's command ``cmd``."""
        self.last_command = cmd
        self._seq += 1
        teleop = self.teleop
        enable = cmd.enable and not teleop.rearm_required  # re-arm: enable = 0 once
        teleop.command(
            TeleopCommand(
                seq=self._seq,
                throttle_pct=cmd.throttle_pct,
                steering_pct=cmd.steering_pct,
                enable=enable,
                brake_light=cmd.throttle_pct == 0,
                indicator_left=cmd.steering_pct > 50,
                indicator_right=cmd.steering_pct < -50,
                client="sim",
            ),
            now_s,
        )
        due = teleop.due(now_s)
        out: list[HostFrame] = []
        for frame in due:
            fid = type(frame).FRAME_ID
            counter = self._counters.get(fid, 0)
            self._counters[fid] = (counter + 1) & 0xF
            if isinstance(frame, DriveCmd):
                self._driving = bool(frame.enable)
            out.append(dataclasses.replace(frame, counter=counter))
        return out

    def messages(self, cmd: DriveCommand, now_s: float, timestamp: float) -> list[can.Message]:
        """:meth:`frames` encoded, stamped ``timestamp``, marked as sent by the host."""
        return [self._message(f, timestamp) for f in self.frames(cmd, now_s)]

    def _message(self, frame: Any, timestamp: float) -> can.Message:
        msg = encode(frame, timestamp=timestamp)
        msg.is_rx = False
        msg.channel = self.channel
        return msg
