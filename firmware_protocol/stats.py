"""Receive statistics: one object that counts every kind of bad or unexpected input.

:class:`ReceiveStats` is filled by :class:`firmware_protocol.e2e.E2EChecker`,
:class:`firmware_protocol.scan.ScanReassembler` and
:class:`firmware_protocol.receiver.FrameReceiver`; the daemon reports ``as_dict()`` in its
stats.json.  Names (stable, part of the external interface):

``frames``
    every message fed to the receiver (including error frames and unknown identifiers)
``crc_errors`` / ``dlc_errors``
    E2E frames dropped for a wrong E2E CRC / a DLC other than 8 (these explain counter skips;
    a LIDAR_SEGMENT with a wrong DLC is counted in ``dlc_errors_segment``)
``duplicates``
    frames dropped because their alive counter repeated (or was a few values behind: stale)
``counter_values_missing``
    all counter values skipped by accepted frames
``lost_frames``
    the skipped values *not* explained by frames of the same identifier that were dropped
    for CRC/DLC (those were received, just unusable), nor by an STM32 reset
``unknown_ids``
    identifiers the contract does not define, extended (29-bit) identifiers, CAN FD frames
``error_frames``
    CAN error frames (candump ``20000080#...``)
``stm32_resets``
    STATUS with state BOOT after the STM32 had been running (counters restart; resynchronised)
``scans_complete`` / ``scans_partial`` / ``scans_dropped``
    revolutions delivered with every bin and a matching checksum / delivered with bins marked
    missing (or without a trailer to verify) / not delivered
``checksum_mismatches``
    revolutions with every segment whose trailer checksum did not match (also in
    ``scans_dropped``)

More counters (also in ``as_dict()``): ``dlc_errors_segment``, ``remote_frames``,
``malformed_frames`` (known id, DLC 8, CRC fine, but a value outside its contract range,
e.g. state 9),
``protocol_version_mismatches``, ``orphan_segments`` (segments/trailers of no open scan),
``duplicate_segments``, ``bad_segments`` (index beyond n_bins), ``trailers_missing``
(revolution closed by the next header), ``scans_sparse`` (dropped: fewer bins than the
configured fraction), ``scans_headerless`` (dropped: header lost, only segments seen),
``segments_missing`` (segments absent from delivered or dropped scans).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, fields

__all__ = ["STATS_KEYS", "ReceiveStats"]


@dataclass(slots=True)
class ReceiveStats:
    """Counters of everything received; ``as_dict()`` for reports, ``problems`` for detail."""

    frames: int = 0
    crc_errors: int = 0
    dlc_errors: int = 0
    duplicates: int = 0
    counter_values_missing: int = 0
    lost_frames: int = 0
    unknown_ids: int = 0
    error_frames: int = 0
    stm32_resets: int = 0
    scans_complete: int = 0
    scans_partial: int = 0
    scans_dropped: int = 0
    checksum_mismatches: int = 0
    dlc_errors_segment: int = 0
    remote_frames: int = 0
    malformed_frames: int = 0
    protocol_version_mismatches: int = 0
    orphan_segments: int = 0
    duplicate_segments: int = 0
    bad_segments: int = 0
    trailers_missing: int = 0
    scans_sparse: int = 0
    scans_headerless: int = 0
    segments_missing: int = 0
    #: The most recent problems as human-readable lines (time, identifier, what was wrong).
    problems: deque[str] = field(default_factory=lambda: deque(maxlen=64))

    def note(self, timestamp: float, frame_id: int | None, what: str) -> None:
        """Remember one problem for diagnostics (bounded: the last 64 are kept)."""
        where = f"id 0x{frame_id:03X}" if frame_id is not None else "bus"
        self.problems.append(f"t={timestamp:.6f} {where}: {what}")

    def as_dict(self) -> dict[str, int]:
        """Every counter by name (the keys of :data:`STATS_KEYS`, in that order)."""
        return {name: getattr(self, name) for name in STATS_KEYS}

    @property
    def dropped_frames(self) -> int:
        """Frames received but not used: CRC, DLC, duplicates, unknown, error, malformed."""
        return (
            self.crc_errors
            + self.dlc_errors
            + self.dlc_errors_segment
            + self.duplicates
            + self.unknown_ids
            + self.error_frames
            + self.remote_frames
            + self.malformed_frames
        )

    def merge(self, other: ReceiveStats) -> None:
        """Add ``other``'s counters to these."""
        for name in STATS_KEYS:
            setattr(self, name, getattr(self, name) + getattr(other, name))


STATS_KEYS: tuple[str, ...] = tuple(f.name for f in fields(ReceiveStats) if f.name != "problems")
