"""The daemon's transmit side: DRIVE_CMD / AUX_CMD / HOST_HEARTBEAT and the teleop commands.

**DRIVE_CMD from the daemon's own loop** every ``teleop.drive_period_s`` (20 ms), never the
kernel's periodic send: a stalled daemon must stop commanding the car.  What to send and when
is :class:`carslam.teleop.TeleopController`'s (deadman, estop latch, re-arm); this module numbers
the frames (the 4-bit ``counter`` per frame id), sends them, counts what fails (``send_failures``:
no ACK, buffer full, bus off) and puts what was sent into the bus recording, so the recording
holds both directions of the bus.  Client commands (the ROUTER's) go to the controller as they
are: the transport decoded them into :class:`carslam.teleop.TeleopCommand` already.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from carslam.daemon.counters import DaemonCounters
from carslam.teleop import TeleopCommand, TeleopController
from firmware_protocol import codec
from firmware_protocol.frames import AuxCmd, DriveCmd, HostHeartbeat

if TYPE_CHECKING:
    from carslam.config import CarslamConfig
    from carslam.daemon.persist import RotatingCandumpRecorder
    from carslam.transport.server import CommandServer

log = logging.getLogger(__name__)

#: what the host sends
HostFrame = DriveCmd | AuxCmd | HostHeartbeat


class Transmitter:
    """Sends the host's frames on ``bus`` (None, or ``read_only``: sends nothing)."""

    def __init__(
        self,
        config: CarslamConfig,
        teleop: TeleopController,
        counters: DaemonCounters,
        *,
        clock: Callable[[], float],
        read_only: bool,
    ) -> None:
        self.config = config
        self.teleop = teleop
        self.counters = counters
        self.clock = clock
        self.read_only = read_only
        self.bus: can.BusABC | None = None
        self.recorder: RotatingCandumpRecorder | None = None
        self.ticks = 0  #: teleop loop iterations (the watchdog's "the loop runs")
        self._tx_counter: Counter[int] = Counter()

    def send(self, frame: HostFrame) -> bool:
        """Number, encode and send one frame; False when not sent (counted when it failed)."""
        if self.read_only or self.bus is None:
            return False
        fid = type(frame).FRAME_ID
        numbered = dataclasses.replace(frame, counter=self._tx_counter[fid] % 16)
        try:
            msg = codec.encode(numbered, timestamp=self.clock())
            self.bus.send(msg, timeout=self.config.can.send_timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self.counters.send_failures += 1
            n = self.counters.send_failures
            if n & (n - 1) == 0:
                log.warning("CAN send of %s failed (%d so far): %s", type(frame).__name__, n, exc)
            return False
        self._tx_counter[fid] += 1
        self.counters.frames_sent += 1
        if self.recorder is not None:  # the recording holds both directions of the bus
            self.recorder.on_message_received(msg)
        return True

    async def drive_loop(self) -> None:
        """The frames the controller says are due, on its own grid (runs until cancelled)."""
        while True:
            self.ticks += 1
            now = self.clock()
            for frame in self.teleop.due(now):
                self.send(frame)
            delay = self.teleop.next_due_s() - self.clock()
            await asyncio.sleep(min(max(delay, 0.001), self.config.teleop.drive_period_s))

    def take_command(self, cmd: TeleopCommand) -> bool:
        """A validated client command; False when the controller refused it."""
        self.counters.teleop_commands += 1
        return self.teleop.command(cmd, self.clock())

    async def command_loop(self, server: CommandServer) -> None:
        """Every command the ROUTER accepted goes to the controller (runs until cancelled)."""
        while True:
            cmd = await server.recv()
            if cmd is None:
                continue
            self.take_command(cmd)
