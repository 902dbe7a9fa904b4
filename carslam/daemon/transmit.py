"""The daemon's transmit side: DRIVE_CMD / AUX_CMD / HOST_HEARTBEAT and the teleop commands.

**DRIVE_CMD from the daemon's own loop** every ``teleop.drive_period_s`` (20 ms), never the
kernel's periodic send: a stalled daemon must stop commanding the car.  What to send and when
is :class:`carslam.teleop.TeleopController`'s (deadman, estop latch, re-arm); this module numbers
the frames (the 4-bit ``counter`` per frame id), sends them, counts what fails (``send_failures``:
no ACK, buffer full, bus off) and puts what was sent into the bus recording, so the recording
holds both directions of the bus.  Client commands (the ROUTER's) go to the controller as they
are: the transport decoded them into :class:`carslam.teleop.TeleopCommand` already.

**Monotonic time for every deadline**: the grid of DRIVE_CMD / HOST_HEARTBEAT and the deadman
run on ``mono_clock`` (``time.monotonic``), so a stepped wall clock (NTP, an RTC set late)
changes nothing; the wall ``clock`` only stamps the frames for the recording.

**A command's age counts from when it may have arrived**, not from when the loop got to it: if
the loop was held up (a tick more than :data:`STALL_S` after the one before), a command taken
while or just after that happened may have waited in the socket all along, so it is aged from
the tick before the hold-up (:meth:`Transmitter.arrival_s`).  A 150 ms stall thus no longer
lets the car drive 400 ms after the last command.

**A late loop stops the car earlier**: the drive loop measures how late its ticks come (the
gap to the tick before, beyond ``drive_period_s``) and tells the controller the most of the
last :data:`LATENESS_WINDOW_S` (:attr:`carslam.teleop.TeleopController.tick_lateness_s`): the
deadman fires that much earlier (up to half of ``deadman_s``), so the throttle-0 frame, if it
comes as late, still reaches the bus within ``deadman_s`` of the last command.  Measured in
the one-CPU test guest: 247 ms from a client's last command to throttle 0 on the bus before,
with DRIVE_CMD gaps up to 76 ms (docs/hil.md).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections import Counter, deque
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
#: a gap between two ticks of the drive loop longer than this is a hold-up of the loop (well
#: above the jitter of a busy machine, well below the 250 ms deadman)
STALL_S = 0.1
#: how long a late tick of the drive loop keeps the deadman's extra margin
LATENESS_WINDOW_S = 10.0


class LatenessWindow:
    """The largest lateness noted in the last ``window_s`` (a few entries: only the times it
    grew are kept)."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._items: deque[tuple[float, float]] = deque()  # (time, lateness), lateness falling

    def note(self, now_s: float, late_s: float) -> None:
        if late_s <= 0.0:
            return
        while self._items and self._items[-1][1] <= late_s:
            self._items.pop()  # a larger, later lateness outlives the smaller ones before it
        self._items.append((now_s, late_s))

    def max_s(self, now_s: float) -> float:
        while self._items and now_s - self._items[0][0] > self.window_s:
            self._items.popleft()
        return self._items[0][1] if self._items else 0.0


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
        mono_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.teleop = teleop
        self.counters = counters
        self.clock = clock
        self.mono_clock = mono_clock
        self.read_only = read_only
        self._tick_s: float | None = None  #: the drive loop's last tick (monotonic)
        self._stall = (-1.0, -1.0)  #: (the tick before, the tick after) the last hold-up
        self.longest_gap_s = 0.0  #: the drive loop's longest gap between ticks so far
        self.bus: can.BusABC | None = None
        self.recorder: RotatingCandumpRecorder | None = None
        self.ticks = 0  #: teleop loop iterations (the watchdog's "the loop runs")
        self._rise_refusals_logged = 0
        self.lateness = LatenessWindow(LATENESS_WINDOW_S)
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
            now = self.mono_clock()
            if self._tick_s is not None:
                gap = now - self._tick_s
                self.longest_gap_s = max(self.longest_gap_s, gap)
                if gap > STALL_S:
                    self._stall = (self._tick_s, now)
                self.lateness.note(now, gap - self.config.teleop.drive_period_s)
                self.teleop.tick_lateness_s = self.lateness.max_s(now)
            self._tick_s = now
            for frame in self.teleop.due(now):
                self.send(frame)
            self._log_rise_refusals()
            delay = self.teleop.next_due_s() - self.mono_clock()
            await asyncio.sleep(min(max(delay, 0.001), self.config.teleop.drive_period_s))

    def _log_rise_refusals(self) -> None:
        """A refused rise of enable (no STM32_STATUS came to confirm it) is logged: 1st, 2nd,
        4th, 8th ... (a bus without STATUS would refuse every rise)."""
        n = self.teleop.counters.rise_refusals
        if n != self._rise_refusals_logged:
            self._rise_refusals_logged = n
            if n & (n - 1) == 0:
                log.warning(
                    "a rise of enable was refused (%d so far): no STM32_STATUS stamped after the"
                    " last DRIVE_CMD within teleop.rise_max_status_gap_s -- an STM32 reset"
                    " cannot be ruled out; standing until the client re-arms (enable 0 -> 1)",
                    n,
                )

    def arrival_s(self, now_s: float) -> float:
        """The earliest a command taken at ``now_s`` may have arrived (see the module doc)."""
        tick = self._tick_s
        if tick is None:
            return now_s
        if now_s - tick > STALL_S:  # the loop is held up right now (the drive loop not run)
            return tick
        before, after = self._stall
        if now_s - after < self.config.teleop.drive_period_s:  # just after a hold-up
            return before
        return now_s

    def take_command(self, cmd: TeleopCommand) -> bool:
        """A validated client command; False when the controller refused it."""
        self.counters.teleop_commands += 1
        return self.teleop.command(cmd, self.arrival_s(self.mono_clock()))

    async def command_loop(self, server: CommandServer) -> None:
        """Every command the ROUTER accepted goes to the controller (runs until cancelled)."""
        while True:
            cmd = await server.recv()
            if cmd is None:
                continue
            self.take_command(cmd)
