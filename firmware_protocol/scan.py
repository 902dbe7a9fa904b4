"""Lidar scan transport: split a revolution into CAN frames and put it back together.

The contract (docs/protocol.md, 0x200..0x202): a revolution of ``n_bins`` ranges (mm, 0 = no
return) travels as one LIDAR_SCAN_HEADER (scan_id, n_bins, period in 10 us, tick of bin 0),
``ceil(n_bins / 3)`` LIDAR_SEGMENT frames (segment i carries bins 3i..3i+2; the last one is
padded with 0) and one LIDAR_SCAN_TRAILER (segments_sent, CRC-16/CCITT-FALSE over all ranges
in bin order as little-endian uint16, invalid_samples).

Sender side: :class:`ScanSegmenter` (``frames(scan_id, ranges_mm, tick_ms, period_10us,
invalid_samples) -> SegmentedScan(header, segments, trailer)``); it keeps the E2E counters
of the header and trailer identifiers.

Receiver side: :class:`ScanReassembler` applies every rule of the contract:

* segments are accepted in any order; a duplicate segment is ignored (first copy wins) and
  counted, an index beyond ``n_bins`` is counted as a bad segment;
* the trailer closes the scan.  All segments present and checksum matching -> delivered with
  ``complete=True``; all present and checksum wrong -> dropped (``checksum_mismatches``);
* segments missing -> delivered with those bins flagged in ``missing`` (their range reads 0
  but is *not* a "no return") unless fewer than ``min_fraction`` of the bins arrived: then
  dropped (``scans_sparse``).  Because segments may be reordered, a trailer that finds
  segments missing waits ``trailer_grace_s`` (frame timestamps) for late ones;
* a header for another revolution closes the open scan even without a trailer (delivered
  with ``complete=False``: there is no checksum to verify it; ``trailers_missing``);
  a segment of another scan_id does the same (the next header was lost);
* segments whose header never arrived are dropped, the revolution counted once in
  ``scans_headerless`` and ``scans_dropped`` -- unless the header turns up after all
  (reordered behind some of its segments): then those segments are replayed into it and
  the counts taken back; a scan that is never closed (lidar stopped)
  is closed by :meth:`ScanReassembler.poll` after ``2 * period + trailer_grace_s``.

Every outcome is counted in a :class:`~firmware_protocol.stats.ReceiveStats`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from firmware_protocol.e2e import crc16_ccitt_false
from firmware_protocol.frames import (
    BINS_PER_SEGMENT,
    TICK_WRAP_MS,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
)
from firmware_protocol.stats import ReceiveStats

__all__ = [
    "MAX_BINS",
    "ReassembledScan",
    "ScanReassembler",
    "ScanSegmenter",
    "SegmentedScan",
    "scan_checksum",
]

#: ``segments_sent`` is 8 bits: at most 255 segments of 3 bins.
MAX_BINS = 255 * BINS_PER_SEGMENT
_NO_DATA = bytes(2 * BINS_PER_SEGMENT)


def scan_checksum(ranges_mm: npt.ArrayLike) -> int:
    """The trailer checksum: CRC-16/CCITT-FALSE over the ranges as little-endian uint16."""
    return crc16_ccitt_false(np.ascontiguousarray(ranges_mm, dtype="<u2").tobytes())


class SegmentedScan(NamedTuple):
    """The frames of one revolution in sending order: header, segments, trailer."""

    header: LidarScanHeader
    segments: tuple[LidarSegment, ...]
    trailer: LidarScanTrailer

    def all_frames(self) -> list[LidarScanHeader | LidarSegment | LidarScanTrailer]:
        return [self.header, *self.segments, self.trailer]


class ScanSegmenter:
    """Sender side: one revolution -> header, ``ceil(n_bins / 3)`` segments, trailer.

    The segmenter owns the E2E counters of LIDAR_SCAN_HEADER and LIDAR_SCAN_TRAILER (each
    +1 mod 16 per frame); :meth:`reset` restarts them (an STM32 reset).
    """

    __slots__ = ("header_counter", "trailer_counter")

    def __init__(self) -> None:
        self.header_counter = 0
        self.trailer_counter = 0

    def reset(self) -> None:
        self.header_counter = 0
        self.trailer_counter = 0

    def frames(
        self,
        scan_id: int,
        ranges_mm: Sequence[int] | npt.NDArray[np.integer],
        tick_ms: int,
        period_10us: int,
        invalid_samples: int = 0,
    ) -> SegmentedScan:
        """The frames of one revolution.

        ``scan_id`` and ``tick_ms`` are taken modulo 256 and 2048 (the wire wraps them);
        ``ranges_mm`` must hold 1..765 integers in 0..65535; ``period_10us`` 0..65535;
        ``invalid_samples`` is clipped to 0..65535.  Raises ValueError for bad ranges.
        """
        arr = np.asarray(ranges_mm)
        if arr.ndim != 1 or not 1 <= arr.size <= MAX_BINS:
            raise ValueError(f"ranges_mm must be 1-D with 1..{MAX_BINS} bins, got {arr.shape}")
        if arr.dtype.kind not in "iu":
            raise ValueError(f"ranges_mm must be integers in mm, got dtype {arr.dtype}")
        if arr.size and (int(arr.min()) < 0 or int(arr.max()) > 0xFFFF):
            raise ValueError("ranges_mm must lie in 0..65535 mm")
        if not 0 <= period_10us <= 0xFFFF:
            raise ValueError(f"period_10us = {period_10us} is outside 0..65535")
        ranges = arr.astype("<u2")
        n_bins = int(ranges.size)
        scan_id = int(scan_id) & 0xFF
        header = LidarScanHeader(
            scan_id=scan_id,
            n_bins=n_bins,
            period=int(period_10us),
            tick_ms=int(tick_ms) % TICK_WRAP_MS,
            counter=self.header_counter,
        )
        n_seg = -(-n_bins // BINS_PER_SEGMENT)
        padded = np.zeros(n_seg * BINS_PER_SEGMENT, dtype=np.int64)
        padded[:n_bins] = ranges
        triples = padded.reshape(n_seg, BINS_PER_SEGMENT).tolist()
        segments = tuple(
            LidarSegment(scan_id=scan_id, segment=i, range_0=a, range_1=b, range_2=c)
            for i, (a, b, c) in enumerate(triples)
        )
        trailer = LidarScanTrailer(
            scan_id=scan_id,
            segments_sent=n_seg,
            checksum=crc16_ccitt_false(ranges.tobytes()),
            invalid_samples=min(max(int(invalid_samples), 0), 0xFFFF),
            counter=self.trailer_counter,
        )
        self.header_counter = (self.header_counter + 1) & 0xF
        self.trailer_counter = (self.trailer_counter + 1) & 0xF
        return SegmentedScan(header, segments, trailer)


@dataclass(frozen=True, slots=True, eq=False)
class ReassembledScan:
    """One revolution as received.  ``ranges_mm[k]`` is bin k (0 = no return) unless
    ``missing[k]``: then its segment never arrived and the range is unknown.

    ``complete`` is True only when every segment arrived and the trailer checksum matched.
    ``timestamp`` is the receive time of the header (bin 0 was measured at ``tick_ms``);
    ``closed_timestamp`` the receive time of the frame that closed the scan.  The arrays are
    read-only.
    """

    scan_id: int
    tick_ms: int
    period_10us: int
    n_bins: int
    ranges_mm: npt.NDArray[np.uint16]
    missing: npt.NDArray[np.bool_]
    complete: bool
    timestamp: float
    closed_timestamp: float
    trailer_received: bool
    checksum_ok: bool | None  # None: could not be verified (segments or trailer missing)
    invalid_samples: int | None
    segments_received: int
    segments_expected: int

    @property
    def period_s(self) -> float:
        return self.period_10us * 1e-5

    @property
    def n_missing(self) -> int:
        return int(np.count_nonzero(self.missing))

    @property
    def fraction_received(self) -> float:
        return 1.0 - self.n_missing / self.n_bins

    def angles_rad(self) -> npt.NDArray[np.float64]:
        """Bin k at k * 2 pi / n_bins, counter-clockwise from the car's forward axis."""
        return np.arange(self.n_bins, dtype=np.float64) * (2.0 * math.pi / self.n_bins)

    def bin_time_offsets_s(self) -> npt.NDArray[np.float64]:
        """When bin k was measured, relative to ``tick_ms``: k * period / n_bins."""
        return np.arange(self.n_bins, dtype=np.float64) * (self.period_s / self.n_bins)


class _OpenScan:
    __slots__ = (
        "deadline",
        "header",
        "n_seg",
        "parts",
        "received",
        "timestamp",
        "trailer",
        "trailer_wait_until",
    )

    def __init__(self, header: LidarScanHeader, timestamp: float, grace_s: float) -> None:
        self.header = header
        self.timestamp = timestamp
        self.n_seg = -(-header.n_bins // BINS_PER_SEGMENT)
        self.parts: list[bytes | None] = [None] * self.n_seg
        self.received = 0
        self.trailer: LidarScanTrailer | None = None
        self.trailer_wait_until: float | None = None
        self.deadline = timestamp + 2.0 * header.period_s + grace_s


class ScanReassembler:
    """Receiver side: header + segments (any order) + trailer -> :class:`ReassembledScan`.

    ``min_fraction``: a scan with fewer received bins than this fraction of ``n_bins`` is
    dropped.  ``trailer_grace_s``: how long (in frame timestamps) a trailer that found
    segments missing waits for late, reordered ones.  Methods return the scan they closed
    and delivered, or None.  Counts go to ``stats``.
    """

    __slots__ = (
        "_early",
        "_headerless_id",
        "_last_closed_id",
        "_open",
        "grace_s",
        "min_fraction",
        "stats",
    )

    def __init__(
        self,
        min_fraction: float = 0.5,
        *,
        trailer_grace_s: float = 0.05,
        stats: ReceiveStats | None = None,
    ) -> None:
        if not 0.0 <= min_fraction <= 1.0 or math.isnan(min_fraction):
            raise ValueError(f"min_fraction must lie in 0..1, got {min_fraction}")
        if not trailer_grace_s >= 0.0:
            raise ValueError(f"trailer_grace_s must be >= 0, got {trailer_grace_s}")
        self.min_fraction = float(min_fraction)
        self.grace_s = float(trailer_grace_s)
        self.stats = stats if stats is not None else ReceiveStats()
        self._open: _OpenScan | None = None
        self._headerless_id: int | None = None
        # segments of the headerless revolution, kept in case its header was only late
        self._early: list[tuple[bytes, float]] = []
        self._last_closed_id: int | None = None

    @property
    def deadline(self) -> float | None:
        """Frame time at which :meth:`poll` will close the open scan (None: nothing open)."""
        scan = self._open
        if scan is None:
            return None
        return scan.trailer_wait_until if scan.trailer_wait_until is not None else scan.deadline

    @property
    def open_scan(self) -> tuple[int, float] | None:
        """(scan_id, header timestamp) of the revolution being received, or None."""
        scan = self._open
        return None if scan is None else (scan.header.scan_id, scan.timestamp)

    # -- frames ---------------------------------------------------------------------------
    def header(self, header: LidarScanHeader, timestamp: float = 0.0) -> ReassembledScan | None:
        """A new revolution starts; the open one (if any) is closed and returned."""
        closed = self._close(timestamp) if self._open is not None else None
        if not 1 <= header.n_bins <= MAX_BINS:
            self.stats.malformed_frames += 1
            self.stats.note(timestamp, LidarScanHeader.FRAME_ID, f"n_bins {header.n_bins}")
            return closed
        self._open = _OpenScan(header, timestamp, self.grace_s)
        early = self._early if header.scan_id == self._headerless_id else []
        self._headerless_id = None
        self._early = []
        if early:
            # the header was only late (reordered): take back the drop, replay the segments
            stats = self.stats
            stats.scans_headerless -= 1
            stats.scans_dropped -= 1
            stats.orphan_segments -= len(early)
            for data, t in early:
                self.segment_data(data, t)
        return closed

    def segment(self, segment: LidarSegment, timestamp: float = 0.0) -> ReassembledScan | None:
        """Store one segment (typed form of :meth:`segment_data`)."""
        data = bytes(
            (
                segment.scan_id & 0xFF,
                segment.segment & 0xFF,
                segment.range_0 & 0xFF,
                segment.range_0 >> 8,
                segment.range_1 & 0xFF,
                segment.range_1 >> 8,
                segment.range_2 & 0xFF,
                segment.range_2 >> 8,
            )
        )
        return self.segment_data(data, timestamp)

    def segment_data(
        self, data: bytes | bytearray, timestamp: float = 0.0
    ) -> ReassembledScan | None:
        """Store the 8 data bytes of one LIDAR_SEGMENT (the hot path: no decoding).

        Byte 0 scan_id, byte 1 segment, bytes 2..7 the three ranges little-endian (the
        receiver checks at start-up that the DBC says exactly this).
        """
        scan = self._open
        if scan is not None and data[0] == scan.header.scan_id:
            index = data[1]
            if index >= scan.n_seg:
                self.stats.bad_segments += 1
                self.stats.note(timestamp, LidarSegment.FRAME_ID, f"segment {index} > n_bins")
                return None
            if scan.parts[index] is not None:
                self.stats.duplicate_segments += 1
                return None
            scan.parts[index] = bytes(data[2:8])
            scan.received += 1
            if scan.trailer_wait_until is not None and scan.received == scan.n_seg:
                return self._close(timestamp)
            return None
        return self._foreign_segment(data, timestamp)

    def _foreign_segment(self, data: bytes | bytearray, timestamp: float) -> ReassembledScan | None:
        scan_id = data[0]
        if scan_id == self._last_closed_id:
            self.stats.orphan_segments += 1  # late copy of an already closed revolution
            return None
        closed = None
        if self._open is not None:
            # a segment of another revolution: the open scan is over (its next header lost)
            closed = self._close(timestamp)
        self.stats.orphan_segments += 1
        if scan_id != self._headerless_id:
            self._headerless_id = scan_id
            self._early = []
            self.stats.scans_headerless += 1
            self.stats.scans_dropped += 1
            self.stats.note(timestamp, LidarSegment.FRAME_ID, f"scan {scan_id} without header")
        if len(self._early) < 256:
            self._early.append((bytes(data), timestamp))
        return closed

    def trailer(self, trailer: LidarScanTrailer, timestamp: float = 0.0) -> ReassembledScan | None:
        """The revolution ends: close it now, or wait for late segments if some are missing."""
        scan = self._open
        if scan is None or trailer.scan_id != scan.header.scan_id:
            self.stats.orphan_segments += 1
            self.stats.note(timestamp, LidarScanTrailer.FRAME_ID, f"trailer {trailer.scan_id}")
            if scan is not None:
                return self._close(timestamp)
            return None
        scan.trailer = trailer
        if scan.received == scan.n_seg or self.grace_s == 0.0:
            return self._close(timestamp)
        scan.trailer_wait_until = timestamp + self.grace_s
        return None

    def poll(self, timestamp: float) -> ReassembledScan | None:
        """Close the open scan if its wait is over at frame time ``timestamp``."""
        deadline = self.deadline
        if deadline is not None and timestamp >= deadline:
            return self._close(timestamp)
        return None

    def flush(self, timestamp: float | None = None) -> ReassembledScan | None:
        """Close the open scan now (end of input)."""
        if self._open is None:
            return None
        return self._close(self._open.timestamp if timestamp is None else timestamp)

    def reset(
        self, timestamp: float | None = None, *, keep_open: bool = False
    ) -> ReassembledScan | None:
        """The sender restarted (scan_id restarts): close the open scan and forget ids.

        ``keep_open``: the open scan already belongs to the restarted sender; keep it.
        """
        closed = None if keep_open else self.flush(timestamp)
        self._headerless_id = None
        self._early = []
        self._last_closed_id = None
        return closed

    # -- closing --------------------------------------------------------------------------
    def _close(self, timestamp: float) -> ReassembledScan | None:
        scan = self._open
        assert scan is not None
        self._open = None
        stats = self.stats
        header = scan.header
        self._last_closed_id = header.scan_id
        n_bins = header.n_bins
        trailer = scan.trailer
        if trailer is None:
            stats.trailers_missing += 1
        n_missing_seg = scan.n_seg - scan.received
        if n_missing_seg:
            stats.segments_missing += n_missing_seg
        buf = b"".join([p if p is not None else _NO_DATA for p in scan.parts])[: 2 * n_bins]
        checksum_ok: bool | None = None
        if n_missing_seg == 0 and trailer is not None:
            checksum_ok = crc16_ccitt_false(buf) == trailer.checksum
            if not checksum_ok:
                stats.checksum_mismatches += 1
                stats.scans_dropped += 1
                stats.note(timestamp, LidarScanTrailer.FRAME_ID, f"scan {header.scan_id} checksum")
                return None
        missing = np.zeros(n_bins, dtype=bool)
        if n_missing_seg:
            for i, p in enumerate(scan.parts):
                if p is None:
                    missing[i * BINS_PER_SEGMENT : (i + 1) * BINS_PER_SEGMENT] = True
            n_missing_bins = int(np.count_nonzero(missing))
            if n_bins - n_missing_bins < self.min_fraction * n_bins:
                stats.scans_sparse += 1
                stats.scans_dropped += 1
                stats.note(
                    timestamp,
                    LidarSegment.FRAME_ID,
                    f"scan {header.scan_id}: {n_bins - n_missing_bins}/{n_bins} bins",
                )
                return None
        complete = bool(checksum_ok)
        if complete:
            stats.scans_complete += 1
        else:
            stats.scans_partial += 1
        ranges = np.frombuffer(buf, dtype="<u2").astype(np.uint16)
        ranges.flags.writeable = False
        missing.flags.writeable = False
        return ReassembledScan(
            scan_id=header.scan_id,
            tick_ms=header.tick_ms,
            period_10us=header.period,
            n_bins=n_bins,
            ranges_mm=ranges,
            missing=missing,
            complete=complete,
            timestamp=scan.timestamp,
            closed_timestamp=timestamp,
            trailer_received=trailer is not None,
            checksum_ok=checksum_ok,
            invalid_samples=trailer.invalid_samples if trailer is not None else None,
            segments_received=scan.received,
            segments_expected=scan.n_seg,
        )
