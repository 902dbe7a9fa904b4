"""Teleop commands from clients -> the frames the host sends to the STM32 (pure, time-injected).

The daemon calls :meth:`TeleopController.command` for every validated client command and
:meth:`TeleopController.due` from its own loop (never python-can's kernel-side periodic send,
which would keep repeating the last throttle if the daemon stalled).  ``due(now_s)`` returns the
frames whose time has come (docs/protocol.md):

- ``DRIVE_CMD`` every ``drive_period_s`` (20 ms).  **Deadman**: no fresh client command
  for ``deadman_s`` (250 ms) -> throttle 0, steering 0, enable 0 -- the first such frame
  goes out within ``deadman_s`` of the last command (:meth:`TeleopController.live`); a
  command's age counts from when it *arrived* (the caller passes that time, see
  carslam.daemon.transmit), all times on a monotonic clock.  **Estop latch**: a command
  with ``estop`` latches -- before any other check (teleop disabled, sequence): stopping is
  always allowed; DRIVE_CMD then carries estop = 1, enable = 0, throttle 0 until it is
  **released** with a command that has ``estop = false`` *and* ``enable = false`` (the same
  "enable goes 0 then 1" rule the firmware applies) from the client that pressed it or one
  of ``estop_release_keys``; a release from anyone else is refused and counted
  (``refused_release``).  ``on_latch(latched, by)`` is told every change (the daemon
  persists the latch: it survives a restart).  After an **STM32 restart**
  (:meth:`TeleopController.stm32_restarted`), and after the *firmware's* deadman tripped
  (:meth:`TeleopController.firmware_failsafe`: the host went silent for 200 ms, e.g. a
  stalled process), the same re-arm is required: the daemon sends enable = 0 (which also
  brings the STM32 from FAILSAFE back to IDLE), and a car does not drive off again on a
  command that was in force before until the client has sent enable = false, then true.
  **A rise of enable waits for the STM32's word**: the daemon learns of an STM32 reset only
  from a STATUS frame (10 Hz, plus its read lag), while a freshly booted STM32 drives as soon
  as it sees enable 0 and then 1.  So every rising edge of enable on the bus (first drive,
  after a re-arm, an e-stop release, the daemon's deadman, ``bus_late``, the explorer's start)
  goes out only once the caller has reported (:meth:`TeleopController.status_seen`) an
  STM32_STATUS that was *stamped after the last DRIVE_CMD we sent* (:data:`RISE_SEND_MARGIN_S`)
  and is not a BOOT status: an STM32 that reset after that STATUS has seen no enable 0 since,
  so it ignores the enable 1; one that reset before it said BOOT there (a restart:
  ``rearm_required`` as above).  While a rise waits (``rise_holds``) the DRIVE_CMD are
  withheld -- the STATUS must come after the last one, whatever the read lag -- but they are
  never more than :data:`RISE_MAX_GAP_S` apart (the firmware's deadman is 200 ms): an enable-0
  frame goes out then, and the wait goes on.  A rise that waited
  ``rise_max_status_gap_s``, or a gap that long in the STATUS stream before the confirming
  one (a reset whose BOOT status was lost could hide in it), is refused: re-arm required,
  counted in ``rise_refusals``.  A rise thus comes up to one STATUS period (100 ms) plus the
  read lag after the command (:attr:`TeleopController.rise_wait_max_s`); the e-stop frame is
  never withheld.
- ``AUX_CMD`` when lights/buzzer change, and at least every ``aux_period_s`` (500 ms).
- ``HOST_HEARTBEAT`` every ``heartbeat_period_s`` (100 ms) with the host state, the daemon's
  CPU use and the particle count, from a provider the daemon sets.

DRIVE_CMD and HOST_HEARTBEAT keep a fixed grid from the first call; a deadline counts as met
up to :data:`GRID_TOLERANCE_S` (0.1 ms) early, so a caller on an exact 20 ms tick grid (the
simulator's clock) gets exactly one DRIVE_CMD per tick, a heartbeat every 5th and the AUX
repeat every 25th, however the float times round.

Commands older than the newest one seen in their session (sequence number not increasing)
are refused and counted, as are commands while teleop is disabled in the config.  Nothing here
reads a clock or touches the bus: tests drive it with explicit times.  Frames come out with
``counter = 0``; the daemon's sender numbers them when it actually transmits.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from carslam.teleop_config import TeleopConfig
from firmware_protocol.frames import AuxCmd, Buzzer, DriveCmd, HostHeartbeat, HostState

__all__ = ["HeartbeatInfo", "TeleopCommand", "TeleopConfig", "TeleopController"]


@dataclass(frozen=True)
class TeleopCommand:
    """A drive + auxiliary command from a client: the one type, from the wire to the controller.

    It is also the ROUTER request ``teleop`` of the wire schema
    (:mod:`carslam.transport.schema` decodes it and checks the ranges; docs/transport.md).
    Field names follow the DRIVE_CMD / AUX_CMD signals of docs/protocol.md; percentages are
    -100..100 (steering positive = left; the controller rounds and clamps them), buzzer 0 off,
    1 on, 2 beep.  ``client`` says who sent it (the lease and the e-stop release rule): the
    transport's server fills it in (hex of the ZeroMQ routing id; with CURVE the client's Z85
    public key); ``session`` is the connection it came over (the routing id), for the sequence
    check: a restarted client starts a new session.  Neither is on the wire.
    """

    seq: int
    throttle_pct: float = 0
    steering_pct: float = 0
    enable: bool = False
    estop: bool = False
    headlights: bool = False
    brake_light: bool = False
    indicator_left: bool = False
    indicator_right: bool = False
    hazard: bool = False
    buzzer: int = 0
    client: str = ""
    session: str = ""

    TYPE = "teleop"  #: the wire schema's message type


@dataclass
class TeleopCounters:
    commands: int = 0
    refused_stale: int = 0  #: sequence number not newer than the last one from that client
    refused_disabled: int = 0
    refused_release: int = 0  #: e-stop releases from a client that may not release it
    estops: int = 0
    deadman_trips: int = 0  #: transitions from driving to deadman-stopped
    rearms: int = 0  #: STM32 restarts / firmware deadman trips that required enable 0 -> 1
    bus_lag_holds: int = 0  #: times the daemon held the car while it read the bus too late
    rise_holds: int = 0  #: rises of enable held until a STATUS stamped after them was seen
    rise_refusals: int = 0  #: rises refused: no STATUS within rise_max_status_gap_s (re-arm)
    rise_withheld_frames: int = 0  #: DRIVE_CMD not sent while a rise waited for a STATUS
    drive_frames: int = 0
    aux_frames: int = 0
    heartbeat_frames: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class HeartbeatInfo:
    host_state: int = HostState.STARTING
    cpu_load_pct: float = 0.0
    particles: int = 0


#: a deadline counts as met this long before it: far below any period (>= 5 ms) and any
#: timing the firmware checks (its 200 ms deadman), far above the rounding error of float
#: times (an epoch time in seconds has a resolution of 0.24 us), so a caller on an exact tick
#: grid -- a simulated clock, or asyncio waking at the deadline -- never slips a whole tick
GRID_TOLERANCE_S = 1e-4


#: a STATUS stamped this long after the last DRIVE_CMD was made came after that frame was on
#: the bus (the frame waits a little in the send queue): it confirms a rise of enable
RISE_SEND_MARGIN_S = 0.005
#: while a rise waits, DRIVE_CMD are withheld, but never so long that two of them come more
#: than this apart (the next tick's period and the loop's recent lateness counted in): the
#: firmware's deadman trips at 200 ms.  A STATUS stamped after the last frame confirms the
#: rise if it is read before the next one goes out, so a read lag up to ~30 ms never delays a
#: rise by more than one STATUS period (100 ms)
RISE_MAX_GAP_S = 0.15


#: sessions whose last sequence number is remembered (least recently heard forgotten first)
MAX_SESSIONS = 64


def _clamp(v: float, limit: int) -> int:
    return int(max(-limit, min(limit, round(v))))


@dataclass
class TeleopController:
    """See the module docstring.  ``heartbeat`` supplies the HOST_HEARTBEAT values."""

    config: TeleopConfig
    heartbeat: Callable[[], HeartbeatInfo] = field(default=lambda: HeartbeatInfo())
    counters: TeleopCounters = field(default_factory=TeleopCounters)

    def __post_init__(self) -> None:
        self._last: TeleopCommand | None = None
        self._last_cmd_s: float | None = None
        self._seq: dict[str, int] = {}
        self.estop_latched = False
        self.rearm_required = False
        self._enabled_sent = False  # the last DRIVE_CMD had enable = 1
        self._next_drive_s: float | None = None
        self._next_aux_s: float | None = None
        self._next_hb_s: float | None = None
        self._aux_sent: AuxCmd | None = None
        self._was_live = False
        #: who pressed the latched e-stop (client identity)
        self.estop_by: str | None = None
        #: told every latch change: ``on_latch(latched, by)``
        self.on_latch: Callable[[bool, str], None] | None = None
        #: how late the caller's recent ticks came (the daemon's drive loop sets it): the
        #: deadman fires that much earlier, so that a throttle-0 frame as late still reaches
        #: the bus within ``deadman_s`` (capped: :meth:`live`)
        self.tick_lateness_s = 0.0
        #: the daemon reads the bus ``max_rx_lag_s`` or more behind it (it sets this): the car
        #: is held (enable 0) -- a reset of the STM32 would be seen that late
        self.bus_late = False
        self._was_bus_late = False
        #: the rise of enable waiting for a STATUS: when it was first due (None: none waits)
        self._rise_due_s: float | None = None
        self._status_s: float | None = None  #: the stamp of the newest STATUS reported
        self._status_prev_s: float | None = None  #: the stamp of the STATUS before it
        self._status_ready = False  #: the newest STATUS was not a BOOT status
        self._last_frame_s: float | None = None  #: when the last DRIVE_CMD was made
        self.rise_wait_last_s = 0.0  #: how long the last granted rise was held
        self.rise_wait_max_s = 0.0  #: the longest hold of a granted rise so far

    # -- input ------------------------------------------------------------------------------
    def command(self, cmd: TeleopCommand, now_s: float) -> bool:
        """Take a client command; return False when it is refused (and counted)."""
        c = self.counters
        key = cmd.session or cmd.client
        last_seq = self._seq.get(key)
        if cmd.estop:  # before every other check: stopping is always allowed
            self._remember(key, cmd.seq if last_seq is None else max(cmd.seq, last_seq))
            c.commands += 1
            if not self.estop_latched:
                c.estops += 1
                self.latch(cmd.client)
            self._last = cmd
            self._last_cmd_s = now_s
            return True
        if not self.config.enabled:
            c.refused_disabled += 1
            return False
        if last_seq is not None and cmd.seq <= last_seq:
            c.refused_stale += 1
            return False
        self._remember(key, cmd.seq)
        c.commands += 1
        if self.estop_latched and not cmd.enable:
            if self.may_release(cmd.client):
                self.release()
            else:
                c.refused_release += 1
        if self.rearm_required and not cmd.enable:
            self.rearm_required = False
        self._last = cmd
        self._last_cmd_s = now_s
        return True

    def _remember(self, key: str, seq: int) -> None:
        self._seq.pop(key, None)
        self._seq[key] = seq
        while len(self._seq) > MAX_SESSIONS:
            del self._seq[next(iter(self._seq))]

    def may_release(self, client: str) -> bool:
        """The release rule: the client that pressed the e-stop, or an allow-listed key."""
        return client == self.estop_by or client in self.config.estop_release_keys

    def latch(self, by: str) -> None:
        """Latch the e-stop (pressed by ``by``)."""
        self.estop_latched = True
        self.estop_by = by
        if self.on_latch is not None:
            self.on_latch(True, by)

    def release(self) -> None:
        by = self.estop_by or ""
        self.estop_latched = False
        self.estop_by = None
        if self.on_latch is not None:
            self.on_latch(False, by)

    def restore_latch(self, by: str) -> None:
        """Start latched (the latch saved by a previous run): no ``on_latch`` call."""
        self.estop_latched = True
        self.estop_by = by

    def stm32_restarted(self) -> None:
        """The STM32 rebooted: stand until a client sends enable = false (then true)."""
        self.require_rearm()

    def firmware_failsafe(self) -> bool:
        """The STM32 reports its deadman tripped (FAILSAFE + cmd_timeout).

        Only when the host was commanding the car (enable 1) does this require a re-arm;
        returns True then.  A FAILSAFE while standing clears itself with our enable = 0.
        """
        if self.rearm_required or self.estop_latched or not self._enabled_sent:
            return False
        self.require_rearm()
        return True

    def require_rearm(self) -> None:
        self.counters.rearms += 1
        self.rearm_required = True
        self._rise_due_s = None  # a rise waiting meanwhile is off

    def status_seen(self, stamp_s: float, ready: bool = True) -> None:
        """An STM32_STATUS stamped ``stamp_s`` (on this controller's clock) was processed;
        ``ready``: it was not a BOOT status (a FAILSAFE one is: after an e-stop the STM32
        leaves FAILSAFE only on enable 0 then 1, so the rise must be able to go out).

        Call it for every valid STATUS, *after* reporting what it revealed (a restart:
        :meth:`stm32_restarted`; a deadman FAILSAFE: :meth:`firmware_failsafe`).  The newest
        one confirms a waiting rise of enable at the next :meth:`drive_frame` if it was
        stamped after the last DRIVE_CMD and says ``ready``; a gap longer than
        ``rise_max_status_gap_s`` before it, while a rise waits, refuses the rise.
        """
        prev_s = self._status_s
        if prev_s is not None and stamp_s <= prev_s:
            return  # not newer than the newest: it proves nothing more
        gap_s = self.config.rise_max_status_gap_s
        if self._rise_due_s is not None and prev_s is not None and stamp_s - prev_s > gap_s:
            self._refuse_rise()
        self._status_prev_s, self._status_s, self._status_ready = prev_s, stamp_s, ready

    @property
    def rise_waiting(self) -> bool:
        """A rise of enable is held, waiting for a STATUS."""
        return self._rise_due_s is not None

    def _refuse_rise(self) -> None:
        """No STATUS came within the bound: a reset cannot be ruled out -- re-arm required."""
        self.counters.rise_refusals += 1
        self.rearm_required = True
        self._rise_due_s = None

    def forget_client(self, client: str) -> None:
        """A client disconnected: its sequence numbers may restart."""
        self._seq.pop(client, None)

    # -- state ------------------------------------------------------------------------------
    def live(self, now_s: float) -> bool:
        """A fresh command is in force (the deadman has not tripped).

        A frame at ``now_s`` drives only if the one after next (two ``drive_period_s`` later)
        would still be within ``deadman_s`` of the last command: the first throttle-0 DRIVE_CMD
        is due ``deadman_s - drive_period_s`` after the command stopped (230 ms), so even a
        frame a whole period late reaches the bus within ``deadman_s``.  A caller whose ticks
        have recently come late (:attr:`tick_lateness_s`) gets that much more margin, up to
        half of ``deadman_s``: a loaded machine stops the car earlier, never later."""
        if self._last_cmd_s is None:
            return False
        cfg = self.config
        base_s = 2 * cfg.drive_period_s
        extra_s = min(max(self.tick_lateness_s, 0.0), max(cfg.deadman_s / 2 - base_s, 0.0))
        return now_s - self._last_cmd_s < cfg.deadman_s - base_s - extra_s

    def drive_frame(self, now_s: float) -> DriveCmd | None:
        """The DRIVE_CMD the car should get right now; None: withheld while a rise of enable
        waits for a STATUS (the module docstring).  The caller sends what this returns at
        once: a rise is judged against the frames it returned."""
        drive = self._drive_frame(now_s)
        if drive is None:
            self.counters.rise_withheld_frames += 1
            return None
        self._enabled_sent = bool(drive.enable)
        self._last_frame_s = now_s
        return drive

    def _drive_frame(self, now_s: float) -> DriveCmd | None:
        cfg = self.config
        live = self.live(now_s)
        if self._was_live and not live:
            self.counters.deadman_trips += 1
        self._was_live = live
        if self.bus_late and not self._was_bus_late:
            self.counters.bus_lag_holds += 1
        self._was_bus_late = self.bus_late
        stand = DriveCmd(throttle=0, steering=0, enable=0, estop=0)
        if self.estop_latched:
            self._rise_due_s = None
            return DriveCmd(throttle=0, steering=0, enable=0, estop=1)
        cmd = self._last
        if not live or cmd is None or not cmd.enable or self.rearm_required or self.bus_late:
            self._rise_due_s = None
            return stand
        if not self._enabled_sent and not self._rise_confirmed(now_s):
            if self.rearm_required:  # refused just now: stand until the client re-arms
                return stand
            # withheld while the next frame, as late as recent ticks, still keeps the gap
            last_s, next_in_s = self._last_frame_s, cfg.drive_period_s + self.tick_lateness_s
            if last_s is not None and now_s - last_s + next_in_s <= RISE_MAX_GAP_S:
                return None
            return stand  # feed the firmware's deadman; the rise keeps waiting
        return DriveCmd(
            throttle=_clamp(cmd.throttle_pct, cfg.max_throttle_pct),
            steering=_clamp(cmd.steering_pct, cfg.max_steering_pct),
            enable=1,
            estop=0,
        )

    def _rise_confirmed(self, now_s: float) -> bool:
        """The frame at ``now_s`` would raise enable 0 -> 1: has a STATUS stamped after the
        last DRIVE_CMD (and no longer than ``rise_max_status_gap_s`` after the one before it),
        not a BOOT one?  Starts, times and refuses the wait (module docstring)."""
        cfg = self.config
        last_s, status_s, prev_s = self._last_frame_s, self._status_s, self._status_prev_s
        confirmed = (
            last_s is not None
            and status_s is not None
            and self._status_ready
            and status_s >= last_s + RISE_SEND_MARGIN_S
            and (prev_s is None or status_s - prev_s <= cfg.rise_max_status_gap_s)
        )
        due_s = self._rise_due_s
        if confirmed:
            self._rise_due_s = None
            self.rise_wait_last_s = wait_s = 0.0 if due_s is None else max(now_s - due_s, 0.0)
            self.rise_wait_max_s = max(self.rise_wait_max_s, wait_s)
            return True
        if due_s is None:  # the rise is due now: it waits
            self._rise_due_s = due_s = now_s
            self.counters.rise_holds += 1
        if now_s - due_s > cfg.rise_max_status_gap_s:  # no STATUS came to confirm it
            self._refuse_rise()
        return False

    def aux_frame(self) -> AuxCmd:
        """Lights/buzzer as last commanded (they keep their state without fresh commands)."""
        cmd = self._last
        if cmd is None:
            return AuxCmd()
        buzzer = cmd.buzzer if cmd.buzzer in (0, 1, 2) else 0
        return AuxCmd(
            headlights=int(cmd.headlights),
            brake_light=int(cmd.brake_light),
            indicator_left=int(cmd.indicator_left),
            indicator_right=int(cmd.indicator_right),
            hazard=int(cmd.hazard),
            buzzer=Buzzer(buzzer),
        )

    def heartbeat_frame(self) -> HostHeartbeat:
        info = self.heartbeat()
        return HostHeartbeat(
            host_state=HostState(int(info.host_state)),
            cpu_load=max(0, min(65535, round(info.cpu_load_pct * 10))),
            particles=max(0, min(255, int(info.particles))),
        )

    # -- output -----------------------------------------------------------------------------
    def due(self, now_s: float) -> list[DriveCmd | AuxCmd | HostHeartbeat]:
        """Every frame due at ``now_s`` (call at least every ``drive_period_s``).

        A deadline is met by a call up to :data:`GRID_TOLERANCE_S` before it (see
        :func:`_is_due`), so a caller on an exact tick grid never slips a tick by rounding.
        """
        cfg = self.config
        c = self.counters
        out: list[DriveCmd | AuxCmd | HostHeartbeat] = []
        if _is_due(self._next_drive_s, now_s):
            drive = self.drive_frame(now_s)
            if drive is not None:
                out.append(drive)
                c.drive_frames += 1
            self._next_drive_s = _next(self._next_drive_s, now_s, cfg.drive_period_s)
        aux = self.aux_frame()
        if aux != self._aux_sent or _is_due(self._next_aux_s, now_s):
            out.append(aux)
            c.aux_frames += 1
            self._aux_sent = aux
            self._next_aux_s = now_s + cfg.aux_period_s
        if _is_due(self._next_hb_s, now_s):
            out.append(self.heartbeat_frame())
            c.heartbeat_frames += 1
            self._next_hb_s = _next(self._next_hb_s, now_s, cfg.heartbeat_period_s)
        return out

    def next_due_s(self) -> float:
        """The earliest time :meth:`due` has something to send (the loop sleeps until then)."""
        times = [
            t for t in (self._next_drive_s, self._next_aux_s, self._next_hb_s) if t is not None
        ]
        return min(times) if times else 0.0


def _is_due(deadline_s: float | None, now_s: float) -> bool:
    """``now_s`` has reached ``deadline_s`` (None: nothing sent yet), within the tolerance."""
    return deadline_s is None or now_s >= deadline_s - GRID_TOLERANCE_S


def _next(prev_s: float | None, now_s: float, period_s: float) -> float:
    """The deadline after ``prev_s``, which was met at ``now_s``.

    On time or late: the fixed grid, ``prev_s + period_s``; if the loop fell a whole period
    behind, the grid restarts from ``now_s`` (one frame, not a burst).  Met early (within
    :data:`GRID_TOLERANCE_S`, i.e. a rounding error of the caller's clock): the grid moves to
    ``now_s``, so a caller whose ticks are a rounding error shorter than the period (a
    simulated clock summing 20 ms steps) stays on its ticks instead of drifting off them.
    """
    if prev_s is None or now_s < prev_s:
        return now_s + period_s
    nxt = prev_s + period_s
    return nxt if nxt > now_s else now_s + period_s
