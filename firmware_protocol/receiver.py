"""The receive pipeline: CAN messages in, typed frames and reassembled scans out.

:class:`FrameReceiver` is the one pipeline every consumer uses (demo, daemon, ``carslam
map`` on a recording, benchmarks)::

    rx = FrameReceiver(min_scan_fraction=0.5)
    for msg in bus:                       # or any python-can log reader
        for event in rx.feed(msg):
            if isinstance(event, ReassembledScan): ...
            else: event.frame, event.timestamp   # FrameEvent: Odometry, Stm32Status, ...
    events = rx.flush()                   # end of input: the open scan, if any
    rx.stats.as_dict()

For each message ``feed`` does, in order: count it (``frames``); error frames, remote
frames, extended/FD/unknown identifiers are counted and dropped; LIDAR_SEGMENT (no E2E) goes
straight into the :class:`~firmware_protocol.scan.ScanReassembler` as raw bytes (the hot
path: 80 % of the bus); every other frame passes the
:class:`~firmware_protocol.e2e.E2EChecker` (DLC, CRC, alive counter) and is decoded by the
DBC-generated codec; enum values outside their tables are ``malformed_frames``.  Lidar
header/trailer frames drive the reassembler; the others become :class:`FrameEvent`s.

STM32 resets.  After a reset the STM32 sends STATUS with state BOOT and restarts its E2E
counters (at 0), its 11-bit millisecond tick, its pulse counters and its scan_id.  The
receiver recognises the reset and restart frames by these rules:

* A reset is a STATUS with state BOOT (valid CRC) received after a STATUS with another
  state, or after a BOOT status with other content: a BOOT status whose counter restarted at
  0 after a skip, or whose counter *equals* that of the last accepted STATUS but whose
  payload differs (a real repeat is bit-identical: the previous status had counter 0 as
  well, 1 STATUS in 16).  It is counted in ``stm32_resets``.  The first STATUS ever received
  is not a reset (the receiver may start at any time).
* A frame of another STM32 identifier is a *restart frame* when its counter is 0, its content
  says "just restarted" -- ODOMETRY: ``tick_ms`` <= :data:`RESTART_TICK_MAX_MS`;
  LIDAR_SCAN_HEADER: ``scan_id`` 0 and such a tick; LIDAR_SCAN_TRAILER: ``scan_id`` 0 -- and
  it contradicts the continuation of the stream: its tick did not advance by one period per
  frame the counter says was sent since the previous one (ODOMETRY, within
  :data:`TICK_TOLERANCE_MS`; counter 0 and tick 0 recur every 10.24 s in a running stream,
  so the tick alone proves nothing), or its scan_id not by one per revolution (header,
  trailer); or it repeated the last accepted counter with another payload.  The latter is
  accepted, not dropped as a duplicate.  Pulse counters are not used: free-running 8-bit
  counters of a car that may be standing are no evidence of a restart.
* At a reset the receiver takes back the STATUS skip of the BOOT status; for each other
  STM32 identifier, if a restart frame arrived since the previous STATUS (a firmware that
  sends frames before its BOOT status) the skip it ended is taken back, otherwise its
  counter is forgotten (the fake STM32 and the firmware send the BOOT status first, so the
  next frame restarts at 0 without being a skip or a repeat).  Skips of frames lost before
  the reset stay counted; skips still open at the reset are not seen (the counters
  restarted).  The open scan is closed, unless it is a revolution 0 whose header is a
  restart frame since the previous STATUS (the restarted one).
* Restart frames alone never count a reset or change a count other than the repeat they
  turn into an accepted frame.  A reset whose BOOT status is lost shows at the next STATUS
  if that is still BOOT (until then its restarted counters looked like skips: those ended by
  restart frames are taken back); a BOOT status bit-identical to the last accepted one
  (the board reset while still in BOOT, same battery reading) or continuing its counter
  (counter 15 before) cannot be told from a repeat / the next status and is not counted.
  :class:`firmware_protocol.faults.FaultInjector` reports these (``boot_status_lost``,
  ``indistinct_resets``).

With ``reset_events=True`` the receiver also emits a :class:`Stm32ResetEvent`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import can

from firmware_protocol.codec import LAYOUTS, MessageLayout
from firmware_protocol.e2e import CounterGap, E2EChecker, E2EVerdict
from firmware_protocol.errors import DbcError
from firmware_protocol.frames import (
    PROTOCOL_VERSION,
    FaultFlag,
    Frame,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.scan import ReassembledScan, ScanReassembler
from firmware_protocol.stats import ReceiveStats

__all__ = [
    "RESTART_TICK_MAX_MS",
    "TICK_TOLERANCE_MS",
    "Event",
    "FrameEvent",
    "FrameReceiver",
    "Stm32ResetEvent",
]


@dataclass(frozen=True, slots=True)
class FrameEvent:
    """A decoded, E2E-checked frame with the receive timestamp of its message."""

    timestamp: float
    frame: Frame


@dataclass(frozen=True, slots=True)
class Stm32ResetEvent:
    """The STM32 restarted (only emitted with ``FrameReceiver(reset_events=True)``)."""

    timestamp: float
    watchdog: bool  # the BOOT status carries fault bit watchdog_reset


Event = FrameEvent | ReassembledScan | Stm32ResetEvent

_OK = E2EVerdict.OK  # module constant: enum attribute lookups cost on the hot path
_DUPLICATE = E2EVerdict.DUPLICATE
_STATUS_ID = Stm32Status.FRAME_ID
_SEGMENT_ID = LidarSegment.FRAME_ID
_HEADER_ID = LidarScanHeader.FRAME_ID
_TRAILER_ID = LidarScanTrailer.FRAME_ID
_ODOMETRY_ID = Odometry.FRAME_ID
_BOOT = int(Stm32State.BOOT)
_TICK_WRAP_MS = 2048

#: The first ODOMETRY / LIDAR_SCAN_HEADER after a reset carries a tick (ms since boot) at
#: most this large; a restart frame with a larger tick is not recognised as one.
RESTART_TICK_MAX_MS = 500
#: Tolerance of the ODOMETRY tick continuity check (firmware sampling jitter), ms.
TICK_TOLERANCE_MS = 3


def _check_segment_layout(lay: MessageLayout) -> None:
    """The raw segment path assumes bytes 0/1 = scan_id/segment, then 3 x uint16 LE."""
    want = [("scan_id", 0, 8), ("segment", 8, 8)] + [
        (f"range_{i}", 16 + 16 * i, 16) for i in (0, 1, 2)
    ]
    got = [(s.name, s.start, s.length) for s in lay.signals]
    if got != want or any(s.signed or s.scale != 1.0 for s in lay.signals):
        raise DbcError(f"LIDAR_SEGMENT layout {got} is not the byte-aligned one the receiver reads")


class FrameReceiver:
    """decode + E2E + scan reassembly + statistics for one bus (see the module doc).

    ``min_scan_fraction``: scans with fewer bins received are dropped.
    ``trailer_grace_s``: how long a trailer waits for reordered segments.
    ``lidar_frames``: also emit FrameEvents for header, segment and trailer frames.
    ``reset_events``: emit :class:`Stm32ResetEvent` when an STM32 reset is detected.
    """

    def __init__(
        self,
        min_scan_fraction: float = 0.5,
        *,
        trailer_grace_s: float = 0.05,
        stats: ReceiveStats | None = None,
        lidar_frames: bool = False,
        reset_events: bool = False,
    ) -> None:
        _check_segment_layout(LAYOUTS[_SEGMENT_ID])
        self.stats = stats if stats is not None else ReceiveStats()
        shifts = {k: v.counter_shift for k, v in LAYOUTS.items() if v.counter_shift is not None}
        cycles = {k: v.cycle_s for k, v in LAYOUTS.items() if v.cycle_s is not None}
        self.e2e = E2EChecker(shifts, cycles, self.stats)
        self.scans = ScanReassembler(
            min_scan_fraction, trailer_grace_s=trailer_grace_s, stats=self.stats
        )
        self._lidar_frames = lidar_frames
        self._reset_events = reset_events
        self._decoders = {k: v.decode_int for k, v in LAYOUTS.items() if k != _SEGMENT_ID}
        self._stm32_ids = tuple(
            k for k, v in LAYOUTS.items() if "STM32" in v.senders and v.counter_shift is not None
        )
        self._stm32_set = frozenset(self._stm32_ids)
        self._prev_state: int | None = None
        self._prev_status_t = float("-inf")
        odo_cycle_s = LAYOUTS[_ODOMETRY_ID].cycle_s
        self._odo_period_ms = round(odo_cycle_s * 1000.0) if odo_cycle_s else None
        # restart evidence (module doc, "STM32 resets"), per STM32 identifier with a counter
        self._last_data: dict[int, bytes] = {}  # payload of the last accepted frame
        self._last_frame: dict[int, Frame] = {}  # ... decoded
        self._restart_t: dict[int, float] = {}  # time of the last frame that is a restart
        self._restart_gap: dict[int, CounterGap] = {}  # the counter skip it ended, if any

    # -- input ------------------------------------------------------------------------------
    def feed(self, msg: can.Message) -> list[Event]:
        """Process one message; return the events it produced (often none)."""
        stats = self.stats
        stats.frames += 1
        t = msg.timestamp
        out: list[Event] = []
        scans = self.scans
        deadline = scans.deadline
        if deadline is not None and t >= deadline:
            closed = scans.poll(t)
            if closed is not None:
                out.append(closed)
        if msg.is_error_frame:
            stats.error_frames += 1
            stats.note(t, None, "error frame")
            return out
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_fd:
            stats.unknown_ids += 1
            stats.note(t, fid, "extended identifier" if msg.is_extended_id else "CAN FD frame")
            return out
        if msg.is_remote_frame:
            stats.remote_frames += 1
            stats.note(t, fid, "remote frame")
            return out
        data = msg.data
        if fid == _SEGMENT_ID:
            if len(data) != 8:
                stats.dlc_errors_segment += 1
                stats.note(t, fid, f"DLC {len(data)}")
                return out
            closed = scans.segment_data(data, t)
            if closed is not None:
                out.append(closed)
            if self._lidar_frames:
                out.append(FrameEvent(t, LAYOUTS[fid].decode_int(int.from_bytes(data, "little"))))
            return out
        decoder = self._decoders.get(fid)
        if decoder is None:
            stats.unknown_ids += 1
            stats.note(t, fid, "unknown identifier")
            return out
        e2e = self.e2e
        tracked = fid in self._stm32_set
        gap_before = e2e.last_gap.get(fid) if tracked else None
        verdict = e2e.check(fid, data, t)
        repeat_restart = False
        if verdict is not _OK:
            if not (verdict is _DUPLICATE and tracked and self._restarts_on_repeat(fid, data, t)):
                stats.note(t, fid, verdict.name)
                return out
            repeat_restart = True
        try:
            frame = decoder(int.from_bytes(data, "little"))
        except ValueError as exc:
            stats.malformed_frames += 1
            stats.note(t, fid, f"malformed {bytes(data).hex()}: {exc}")
            return out
        if tracked:
            gap = e2e.last_gap.get(fid)
            new_gap = gap if gap is not None and gap is not gap_before else None
            if frame.counter == 0 and fid != _STATUS_ID and not repeat_restart:  # type: ignore[union-attr]
                self._check_restart(fid, frame, new_gap, t)
            self._last_data[fid] = bytes(data)
            previous = self._last_frame.get(fid)
            self._last_frame[fid] = frame
            if fid == _STATUS_ID:
                self._status(frame, previous, new_gap, repeat_restart, t, out)  # type: ignore[arg-type]
        if fid == _HEADER_ID:
            closed = scans.header(frame, t)  # type: ignore[arg-type]
            if closed is not None:
                out.append(closed)
            if self._lidar_frames:
                out.append(FrameEvent(t, frame))
            return out
        if fid == _TRAILER_ID:
            if self._lidar_frames:
                out.append(FrameEvent(t, frame))
            closed = scans.trailer(frame, t)  # type: ignore[arg-type]
            if closed is not None:
                out.append(closed)
            return out
        out.append(FrameEvent(t, frame))
        return out

    def feed_many(self, msgs: Iterable[can.Message]) -> list[Event]:
        """Feed every message; return all events in order (and flush at the end)."""
        out: list[Event] = []
        for msg in msgs:
            out.extend(self.feed(msg))
        out.extend(self.flush())
        return out

    def flush(self, timestamp: float | None = None) -> list[Event]:
        """End of input: close the open scan (delivered if it qualifies)."""
        closed = self.scans.flush(timestamp)
        return [closed] if closed is not None else []

    # -- STM32 status and resets -------------------------------------------------------------
    def _restarts_on_repeat(self, fid: int, data: bytes | bytearray, t: float) -> bool:
        """A frame with the counter of the last accepted one: a repeat, or a restart?

        A repeat is bit-identical; a frame with another payload whose content says "just
        restarted" (:meth:`_restart_content`) is accepted as the restarted sender's first.
        """
        last = self._last_data.get(fid)
        if last is None or last == data:
            return False
        try:
            frame = self._decoders[fid](int.from_bytes(data, "little"))
        except ValueError:
            return False  # counted as a duplicate: the decoder would reject it anyway
        if not self._restart_content(fid, frame):
            return False
        self.e2e.accept_repeat(fid, t)
        if fid != _STATUS_ID:
            self._restart_t[fid] = t
            self._restart_gap.pop(fid, None)
        return True

    @staticmethod
    def _restart_content(fid: int, frame: Frame) -> bool:
        """Whether ``frame`` looks like the first of its identifier after a reset."""
        if fid == _STATUS_ID:
            return frame.state == _BOOT  # type: ignore[union-attr]
        if frame.counter != 0:  # type: ignore[union-attr]
            return False
        if fid == _ODOMETRY_ID:
            return frame.tick_ms <= RESTART_TICK_MAX_MS  # type: ignore[union-attr]
        if fid == _HEADER_ID:
            return frame.scan_id == 0 and frame.tick_ms <= RESTART_TICK_MAX_MS  # type: ignore[union-attr]
        if fid == _TRAILER_ID:
            return frame.scan_id == 0  # type: ignore[union-attr]
        return False

    def _check_restart(self, fid: int, frame: Frame, gap: CounterGap | None, t: float) -> None:
        """Record ``frame`` (counter 0, accepted; ``gap`` the counter skip it ended, if any)
        as a restart if its content restarted and contradicts the continuation its counter
        implies: tick / scan_id not advanced by the frames sent since the previous one."""
        if not self._restart_content(fid, frame):
            return
        prev = self._last_frame.get(fid)
        if prev is None:
            return
        steps = 1 if gap is None else gap.values_missing + 1
        if fid == _ODOMETRY_ID:
            if self._odo_period_ms is None:
                return
            want = (prev.tick_ms + steps * self._odo_period_ms) % _TICK_WRAP_MS  # type: ignore[union-attr]
            off = (frame.tick_ms - want) % _TICK_WRAP_MS  # type: ignore[union-attr]
            if min(off, _TICK_WRAP_MS - off) <= TICK_TOLERANCE_MS:
                return  # the tick continues: a real skip that happens to end at counter 0
        elif (frame.scan_id - prev.scan_id) % 256 == steps % 256:  # type: ignore[union-attr]
            return  # scan_id continues
        self._restart_t[fid] = t
        if gap is None:
            self._restart_gap.pop(fid, None)
        else:
            self._restart_gap[fid] = gap

    def _status(
        self,
        frame: Stm32Status,
        previous: Frame | None,
        new_gap: CounterGap | None,
        repeat_restart: bool,
        t: float,
        out: list[Event],
    ) -> None:
        stats = self.stats
        if frame.protocol_version != PROTOCOL_VERSION:
            stats.protocol_version_mismatches += 1
            stats.note(t, _STATUS_ID, f"protocol_version {frame.protocol_version}")
        state = frame.state
        prev = self._prev_state
        if state == Stm32State.BOOT and prev is not None:
            # the counter restarted: a skip ended by counter 0, or counter 0 "repeated" with
            # another payload (the previous status had counter 0 too)
            restarted = repeat_restart or (new_gap is not None and frame.counter == 0)
            if prev != Stm32State.BOOT or restarted:
                self._on_reset(frame, t, out)
        self._prev_state = state
        self._prev_status_t = t

    def _on_reset(self, frame: Stm32Status, t: float, out: list[Event]) -> None:
        stats = self.stats
        stats.stm32_resets += 1
        stats.note(t, _STATUS_ID, "STM32 reset (BOOT)")
        since = self._prev_status_t
        e2e = self.e2e
        e2e.retract_last_gap(_STATUS_ID, since=t)
        for fid in self._stm32_ids:
            if fid == _STATUS_ID:
                continue
            # A frame of this id since the previous STATUS that is recognisably a restart was
            # sent after the reset, before the BOOT status: the skip it ended is no loss and
            # its counter is already the restarted one.  Otherwise no frame of this id came
            # after the reset yet: forget its counter so the restart is not a skip.
            gap = self._restart_gap.pop(fid, None)
            if self._restart_t.get(fid, float("-inf")) >= since:
                if gap is not None and gap.timestamp >= since:
                    e2e.retract(fid, gap)
            else:
                e2e.resync([fid])
                self._last_data.pop(fid, None)
                self._last_frame.pop(fid, None)
        # a revolution 0 whose header is a restart since the previous STATUS: the restarted one
        open_scan = self.scans.open_scan
        keep = (
            open_scan is not None
            and open_scan[0] == 0
            and open_scan[1] >= since
            and self._restart_t.get(_HEADER_ID) == open_scan[1]
        )
        closed = self.scans.reset(t, keep_open=keep)
        if closed is not None:
            out.append(closed)
        if self._reset_events:
            out.append(Stm32ResetEvent(t, bool(frame.fault_flags & FaultFlag.WATCHDOG_RESET)))
