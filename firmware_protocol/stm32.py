"""The fake STM32: the car's sensor/actuator board as the host sees it on the bus.

:class:`Stm32Emulator` implements the firmware's side of docs/protocol.md on top of a
:class:`~firmware_protocol.source.SensorSource` (the car and its sensors).  It is
*time-stepped*: ``advance(t_s)`` returns every frame due up to emulator time ``t_s``, so the
same object serves the offline simulator (a loop as fast as it can) and real-time runs on a
bus (:func:`run_on_bus`, scheduled against a monotonic clock so it never drifts).

Clocks.  ``t_s`` is *emulator time*: seconds since the emulator started, continuous across
STM32 resets (the simulation clock; :meth:`SensorSource.step` gets it).  Message timestamps
are ``t0 + t_s``.  The firmware's millisecond tick counts from the last (re)boot: ``tick_ms =
floor((t_s - boot_s) * 1000) mod 2048``.

What is sent (boot at ``boot_s``; all times exact multiples, no accumulated rounding):

- STM32_STATUS at ``boot_s + k * 0.1`` (10 Hz) -- at a reboot it is the first frame sent, so
  the host sees state BOOT before any counter restarts;
- ODOMETRY at ``boot_s + k * 0.01`` (100 Hz), the source sampled at that instant;
- per lidar revolution r, starting at ``T = boot_s + r * period`` (``period`` = the header's
  ``period`` field x 10 us, 0.18182 s for 5.5 Hz): LIDAR_SCAN_HEADER at T (tick of bin 0);
  LIDAR_SEGMENT i at ``T + (3 i + 2) * period / n_bins``, the instant its last bin is
  measured; LIDAR_SCAN_TRAILER right after the last segment (CRC-16 over all ranges).
  Frames due at the same instant go out in the order status, odometry, header, segment,
  trailer.

State machine (STM32_STATUS.state):

- BOOT after power-on and every reset; the motor is off and the deadman is not armed (no
  command was ever obeyed).  The first valid DRIVE_CMD with enable = 0 -> IDLE.
- IDLE: enable = 1 -> DRIVING.  DRIVING: throttle and steering (clamped to -100..100, counted
  in ``commands_clamped``) go to the source; enable = 0 -> IDLE.
- FAILSAFE: (a) deadman -- no valid DRIVE_CMD for 200 ms in IDLE, DRIVING or FAILSAFE: the
  motor is stopped, fault flag cmd_timeout is set; a valid command with enable = 0 clears it
  and returns to IDLE.  (b) estop = 1 in any valid DRIVE_CMD (any state): FAILSAFE is latched
  until enable goes 0 and then 1 (with estop = 0) -> DRIVING.  Both can hold at once.
- FAULT (4) is not produced by this emulator.

Host frames are validated like the firmware does: standard 11-bit data frames only, DLC 8,
E2E CRC, alive counter (a repeated counter is a stale frame and dropped); everything else is
dropped and counted (``rx_*`` in :meth:`Stm32Emulator.stats`).  AUX_CMD is accepted (``aux``)
and HOST_HEARTBEAT recorded (``host_heartbeat``).  Commands take effect at their time stamp.

Resets.  The contract has no reset frame, so a reset is requested (a) in code:
:meth:`Stm32Emulator.reset` now, or :meth:`Stm32Emulator.request_reset` at a time; (b) by the
fault spec (``reset@T``, ``wdreset@T``: see :mod:`firmware_protocol.faults`); (c) in a running
``carslam fake-stm32`` by the signals SIGUSR1 (reset) and SIGUSR2 (watchdog reset).  A reset
restarts the E2E counters, the tick, the scan_id, the pulse counters (``source.reset()``) and
every schedule, abandons the revolution in progress (no trailer), forgets the host's counters,
and enters BOOT; after a watchdog reset STATUS carries fault bit watchdog_reset until the next
ordinary reset.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from firmware_protocol.codec import decode_data, encode, layout
from firmware_protocol.e2e import E2EChecker, E2EVerdict, crc16_ccitt_false
from firmware_protocol.errors import ProtocolError
from firmware_protocol.faults import FaultInjector, FaultSpec, frame_name
from firmware_protocol.frames import (
    PROTOCOL_VERSION,
    AuxCmd,
    DriveCmd,
    FaultFlag,
    HostHeartbeat,
    HostState,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.source import CircleSource, LidarReading, SensorSource

__all__ = ["BusRunSummary", "EmulatedDrive", "Stm32Emulator", "emulate_drive", "run_on_bus"]

log = logging.getLogger(__name__)

ODOMETRY_PERIOD_S = 0.010
STATUS_PERIOD_S = 0.100
DEADMAN_S = 0.200
PERIOD_10US_5_5HZ = 18182
HOST_IDS = (DriveCmd.FRAME_ID, AuxCmd.FRAME_ID, HostHeartbeat.FRAME_ID)

# event kinds, in the order they happen at the same instant
_RESET, _COMMAND, _DEADMAN, _STATUS, _ODOMETRY, _HEADER, _SEGMENT, _TRAILER = range(8)
_EPS = 1e-9


@dataclass
class _Revolution:
    index: int  #: revolution number since boot
    start_s: float
    scan_id: int
    reading: LidarReading | None
    next_segment: int = 0


class Stm32Emulator:
    """The firmware, time-stepped (see the module docstring)."""

    def __init__(
        self,
        source: SensorSource,
        *,
        faults: FaultInjector | None = None,
        n_bins: int = 360,
        period_10us: int = PERIOD_10US_5_5HZ,
        t0: float = 0.0,
        lidar: bool = True,
        deadman_s: float = DEADMAN_S,
    ) -> None:
        if not 3 <= n_bins <= 765:
            raise ValueError(f"n_bins must be 3..765 (255 segments of 3), got {n_bins}")
        if not 1 <= period_10us <= 0xFFFF:
            raise ValueError(f"period_10us must be 1..65535, got {period_10us}")
        self.source = source
        self.faults = faults
        self.n_bins = n_bins
        self.n_segments = -(-n_bins // 3)
        self.period_10us = period_10us
        self.period_s = period_10us * 1e-5
        self.t0 = t0
        self.lidar = lidar
        self.deadman_s = deadman_s
        self._t = 0.0
        self._started = False
        self.frames_sent: Counter[str] = Counter()
        self.rx: Counter[str] = Counter()
        self.rx_valid: Counter[str] = Counter()
        self.commands_clamped = 0
        self.deadman_trips = 0
        self.estops = 0
        self.resets = 0
        self.watchdog_resets = 0
        self._checker = E2EChecker(
            {fid: layout(fid).counter_shift for fid in HOST_IDS},  # type: ignore[misc]
            {fid: c for fid in HOST_IDS if (c := layout(fid).cycle_s)},
        )
        self._pending: deque[tuple[float, DriveCmd | AuxCmd | HostHeartbeat]] = deque()
        self._resets: list[tuple[float, bool]] = sorted(faults.reset_times()) if faults else []
        self.aux: AuxCmd | None = None
        self.host_heartbeat: HostHeartbeat | None = None
        self.watchdog_flag = False
        #: called as ``on_odometry(t_s)`` each time ODOMETRY is sampled (before any fault):
        #: the hook for ground truth at 100 Hz on the emulator's clock
        self.on_odometry: Callable[[float], None] | None = None
        self._boot(0.0)

    # -- state --------------------------------------------------------------------------------
    def _boot(self, t_s: float) -> None:
        self.boot_s = t_s
        self.state = Stm32State.BOOT
        self._counters: dict[int, int] = {}
        self._n_odometry = 0
        self._n_status = 0
        self._n_revolutions = 0
        self._rev: _Revolution | None = None
        self._last_cmd_s: float | None = None
        self._timed_out = False
        self._estop_latched = False
        self._estop_release_armed = False
        self.applied: tuple[int, int, bool] = (0, 0, False)

    @property
    def t_s(self) -> float:
        """Emulator time reached by :meth:`advance`."""
        return self._t

    @property
    def tick_ms(self) -> int:
        return self._tick(self._t)

    def _tick(self, t_s: float) -> int:
        return math.floor((t_s - self.boot_s) * 1000.0 + 1e-6) % 2048

    def fault_flags(self) -> int:
        flags = int(self.source.status().fault_flags) & 0xFFFF
        if self._timed_out:
            flags |= FaultFlag.CMD_TIMEOUT
        if self.watchdog_flag:
            flags |= FaultFlag.WATCHDOG_RESET
        return flags

    # -- host frames --------------------------------------------------------------------------
    def handle(self, msg: can.Message, t_s: float | None = None) -> bool:
        """Take one frame from the bus (time ``t_s``, default ``msg.timestamp - t0``).

        Returns True if it was a valid host frame.  A command stamped at or before the time
        already reached takes effect now; a later one when :meth:`advance` gets there.
        """
        t = (msg.timestamp - self.t0) if t_s is None else t_s
        if msg.is_error_frame:
            self.rx["error_frames"] += 1
            return False
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            self.rx["ignored"] += 1
            return False
        cid = msg.arbitration_id
        if cid not in HOST_IDS:
            self.rx["unknown_ids" if frame_name(cid).startswith("0x") else "foreign"] += 1
            return False
        verdict = self._checker.check(cid, bytes(msg.data), t)
        if verdict is not E2EVerdict.OK:
            self.rx[verdict.name.lower()] += 1
            return False
        try:
            frame = decode_data(cid, msg.data)
        except ProtocolError as exc:
            self.rx["malformed"] += 1
            log.debug("dropped host frame: %s", exc)
            return False
        assert isinstance(frame, DriveCmd | AuxCmd | HostHeartbeat)
        self.rx_valid[frame.NAME] += 1
        if t <= self._t:
            self._take(frame, self._t)
        else:
            self._pending.append((t, frame))
        return True

    def _take(self, frame: DriveCmd | AuxCmd | HostHeartbeat, t_s: float) -> None:
        if isinstance(frame, AuxCmd):
            self.aux = frame
        elif isinstance(frame, HostHeartbeat):
            self.host_heartbeat = frame
        else:
            self._command(frame, t_s)

    def _command(self, cmd: DriveCmd, t_s: float) -> None:
        self._last_cmd_s = t_s
        throttle = max(-100, min(100, int(cmd.throttle)))
        steering = max(-100, min(100, int(cmd.steering)))
        if (throttle, steering) != (cmd.throttle, cmd.steering):
            self.commands_clamped += 1
        enable = bool(cmd.enable)
        if cmd.estop:
            if not self._estop_latched:
                self.estops += 1
            self._estop_latched, self._estop_release_armed = True, False
            self.state = Stm32State.FAILSAFE
        elif self._timed_out:
            if not enable:
                self._timed_out = False
                if self._estop_latched:
                    self._estop_release_armed = True
                else:
                    self.state = Stm32State.IDLE
        elif self._estop_latched:
            if not enable:
                self._estop_release_armed = True
            elif self._estop_release_armed:
                self._estop_latched = self._estop_release_armed = False
                self.state = Stm32State.DRIVING
        elif self.state == Stm32State.BOOT:
            if not enable:
                self.state = Stm32State.IDLE
        else:
            self.state = Stm32State.DRIVING if enable else Stm32State.IDLE
        if self.state == Stm32State.DRIVING:
            self._apply(throttle, steering, True, t_s)
        else:
            self._apply(0, 0, False, t_s)

    def _apply(self, throttle: int, steering: int, enabled: bool, t_s: float) -> None:
        command = (throttle, steering, enabled)
        if command != self.applied:
            self.applied = command
            self.source.step(t_s)
            self.source.apply_command(throttle, steering, enabled)

    def _deadman_due(self) -> float:
        if self._last_cmd_s is None or self._timed_out or self.state == Stm32State.BOOT:
            return math.inf
        return self._last_cmd_s + self.deadman_s

    def _trip_deadman(self, t_s: float) -> None:
        self.deadman_trips += 1
        self._timed_out = True
        self.state = Stm32State.FAILSAFE
        self._apply(0, 0, False, t_s)

    # -- resets -------------------------------------------------------------------------------
    def request_reset(self, t_s: float, watchdog: bool = False) -> None:
        """Reset the STM32 when emulator time reaches ``t_s``."""
        self._resets.append((max(t_s, self._t), watchdog))
        self._resets.sort()

    def reset(self, watchdog: bool = False) -> None:
        """Reset the STM32 now (at the time :meth:`advance` has reached)."""
        self._do_reset(self._t, watchdog)

    def _do_reset(self, t_s: float, watchdog: bool) -> None:
        self.resets += 1
        if watchdog:
            self.watchdog_resets += 1
        self.watchdog_flag = watchdog
        self.source.step(t_s)
        self.source.reset()
        self._boot(t_s)
        self.source.apply_command(0, 0, False)
        self._checker.resync()
        self._pending = deque(p for p in self._pending if p[0] >= t_s)
        if self.faults is not None:
            self.faults.note_reset(watchdog)

    # -- the schedule -------------------------------------------------------------------------
    def _next_event(self) -> tuple[float, int]:
        candidates = [
            (self._resets[0][0] if self._resets else math.inf, _RESET),
            (self._pending[0][0] if self._pending else math.inf, _COMMAND),
            (self._deadman_due(), _DEADMAN),
            (self.boot_s + self._n_status * STATUS_PERIOD_S, _STATUS),
            (self.boot_s + self._n_odometry * ODOMETRY_PERIOD_S, _ODOMETRY),
        ]
        if self.lidar:
            rev = self._rev
            if rev is None:
                start = self.boot_s + self._n_revolutions * self.period_s
                candidates.append((start, _HEADER))
            elif rev.next_segment < self.n_segments:
                candidates.append((self._segment_time(rev, rev.next_segment), _SEGMENT))
            else:
                candidates.append((self._segment_time(rev, self.n_segments - 1), _TRAILER))
        return min(candidates)

    def _segment_time(self, rev: _Revolution, i: int) -> float:
        last_bin = min(3 * i + 2, self.n_bins - 1)
        return rev.start_s + last_bin * self.period_s / self.n_bins

    def next_due_s(self) -> float:
        """Emulator time of the next scheduled event (frame, command, deadman or reset)."""
        return self._next_event()[0]

    def advance(self, t_s: float) -> list[can.Message]:
        """Run the firmware up to emulator time ``t_s``; every frame due, in order."""
        if t_s < self._t - _EPS:
            raise ValueError(f"advance({t_s}) goes back in time (emulator is at {self._t})")
        out: list[can.Message] = []
        while True:
            due, kind = self._next_event()
            if due > t_s + _EPS:
                break
            due = max(due, self._t)
            self._t = due
            if kind == _RESET:
                _at, watchdog = self._resets.pop(0)
                self._do_reset(due, watchdog)
            elif kind == _COMMAND:
                _at, frame = self._pending.popleft()
                self._take(frame, due)
            elif kind == _DEADMAN:
                self._trip_deadman(due)
            else:
                self.source.step(due)
                frame_out = self._produce(kind, due)
                if frame_out is not None:
                    self._emit(frame_out, due, out)
        self._t = max(self._t, t_s)
        return out

    def _next_counter(self, frame_id: int) -> int:
        c = self._counters.get(frame_id, 0)
        self._counters[frame_id] = (c + 1) & 0xF
        return c

    def _produce(self, kind: int, t_s: float) -> Any:
        if kind == _SEGMENT:  # the hot path: 85 % of the frames
            rev = self._rev
            assert rev is not None and rev.reading is not None
            i = rev.next_segment
            rev.next_segment += 1
            r = _ranges(rev.reading, 3 * i, self.n_bins)
            return LidarSegment(
                scan_id=rev.scan_id, segment=i, range_0=r[0], range_1=r[1], range_2=r[2]
            )
        if kind == _STATUS:
            self._n_status += 1
            st = self.source.status()
            return Stm32Status(
                state=int(self.state),
                fault_flags=self.fault_flags(),
                battery_mv=max(0, min(0xFFFF, int(st.battery_mv))),
                imu_temp=max(-128, min(127, int(st.imu_temp_degc))),
                counter=self._next_counter(Stm32Status.FRAME_ID),
                protocol_version=PROTOCOL_VERSION,
            )
        if kind == _ODOMETRY:
            self._n_odometry += 1
            od = self.source.odometry()
            if self.on_odometry is not None:
                self.on_odometry(t_s)
            return Odometry(
                gyro_z=max(-32768, min(32767, int(od.gyro_z_lsb))),
                wheel_speed=max(0, min(255, int(od.wheel_speed_cm_s))),
                pulses_left=int(od.pulses_left) % 256,
                pulses_right=int(od.pulses_right) % 256,
                tick_ms=self._tick(t_s),
                reverse=int(bool(od.reverse)),
                counter=self._next_counter(Odometry.FRAME_ID),
            )
        if kind == _HEADER:
            index = self._n_revolutions
            self._n_revolutions += 1
            reading = self.source.lidar_revolution(t_s, self.n_bins)
            ranges = getattr(reading, "ranges_mm", None)
            if not isinstance(ranges, np.ndarray) or ranges.shape != (self.n_bins,):
                raise ValueError(
                    f"{type(self.source).__name__}.lidar_revolution returned ranges of shape "
                    f"{getattr(ranges, 'shape', None)}, expected ({self.n_bins},)"
                )
            self._rev = _Revolution(index, t_s, index % 256, reading)
            return LidarScanHeader(
                scan_id=index % 256,
                n_bins=self.n_bins,
                period=self.period_10us,
                tick_ms=self._tick(t_s),
                counter=self._next_counter(LidarScanHeader.FRAME_ID),
            )
        rev = self._rev
        assert rev is not None and rev.reading is not None
        # trailer
        self._rev = None
        ranges = np.asarray(rev.reading.ranges_mm, dtype="<u2")
        return LidarScanTrailer(
            scan_id=rev.scan_id,
            segments_sent=self.n_segments,
            checksum=crc16_ccitt_false(ranges.tobytes()),
            invalid_samples=max(0, min(0xFFFF, int(rev.reading.invalid_samples))),
            counter=self._next_counter(LidarScanTrailer.FRAME_ID),
        )

    def _emit(self, frame: Any, t_s: float, out: list[can.Message]) -> None:
        msg = encode(frame, timestamp=self.t0 + t_s)
        msg.is_rx = False
        if self.faults is None:
            out.append(msg)
            self.frames_sent[frame.NAME] += 1
            return
        for m in self.faults.process(t_s, msg):
            out.append(m)
            self.frames_sent[frame_name(m.arbitration_id, unknown="UNKNOWN_ID")] += 1

    def flush(self) -> list[can.Message]:
        """Frames the fault injector still holds back (call once at the end of a run)."""
        if self.faults is None:
            return []
        held = self.faults.flush()
        for m in held:
            self.frames_sent[frame_name(m.arbitration_id, unknown="UNKNOWN_ID")] += 1
        return held

    # -- report -------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """What the emulator sent and received (JSON-serialisable)."""
        return {
            "t_s": round(self._t, 6),
            "state": Stm32State(self.state).name,
            "applied_command": {
                "throttle_pct": self.applied[0],
                "steering_pct": self.applied[1],
                "enabled": self.applied[2],
            },
            "frames_sent": dict(sorted(self.frames_sent.items())),
            "frames_sent_total": sum(self.frames_sent.values()),
            "rx_valid": dict(sorted(self.rx_valid.items())),
            "rx_dropped": dict(sorted(self.rx.items())),
            "commands_clamped": self.commands_clamped,
            "deadman_trips": self.deadman_trips,
            "estops": self.estops,
            "resets": self.resets,
            "watchdog_resets": self.watchdog_resets,
        }


def _ranges(reading: LidarReading, first: int, n_bins: int) -> tuple[int, int, int]:
    vals = reading.ranges_mm[first : min(first + 3, n_bins)].tolist()
    while len(vals) < 3:
        vals.append(0)
    return int(vals[0]), int(vals[1]), int(vals[2])


# ---------------------------------------------------------------------------------------------
# a whole drive offline: the fake STM32 and a host

#: message timestamps of an emulated drive start here (a plausible wall-clock time)
DRIVE_T0 = 1_700_000_000.0
DRIVE_CMD_PERIOD_S = 0.02  #: 50 Hz, as the daemon sends it
HEARTBEAT_PERIOD_S = 0.1  #: 10 Hz
AUX_PERIOD_S = 0.5  #: 2 Hz


class EmulatedDrive:
    """The car's bus traffic, both directions, as fast as it can be computed.

    The STM32 side is :class:`Stm32Emulator` on a :class:`~firmware_protocol.source.
    CircleSource` (``seed``: its sensor noise and the fault injector's draws); the host side
    is a plain daemon: DRIVE_CMD at 50 Hz (enable = 0 until the STM32 has left BOOT or
    FAILSAFE -- what the firmware needs to accept driving -- then throttle 20 %, steering
    30 %), HOST_HEARTBEAT at 10 Hz and AUX_CMD at 2 Hz; every host frame is also handed to
    the emulator, which obeys it.  About 840 frames/s, the contract's mix.

    ``messages(t_end_s)`` returns every frame up to emulator time ``t_end_s`` (seconds since
    the start; timestamps ``t0 + t``) in bus order: call it repeatedly to continue the drive.
    ``reset(t_s)`` resets the STM32 at ``t_s`` (now or later; the host side goes on).
    ``faults`` (a :class:`~firmware_protocol.faults.FaultSpec`, its text, or an injector)
    act on the STM32's frames, exactly as in ``carslam fake-stm32 --faults``.
    """

    def __init__(
        self,
        seed: int = 0,
        *,
        faults: FaultInjector | FaultSpec | str | None = None,
        t0: float = DRIVE_T0,
        n_bins: int = 360,
        source: SensorSource | None = None,
    ) -> None:
        if faults is not None and not isinstance(faults, FaultInjector):
            faults = FaultInjector(faults, seed=seed)
        self.faults = faults
        self.source = source if source is not None else CircleSource(seed=seed)
        self.emulator = Stm32Emulator(self.source, faults=faults, n_bins=n_bins, t0=t0)
        self.t0 = t0
        self._next_s = {"drive": 0.0, "heartbeat": 0.0, "aux": 0.0}
        self._counters = {DriveCmd.FRAME_ID: 0, HostHeartbeat.FRAME_ID: 0, AuxCmd.FRAME_ID: 0}

    @property
    def t_s(self) -> float:
        return self.emulator.t_s

    def reset(self, t_s: float | None = None, watchdog: bool = False) -> None:
        """Reset the STM32 at ``t_s`` (default: now, the time :meth:`messages` reached)."""
        if t_s is None or abs(t_s - self.emulator.t_s) <= _EPS:
            self.emulator.reset(watchdog)
        elif t_s > self.emulator.t_s:
            self.emulator.request_reset(t_s, watchdog)
        else:
            raise ValueError(f"reset at {t_s} s: the drive is already at {self.emulator.t_s} s")

    def _host_frame(self, kind: str) -> DriveCmd | HostHeartbeat | AuxCmd:
        if kind == "drive":
            driving = self.emulator.state in (Stm32State.IDLE, Stm32State.DRIVING)
            frame: DriveCmd | HostHeartbeat | AuxCmd = DriveCmd(
                throttle=20 if driving else 0,
                steering=30 if driving else 0,
                enable=int(driving),
                counter=self._counters[DriveCmd.FRAME_ID],
            )
        elif kind == "heartbeat":
            frame = HostHeartbeat(
                host_state=HostState.RUNNING,
                cpu_load=350,
                particles=30,
                counter=self._counters[HostHeartbeat.FRAME_ID],
            )
        else:
            frame = AuxCmd(headlights=1, counter=self._counters[AuxCmd.FRAME_ID])
        self._counters[frame.FRAME_ID] = (self._counters[frame.FRAME_ID] + 1) % 16
        return frame

    def messages(self, t_end_s: float) -> list[can.Message]:
        """Every frame from where the drive is up to ``t_end_s``, in bus order."""
        out: list[can.Message] = []
        periods = {"drive": DRIVE_CMD_PERIOD_S, "heartbeat": HEARTBEAT_PERIOD_S}
        periods["aux"] = AUX_PERIOD_S
        while True:
            kind = min(self._next_s, key=self._next_s.__getitem__)
            t = self._next_s[kind]
            if t > t_end_s + _EPS:
                break
            out += self.emulator.advance(t)  # the STM32's frames due before (and at) t
            msg = encode(self._host_frame(kind), timestamp=self.t0 + t)
            self.emulator.handle(msg, t)
            out.append(msg)
            self._next_s[kind] = (round(t / periods[kind]) + 1) * periods[kind]
        out += self.emulator.advance(t_end_s)
        return out

    def flush(self) -> list[can.Message]:
        """Frames the fault injector still holds back (once, at the end of the drive)."""
        return self.emulator.flush()


def emulate_drive(
    duration_s: float,
    seed: int = 0,
    faults: FaultInjector | FaultSpec | str | None = None,
) -> list[can.Message]:
    """``duration_s`` of the car's bus traffic, both directions (:class:`EmulatedDrive`)."""
    if not duration_s >= 0:
        raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
    drive = EmulatedDrive(seed, faults=faults)
    return drive.messages(duration_s) + drive.flush()


# ---------------------------------------------------------------------------------------------
# real time on a bus


@dataclass
class BusRunSummary:
    """What :func:`run_on_bus` did."""

    duration_s: float
    frames_sent: int
    send_errors: int
    frames_received: int
    max_lateness_s: float  #: worst delay of a send behind its schedule
    receive_errors: int = 0  #: bus.recv failures (the interface went down...)

    def as_dict(self) -> dict[str, Any]:
        return {
            "receive_errors": self.receive_errors,
            "duration_s": round(self.duration_s, 3),
            "frames_sent": self.frames_sent,
            "send_errors": self.send_errors,
            "frames_received": self.frames_received,
            "max_lateness_s": round(self.max_lateness_s, 4),
        }


#: a received frame's bus timestamp is its arrival time if it is at most this old (wall clock)
RX_STAMP_WINDOW_S = 1.0


def run_on_bus(
    bus: can.BusABC,
    emulator: Stm32Emulator,
    stop: threading.Event,
    *,
    duration_s: float | None = None,
    on_sent: Callable[[can.Message], None] | None = None,
    on_received: Callable[[can.Message], None] | None = None,
    on_tick: Callable[[], None] | None = None,
    send_timeout_s: float = 0.005,
    max_wait_s: float = 0.02,
    late_s: float = 0.05,
) -> BusRunSummary:
    """Run ``emulator`` in real time on ``bus`` until ``stop`` is set or ``duration_s``.

    Frames are sent when their emulator time comes due on a monotonic clock started here (so
    the schedule never drifts; a late loop sends the backlog at once).  Between sends it waits
    in ``bus.recv`` for host frames, which it hands to :meth:`Stm32Emulator.handle` stamped
    with the emulator time of their arrival: the bus's receive timestamp where that is on the
    wall clock (virtual, SocketCAN: within the last :data:`RX_STAMP_WINDOW_S`), else the time
    the loop took them.  A loop that was held up (``late_s`` or more behind) first takes the
    frames that arrived meanwhile, before it advances: the firmware's receive interrupt would
    have taken them when they came, so a stall of this process is not a host that fell silent
    (no false deadman).  Message timestamps are wall-clock
    (``emulator.t0`` is set so that ``t0 + t_s`` is ``time.time()``).  A frame the bus refuses
    (transmit buffer full: ENOBUFS on SocketCAN) is dropped after ``send_timeout_s`` and
    counted in ``send_errors``, as the firmware's full mailbox would; a failing ``recv`` is
    counted in ``receive_errors`` and the run goes on.  ``on_sent`` and
    ``on_received`` see every frame (e.g. a :class:`~firmware_protocol.recording.
    RecordingWriter`); a sent frame is re-stamped with the wall-clock time its ``send``
    returned (its scheduled time is ``emulator.t0`` + the emulator time it was due), so sent
    and received frames are on one clock and in the order they crossed the bus.
    ``on_tick()`` is called once per loop turn in this thread: the place to act on the
    emulator from outside (e.g. a reset a signal handler asked for).
    """
    clock0 = time.monotonic() - emulator.t_s
    emulator.t0 = time.time() - emulator.t_s
    sent = errors = received = receive_errors = 0
    max_late = 0.0
    end_s = math.inf if duration_s is None else emulator.t_s + duration_s

    def now_s() -> float:
        return time.monotonic() - clock0

    def arrival_s(msg: can.Message) -> float:
        now = now_s()
        stamped = msg.timestamp - emulator.t0
        return stamped if now - RX_STAMP_WINDOW_S <= stamped <= now else now

    def receive(timeout_s: float) -> bool:
        """Take what the bus has (waiting up to ``timeout_s``); False if ``recv`` failed."""
        nonlocal received, receive_errors
        try:
            msg = bus.recv(timeout=timeout_s)
            while msg is not None:
                received += 1
                if on_received is not None:
                    on_received(msg)
                emulator.handle(msg, t_s=arrival_s(msg))
                msg = bus.recv(timeout=0.0)
        except can.CanError as exc:  # e.g. the interface went down: keep the schedule
            receive_errors += 1
            log.debug("receive failed: %s", exc)
            return False
        return True

    def send_all(msgs: list[can.Message]) -> None:
        nonlocal sent, errors, max_late
        for m in msgs:
            late = now_s() - (m.timestamp - emulator.t0)
            max_late = max(max_late, late)
            try:
                bus.send(m, timeout=send_timeout_s)
            except can.CanError as exc:
                errors += 1
                log.debug("send failed: %s", exc)
                continue
            sent += 1
            # the frame's timestamp becomes the instant it went out (as a bus capture shows
            # it), on the wall clock received frames are stamped with: a recording of both
            # directions is then in time order by itself
            m.timestamp = time.time()
            if on_sent is not None:
                on_sent(m)

    while not stop.is_set():
        if on_tick is not None:
            on_tick()
        t = min(now_s(), end_s)
        if t - emulator.t_s >= late_s:  # held up: what arrived meanwhile acts first
            receive(0.0)
        send_all(emulator.advance(t))
        if t >= end_s:
            break
        wait = max(0.0, min(min(emulator.next_due_s(), end_s) - now_s(), max_wait_s))
        if not receive(wait):
            stop.wait(wait)
    send_all(emulator.flush())
    return BusRunSummary(emulator.t_s, sent, errors, received, max_late, receive_errors)
