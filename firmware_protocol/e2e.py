"""End-to-end protection of the carslam CAN protocol (docs/protocol.md, "End-to-end protection").

Every frame except LIDAR_SEGMENT carries a 4-bit alive counter (+1 mod 16 per frame of that
identifier) and, in byte 7, a CRC-8/SAE-J1850 (polynomial 0x1D, init 0xFF, final XOR 0xFF,
no reflection; check value over b"123456789" = 0x4B) computed over the identifier as two
little-endian bytes followed by data bytes 0..6.  The lidar trailer carries a
CRC-16/CCITT-FALSE (polynomial 0x1021, init 0xFFFF, no reflection, no final XOR; check value
0x29B1) over all ranges of the revolution.  The CRC parameters follow the catalogue of
parametrised CRC algorithms (R. Williams, "A painless guide to CRC error detection
algorithms", 1993; G. Cook's CRC RevEng catalogue).

CRC-8 is table driven; the two identifier bytes are folded into a per-identifier start value
once.  CRC-16 uses :func:`binascii.crc_hqx`, the C implementation of exactly this polynomial
(non-reflected 0x1021, caller-chosen init, no final XOR).

:class:`E2EChecker` is the receiver side.  For each identifier it tracks the last accepted
counter and classifies each frame:

* DLC != 8 -> ``BAD_DLC`` (dropped), wrong CRC -> ``BAD_CRC`` (dropped);
* counter repeats the last accepted one -> ``DUPLICATE`` (dropped).  (A counter that jumps
  *back* is counted as a skip, not as stale: after an STM32 reset the counters restart and
  the BOOT status must get through to the receiver's reset detection.)
* counter skips values -> accepted, and the skipped values are counted in
  ``counter_values_missing``.  Skips explained by frames of the same identifier dropped for
  CRC/DLC since the last good frame are *not* lost; the rest are ``lost_frames``.
* a counter wraps every 16 frames, so for cyclic messages (DBC ``GenMsgCycleTime``) a gap
  of more than 8 cycles is resolved with the timestamps: the number of skipped values is the
  one congruent to the counter difference (mod 16) nearest to ``dt / cycle - 1``.  A sender
  that merely paused (counter +1 after a long gap) is never counted as loss.

:meth:`E2EChecker.resync` forgets the counters (after an STM32 reset); the last counter skip
of each identifier is remembered (``last_gap``) so that the receiver can take back skips that
turn out to be caused by a reset (:meth:`E2EChecker.retract` / :meth:`~E2EChecker.
retract_last_gap`), and a frame classified ``DUPLICATE`` can be accepted after all
(:meth:`E2EChecker.accept_repeat`) when the receiver sees that its payload differs from the
frame it seemed to repeat: the first frame of a restarted sender.
"""

from __future__ import annotations

import binascii
import enum
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from firmware_protocol.stats import ReceiveStats

__all__ = [
    "CRC8_POLY",
    "CRC16_POLY",
    "E2EChecker",
    "E2EVerdict",
    "crc8_sae_j1850",
    "crc16_ccitt_false",
    "e2e_crc",
]

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
CRC16_POLY = 0x1021
CRC16_INIT = 0xFFFF


def _make_crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _make_crc8_table(CRC8_POLY)


def _crc8_update(crc: int, data: bytes | bytearray | memoryview) -> int:
    table = _CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of ``data`` (poly 0x1D, init 0xFF, xorout 0xFF, not reflected)."""
    return _crc8_update(CRC8_INIT, data) ^ CRC8_XOROUT


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection, no xorout)."""
    return binascii.crc_hqx(data, CRC16_INIT)


_ID_START: dict[int, int] = {}


def _id_start(frame_id: int) -> int:
    start = _ID_START.get(frame_id)
    if start is None:
        if not 0 <= frame_id <= 0x7FF:
            raise ValueError(f"frame id 0x{frame_id:X} is not an 11-bit identifier")
        start = _crc8_update(CRC8_INIT, bytes((frame_id & 0xFF, frame_id >> 8)))
        _ID_START[frame_id] = start
    return start


def e2e_crc(frame_id: int, data7: bytes | bytearray | memoryview) -> int:
    """The E2E CRC byte of a frame: CRC-8/SAE-J1850 over the id (2 bytes LE) + data[0:7].

    ``data7`` may be the whole 8-byte payload; only its first 7 bytes are used.
    """
    table = _CRC8_TABLE
    crc = _id_start(frame_id)
    for b in data7[:7]:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOROUT


class E2EVerdict(enum.IntEnum):
    """What :meth:`E2EChecker.check` decided about one frame."""

    OK = 0
    BAD_DLC = 1
    BAD_CRC = 2
    DUPLICATE = 3


_OK = E2EVerdict.OK
_BAD_DLC = E2EVerdict.BAD_DLC
_BAD_CRC = E2EVerdict.BAD_CRC
_DUPLICATE = E2EVerdict.DUPLICATE


@dataclass(frozen=True, slots=True)
class CounterGap:
    """One counter skip: when, the counter that ended it, values skipped, frames lost."""

    timestamp: float
    counter: int
    values_missing: int
    lost: int


# Above this many cycles of silence, the counter wrap is resolved with the timestamps.
_WRAP_CHECK_CYCLES = 8.0


class E2EChecker:
    """Receiver-side E2E check: CRC, DLC, alive counter per identifier.

    ``counter_shift`` maps each E2E identifier to the bit position of its 4-bit counter (48
    or 52, from the DBC); ``cycle_s`` maps cyclic identifiers to their period in seconds
    (optional; enables resolving counter wraps over long gaps).  Counts go into
    ``stats`` (a :class:`ReceiveStats`, created when not given).
    """

    __slots__ = ("_cycle", "_last", "_pending_bad", "_shift", "last_gap", "stats")

    def __init__(
        self,
        counter_shift: Mapping[int, int],
        cycle_s: Mapping[int, float] | None = None,
        stats: ReceiveStats | None = None,
    ) -> None:
        self._shift = dict(counter_shift)
        self._cycle = {k: float(v) for k, v in (cycle_s or {}).items() if v and v > 0}
        self.stats = stats if stats is not None else ReceiveStats()
        # frame id -> (last accepted counter, its timestamp)
        self._last: dict[int, tuple[int, float]] = {}
        # frame id -> frames dropped for CRC/DLC since the last accepted one
        self._pending_bad: dict[int, int] = {}
        self.last_gap: dict[int, CounterGap] = {}
        for fid, shift in self._shift.items():
            if shift not in (48, 52):
                raise ValueError(f"counter of 0x{fid:03X} must sit at bit 48 or 52, not {shift}")
            _id_start(fid)

    @property
    def frame_ids(self) -> frozenset[int]:
        return frozenset(self._shift)

    def check(self, frame_id: int, data: bytes | bytearray, timestamp: float = 0.0) -> E2EVerdict:
        """Classify one frame of an E2E identifier and count the result in ``stats``.

        ``frame_id`` must be one of the identifiers given at construction (ValueError).
        """
        stats = self.stats
        if len(data) != 8:
            stats.dlc_errors += 1
            self._pending_bad[frame_id] = self._pending_bad.get(frame_id, 0) + 1
            return _BAD_DLC
        table = _CRC8_TABLE
        try:
            crc = _ID_START[frame_id]
            shift = self._shift[frame_id] - 48
        except KeyError:
            raise ValueError(f"0x{frame_id:03X} is not an E2E identifier of this checker") from None
        crc = table[crc ^ data[0]]
        crc = table[crc ^ data[1]]
        crc = table[crc ^ data[2]]
        crc = table[crc ^ data[3]]
        crc = table[crc ^ data[4]]
        crc = table[crc ^ data[5]]
        crc = table[crc ^ data[6]]
        if crc ^ CRC8_XOROUT != data[7]:
            stats.crc_errors += 1
            self._pending_bad[frame_id] = self._pending_bad.get(frame_id, 0) + 1
            return _BAD_CRC
        counter = (data[6] >> shift) & 0xF
        last = self._last.get(frame_id)
        self._last[frame_id] = (counter, timestamp)
        if last is None:
            self._pending_bad[frame_id] = 0
            return _OK
        delta = (counter - last[0]) & 0xF
        if delta == 1:
            self._pending_bad[frame_id] = 0
            return _OK
        return self._irregular(frame_id, counter, delta, last, timestamp)

    def _irregular(
        self, frame_id: int, counter: int, delta: int, last: tuple[int, float], timestamp: float
    ) -> E2EVerdict:
        stats = self.stats
        cycle = self._cycle.get(frame_id)
        dt = timestamp - last[1]
        cycles = dt / cycle if cycle else None
        long_gap = cycles is not None and cycles > _WRAP_CHECK_CYCLES
        if delta == 0 and not long_gap:
            stats.duplicates += 1
            self._last[frame_id] = last  # a repeat does not move the counter on
            return _DUPLICATE
        skipped = (delta - 1) & 0xF
        if long_gap and cycles is not None:
            expected = max(0.0, round(cycles) - 1.0)
            skipped += 16 * max(0, round((expected - skipped) / 16.0))
        explained = self._pending_bad.get(frame_id, 0)
        self._pending_bad[frame_id] = 0
        lost = max(0, skipped - explained)
        stats.counter_values_missing += skipped
        stats.lost_frames += lost
        self.last_gap[frame_id] = CounterGap(timestamp, counter, skipped, lost)
        return _OK

    def retract_last_gap(
        self, frame_id: int, since: float, counter: int | None = None
    ) -> CounterGap | None:
        """Take back the last counter skip of ``frame_id`` if it happened at/after ``since``
        (and, when ``counter`` is given, was ended by a frame with that counter value).

        Used when an STM32 reset explains the skip (its counters restarted at 0).  Returns
        the retracted gap, or None.
        """
        gap = self.last_gap.get(frame_id)
        if gap is None or gap.timestamp < since:
            return None
        if counter is not None and gap.counter != counter:
            return None
        del self.last_gap[frame_id]
        self.stats.counter_values_missing -= gap.values_missing
        self.stats.lost_frames -= gap.lost
        return gap

    def retract(self, frame_id: int, gap: CounterGap) -> None:
        """Take back one counter skip ``gap`` of ``frame_id`` (an STM32 reset explains it)."""
        self.stats.counter_values_missing -= gap.values_missing
        self.stats.lost_frames -= gap.lost
        if self.last_gap.get(frame_id) is gap:
            del self.last_gap[frame_id]

    def accept_repeat(self, frame_id: int, timestamp: float) -> None:
        """The frame of ``frame_id`` just classified ``DUPLICATE`` is not a repeat: accept it.

        A repeat is bit-identical to the frame it repeats; a frame with the same counter but
        another payload is a restarted sender's first frame (the caller decides).  The
        duplicate is uncounted and the counter taken as the last accepted one at
        ``timestamp``.
        """
        last = self._last.get(frame_id)
        if last is None:
            raise ValueError(f"0x{frame_id:03X}: no frame to accept")
        self.stats.duplicates -= 1
        self._last[frame_id] = (last[0], timestamp)
        self._pending_bad[frame_id] = 0

    def last_counter(self, frame_id: int) -> int | None:
        """The counter of the last accepted frame of ``frame_id`` (None: none since resync)."""
        last = self._last.get(frame_id)
        return None if last is None else last[0]

    def seen_since(self, frame_id: int, since: float) -> bool:
        """Whether a frame of ``frame_id`` was accepted at or after ``since``."""
        last = self._last.get(frame_id)
        return last is not None and last[1] >= since

    def resync(self, frame_ids: Iterable[int] | None = None) -> None:
        """Forget the counters of ``frame_ids`` (all when None): the next frame is accepted."""
        ids = list(self._shift) if frame_ids is None else list(frame_ids)
        for fid in ids:
            self._last.pop(fid, None)
            self._pending_bad.pop(fid, None)
            self.last_gap.pop(fid, None)
