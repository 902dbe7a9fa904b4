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
counters, tick, pulse counters and scan_id.  A BOOT status after a non-BOOT one (or a BOOT
status whose counter restarted at 0) is counted in ``stm32_resets``; the receiver then
forgets the counters of the other STM32 identifiers (the fake STM32 and the firmware send
the BOOT status first, so their next frames restart at 0 without being a skip) -- except
where a frame with counter 0 already caused a skip since the previous STATUS (a firmware
that sent frames before its BOOT status): that skip is taken back.  It also closes the open
scan (unless it is a revolution 0 that began since the previous STATUS: the restarted
one).  So a reset is never counted as mass loss; counter skips still open at the reset
are not counted (the counters restarted).  A reset whose BOOT status is lost looks like loss.
With ``reset_events=True`` the receiver also emits a :class:`Stm32ResetEvent`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import can

from firmware_protocol.codec import LAYOUTS, MessageLayout
from firmware_protocol.e2e import E2EChecker, E2EVerdict
from firmware_protocol.errors import DbcError
from firmware_protocol.frames import (
    PROTOCOL_VERSION,
    FaultFlag,
    Frame,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.scan import ReassembledScan, ScanReassembler
from firmware_protocol.stats import ReceiveStats

__all__ = ["Event", "FrameEvent", "FrameReceiver", "Stm32ResetEvent"]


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
_STATUS_ID = Stm32Status.FRAME_ID
_SEGMENT_ID = LidarSegment.FRAME_ID
_HEADER_ID = LidarScanHeader.FRAME_ID
_TRAILER_ID = LidarScanTrailer.FRAME_ID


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
        self._prev_state: int | None = None
        self._prev_status_t = float("-inf")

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
        verdict = self.e2e.check(fid, data, t)
        if verdict is not _OK:
            stats.note(t, fid, verdict.name)
            return out
        try:
            frame = decoder(int.from_bytes(data, "little"))
        except ValueError as exc:
            stats.malformed_frames += 1
            stats.note(t, fid, f"malformed {bytes(data).hex()}: {exc}")
            return out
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
        if fid == _STATUS_ID:
            self._status(frame, t, out)  # type: ignore[arg-type]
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
    def _status(self, frame: Stm32Status, t: float, out: list[Event]) -> None:
        stats = self.stats
        if frame.protocol_version != PROTOCOL_VERSION:
            stats.protocol_version_mismatches += 1
            stats.note(t, _STATUS_ID, f"protocol_version {frame.protocol_version}")
        state = frame.state
        prev = self._prev_state
        if state == Stm32State.BOOT and prev is not None:
            gap = self.e2e.last_gap.get(_STATUS_ID)
            restarted = gap is not None and gap.timestamp == t and frame.counter == 0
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
            # A skip since the last STATUS ended by counter 0 is the restart (frames sent
            # after the reset but before the BOOT status); otherwise no frame of this id came
            # after the reset yet: forget its counter so the restart is not a skip.
            if e2e.retract_last_gap(fid, since, counter=0) is None:
                e2e.resync([fid])
        # a revolution 0 that started since the previous STATUS is the restarted one
        open_scan = self.scans.open_scan
        keep = open_scan is not None and open_scan[0] == 0 and open_scan[1] >= since
        closed = self.scans.reset(t, keep_open=keep)
        if closed is not None:
            out.append(closed)
        if self._reset_events:
            out.append(Stm32ResetEvent(t, bool(frame.fault_flags & FaultFlag.WATCHDOG_RESET)))
