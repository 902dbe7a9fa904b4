"""Fault injection between the fake STM32 and the bus, with an exact account of what it did.

:class:`FaultInjector` sits on the emulator's output (:class:`firmware_protocol.stm32.
Stm32Emulator` passes every frame it sends through :meth:`FaultInjector.process`) and breaks
the stream the way a real bus, a marginal connector or a crashing firmware does.  Everything is
driven by one seeded :class:`numpy.random.Generator`, so a spec and a seed give the same faults
on every run, offline or in real time.

SPEC strings (``carslam fake-stm32 --faults SPEC``; items separated by commas)::

    drop=0.05,crc=0.01,dup=0.01,reorder=0.02,dlc=0.01,unknown=0.01,silence=2.0@10.0,reset@20.0

The grammar (``KIND=P[/TARGET]``, ``KIND@T[/TARGET]``, ``silence=D@T[/TARGET]``,
``reset@T`` / ``wdreset@T``), the kinds with the frames each applies to and the targets are
specified in one place, docs/fake-stm32.md "Fault SPEC"; :meth:`FaultSpec.parse` implements
it and refuses anything else naming the item.

The report
----------
:meth:`FaultInjector.report` is exact, because the daemon's reliability tests assert that the
receiver counted what was injected.  Besides the counts per kind and per frame name it keeps
the *counter gaps* the faults create on each E2E identifier: frames lost (``drop``,
``silence``) or destroyed (``crc``, ``dlc``) since the last good frame of that identifier form
a *gap* that the receiver sees as a counter skip at the next good frame.  ``expected`` turns
that into the receiver's counters (names of :class:`firmware_protocol.stats.ReceiveStats`):

- ``crc_errors``, ``dlc_errors`` (E2E frames; a short LIDAR_SEGMENT is in ``dlc_errors_segment``),
  ``duplicates`` (duplicated E2E frames), ``unknown_ids``, ``stm32_resets``;
- ``counter_values_missing`` = the frames in all gaps, ``lost_frames`` = the part of them made
  of drops/silence, not explained by CRC/DLC errors.  A gap of 16 or more frames wraps the
  4-bit counter (``ambiguous_gaps`` counts them, e.g. a long silence; their mod-16 view is
  ``counter_values_missing_mod16``): the receiver resolves those from the timestamps of
  cyclic frames, so assert them only with that in mind.
- gaps still open when a reset happens are not visible (the counters restart:
  ``gaps_hidden_by_reset``), nor are gaps at the end of the run (``gaps_open``), nor frames
  lost before the first good frame of their identifier since the start or the last reset
  (``unseen_losses``: the receiver has no counter to compare with yet).

Resets a receiver cannot see exactly, counted in the report:

- ``boot_status_lost`` -- the first STATUS after the reset was dropped, silenced or destroyed
  (or never sent: the board reset again first), so the reset shows only at the next STATUS
  and the restart of the other counters looks like loss until then;
- ``indistinct_resets`` -- the BOOT status was delivered but cannot be told from an ordinary
  STATUS: no STATUS had been delivered before at all (the first STATUS a receiver sees is no
  reset), or the last STATUS delivered was BOOT too and the new one is bit-identical to it
  in bytes 0..6 (a repeat: counter 0 again, same battery reading) or continues its counter
  (the next status).  A repeat is bit-identical, so a BOOT status with the last status's
  counter and another payload *is* recognisable (:class:`firmware_protocol.receiver.
  FrameReceiver` counts it);

With ``indistinct_resets == boot_status_lost == 0`` FrameReceiver counts every reset, and
(when ``ambiguous_gaps`` is 0 too) every gap counter, exactly.

Per revolution it also keeps what happened to its frames (``scans``: how many revolutions lost
segments, were corrupted, lost their header or trailer), for the reassembler's counts.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from firmware_protocol.errors import ProtocolError
from firmware_protocol.frames import FRAME_CLASS_BY_ID, LidarScanHeader, LidarSegment

__all__ = ["RANDOM_KINDS", "TARGETS", "FaultInjector", "FaultSpec", "FaultSpecError"]

#: random per-frame kinds in the order one uniform draw assigns them
RANDOM_KINDS = ("drop", "crc", "dlc", "dup", "reorder", "corrupt")
EXACT_KINDS = (*RANDOM_KINDS, "unknown")
RESET_KINDS = ("reset", "wdreset")

_E2E_IDS = frozenset(cid for cid, cls in FRAME_CLASS_BY_ID.items() if cls.E2E)
_LIDAR_IDS = frozenset((0x200, 0x201, 0x202))
_STATUS_ID = 0x0A0
TARGETS: dict[str, frozenset[int] | None] = {
    "all": None,
    "e2e": _E2E_IDS,
    "odometry": frozenset((0x100,)),
    "status": frozenset((0x0A0,)),
    "lidar": _LIDAR_IDS,
    "header": frozenset((0x200,)),
    "segment": frozenset((0x201,)),
    "trailer": frozenset((0x202,)),
}
#: identifiers the "unknown" fault picks from: 11-bit ids the protocol does not define
UNKNOWN_ID_RANGE = (0x300, 0x7FF)


class FaultSpecError(ProtocolError, ValueError):
    """A fault SPEC string is malformed; the message names the item."""


def frame_name(arbitration_id: int, unknown: str | None = None) -> str:
    """The protocol name of an identifier; for others ``unknown`` or ``0xNNN``."""
    cls = FRAME_CLASS_BY_ID.get(arbitration_id)
    if cls is not None:
        return cls.NAME
    return unknown if unknown is not None else f"0x{arbitration_id:03X}"


def _eligible(kind: str, arbitration_id: int) -> bool:
    if kind == "crc":
        return arbitration_id in _E2E_IDS
    if kind in ("reorder", "corrupt"):
        return arbitration_id == LidarSegment.FRAME_ID
    return True


@dataclass(frozen=True)
class _Target:
    name: str
    ids: frozenset[int] | None

    def matches(self, arbitration_id: int) -> bool:
        return self.ids is None or arbitration_id in self.ids


def _parse_target(text: str, item: str) -> _Target:
    key = text.strip().lower()
    if key in TARGETS:
        return _Target(key, TARGETS[key])
    try:
        cid = int(key, 16) if key.startswith("0x") else int(key)
    except ValueError:
        raise FaultSpecError(
            f"fault item {item!r}: unknown target {text!r} "
            f"(use one of {', '.join(TARGETS)} or an identifier like 0x100)"
        ) from None
    if not 0 <= cid <= 0x7FF:
        raise FaultSpecError(f"fault item {item!r}: identifier {text} is not an 11-bit id")
    return _Target(f"0x{cid:03X}", frozenset((cid,)))


def _number(text: str, item: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"fault item {item!r}: {what} {text!r} is not a number") from None
    if not math.isfinite(value) or value < 0:
        raise FaultSpecError(f"fault item {item!r}: {what} must be a finite number >= 0")
    return value


@dataclass(frozen=True)
class FaultSpec:
    """A parsed SPEC string (see the module docstring); ``str()`` gives it back."""

    rates: tuple[tuple[str, float, _Target], ...] = ()
    exact: tuple[tuple[str, float, _Target], ...] = ()
    silences: tuple[tuple[float, float, _Target], ...] = ()  #: (start_s, duration_s, target)
    resets: tuple[tuple[float, bool], ...] = ()  #: (t_s, by_watchdog)
    text: str = field(default="", compare=False)

    @classmethod
    def parse(cls, text: str | None) -> FaultSpec:
        rates: list[tuple[str, float, _Target]] = []
        exact: list[tuple[str, float, _Target]] = []
        silences: list[tuple[float, float, _Target]] = []
        resets: list[tuple[float, bool]] = []
        for raw in (text or "").split(","):
            item = raw.strip()
            if not item:
                continue
            body, _, target_text = item.partition("/")
            target = _parse_target(target_text, item) if target_text else _Target("all", None)
            if "=" in body:
                kind, _, value = body.partition("=")
                kind = kind.strip().lower()
                if kind == "silence":
                    dur, at, start = value.partition("@")
                    if not at:
                        raise FaultSpecError(f"fault item {item!r}: write silence=DURATION@TIME")
                    silences.append(
                        (
                            _number(start, item, "start time"),
                            _number(dur, item, "duration"),
                            target,
                        )
                    )
                    continue
                if kind not in EXACT_KINDS:
                    raise FaultSpecError(
                        f"fault item {item!r}: unknown kind {kind!r} "
                        f"(known: {', '.join((*EXACT_KINDS, 'silence', *RESET_KINDS))})"
                    )
                p = _number(value, item, "probability")
                if p > 1:
                    raise FaultSpecError(f"fault item {item!r}: probability must be <= 1")
                rates.append((kind, p, target))
            elif "@" in body:
                kind, _, at_text = body.partition("@")
                kind = kind.strip().lower()
                t_s = _number(at_text, item, "time")
                if kind in RESET_KINDS:
                    if target_text:
                        raise FaultSpecError(f"fault item {item!r}: a reset takes no target")
                    resets.append((t_s, kind == "wdreset"))
                elif kind in EXACT_KINDS:
                    exact.append((kind, t_s, target))
                else:
                    raise FaultSpecError(
                        f"fault item {item!r}: unknown kind {kind!r} "
                        f"(known: {', '.join((*EXACT_KINDS, *RESET_KINDS))})"
                    )
            else:
                raise FaultSpecError(
                    f"fault item {item!r}: write KIND=PROBABILITY, KIND@TIME, "
                    "silence=DURATION@TIME or reset@TIME"
                )
        seen: set[tuple[str, str]] = set()
        for kind, _p, target in rates:
            if (kind, target.name) in seen:
                raise FaultSpecError(f"fault kind {kind}/{target.name} is given twice")
            seen.add((kind, target.name))
        total = sum(p for kind, p, _t in rates if kind in RANDOM_KINDS)
        if total > 1.0 + 1e-12:
            raise FaultSpecError(
                f"the probabilities of {', '.join(RANDOM_KINDS)} add up to {total:g} > 1 "
                "(at most one of them is applied to a frame)"
            )
        return cls(
            rates=tuple(rates),
            exact=tuple(sorted(exact, key=lambda e: e[1])),
            silences=tuple(silences),
            resets=tuple(sorted(resets)),
            text=",".join(x.strip() for x in (text or "").split(",") if x.strip()),
        )

    def __str__(self) -> str:
        return self.text

    @property
    def empty(self) -> bool:
        return not (self.rates or self.exact or self.silences or self.resets)


@dataclass
class _Gap:
    """Frames of one E2E identifier missing since its last good frame."""

    lost: int = 0  #: dropped or silenced
    crc: int = 0
    dlc: int = 0

    @property
    def size(self) -> int:
        return self.lost + self.crc + self.dlc


@dataclass
class _ScanFate:
    header_lost: bool = False
    trailer_lost: bool = False
    segments_lost: int = 0
    corrupted: int = 0
    reordered: int = 0
    duplicated: int = 0


class FaultInjector:
    """Apply a :class:`FaultSpec` to a frame stream and account for every injected fault.

    ``process(t_s, msg)`` returns the frames to put on the bus instead of ``msg`` (none, one
    changed copy, two, or a held-back segment released); ``flush()`` returns a segment still
    held back at the end.  ``reset_times()`` lists the scheduled resets for the emulator, which
    calls :meth:`note_reset` when it performs one.
    """

    def __init__(self, spec: str | FaultSpec | None = None, seed: int = 0) -> None:
        self.spec = spec if isinstance(spec, FaultSpec) else FaultSpec.parse(spec)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._exact: list[tuple[str, float, _Target]] = list(self.spec.exact)
        self._unknown_rates = [(p, t) for k, p, t in self.spec.rates if k == "unknown"]
        self._rates = [(k, p, t) for k, p, t in self.spec.rates if k != "unknown"]
        self._held: tuple[can.Message, _ScanFate | None] | None = None
        # accounting
        self.frames_in: Counter[str] = Counter()
        self.frames_out: Counter[str] = Counter()
        self.injected: dict[str, Counter[str]] = defaultdict(Counter)
        self.resets = 0
        self.watchdog_resets = 0
        self._gaps: dict[int, _Gap] = defaultdict(_Gap)
        self._closed_gaps: list[tuple[int, _Gap]] = []
        self.gaps_hidden_by_reset = 0
        #: E2E ids with a good frame since the start / the last reset (only they can show gaps)
        self._synced: set[int] = set()
        self.unseen_losses = 0
        # resets a receiver cannot see exactly (module docstring, "ambiguous resets")
        self._awaiting_boot_status = False
        self.boot_status_lost = 0
        self.indistinct_resets = 0
        self._last_status: bytes | None = None  #: bytes 0..6 of the last STATUS delivered
        self._scan_serial = 0
        self._scan_id: int | None = None
        self._scans: dict[int, _ScanFate] = {}
        self.reorders_cancelled = 0

    # -- schedule shared with the emulator ----------------------------------------------------
    def reset_times(self) -> list[tuple[float, bool]]:
        """``[(t_s, by_watchdog), ...]`` of the resets the spec asks for, in time order."""
        return list(self.spec.resets)

    def note_reset(self, watchdog: bool = False) -> None:
        """The emulator reset the STM32: counter gaps still open can no longer be seen."""
        self.resets += 1
        if watchdog:
            self.watchdog_resets += 1
        self.gaps_hidden_by_reset += sum(1 for g in self._gaps.values() if g.size)
        if self._awaiting_boot_status:  # reset again before the last one's STATUS went out
            self.boot_status_lost += 1
        self._awaiting_boot_status = True
        self._gaps.clear()
        self._synced.clear()
        self._scan_id = None

    # -- the stream ---------------------------------------------------------------------------
    def process(self, t_s: float, msg: can.Message) -> list[can.Message]:
        """The frames to send instead of ``msg`` (sent by the emulator at time ``t_s``)."""
        cid = msg.arbitration_id
        name = frame_name(cid)
        self.frames_in[name] += 1
        fate = self._track_scan(msg)
        out: list[can.Message] = []
        # a held-back segment goes out before any lidar frame other than a segment
        if self._held is not None and cid in _LIDAR_IDS and cid != LidarSegment.FRAME_ID:
            self.reorders_cancelled += 1
            out.append(self._release())

        kind = self._choose(t_s, cid)
        if kind == "silence" or kind == "drop":
            self.injected[kind][name] += 1
            self._lost(cid, "lost", fate)
        elif kind == "crc":
            self.injected[kind][name] += 1
            data = bytearray(msg.data)
            data[7] ^= int(self._rng.integers(1, 256))
            out.append(_copy(msg, data))
            self._lost(cid, "crc", fate)
        elif kind == "dlc":
            self.injected[kind][name] += 1
            n = int(self._rng.integers(0, len(msg.data))) if len(msg.data) else 0
            out.append(_copy(msg, bytearray(msg.data[:n])))
            self._lost(cid, "dlc", fate)
        elif kind == "dup":
            self.injected[kind][name] += 1
            out += [msg, _copy(msg, bytearray(msg.data))]
            self._good(cid)
            if fate is not None:
                fate.duplicated += 1
        elif kind == "reorder":  # counted when it is released after a later segment
            self._held = (msg, fate)
        elif kind == "corrupt":
            self.injected[kind][name] += 1
            data = bytearray(msg.data)
            bit = int(self._rng.integers(16, 64))
            data[bit // 8] ^= 1 << (bit % 8)
            out.append(_copy(msg, data))
            if fate is not None:
                fate.corrupted += 1
        else:
            out.append(msg)
            self._good(cid)

        if (
            kind not in ("reorder", "drop", "silence")
            and self._held is not None
            and cid == LidarSegment.FRAME_ID
        ):
            held_fate = self._held[1]
            self.injected["reorder"][name] += 1
            if held_fate is not None:
                held_fate.reordered += 1
            out.append(self._release(msg.timestamp))
        if kind != "silence" and self._unknown_due(t_s, cid):
            self.injected["unknown"][name] += 1
            unknown_id = int(self._rng.integers(UNKNOWN_ID_RANGE[0], UNKNOWN_ID_RANGE[1] + 1))
            payload = bytes(self._rng.integers(0, 256, 8, dtype=np.uint8).tolist())
            out.append(
                can.Message(
                    timestamp=msg.timestamp,
                    arbitration_id=unknown_id,
                    is_extended_id=False,
                    data=payload,
                )
            )
        if cid == _STATUS_ID:
            delivered = kind is None or kind == "dup"
            if self._awaiting_boot_status:
                self._awaiting_boot_status = False
                if not delivered:
                    self.boot_status_lost += 1
                else:
                    self.indistinct_resets += self._indistinct(bytes(msg.data[:7]))
            if delivered:
                self._last_status = bytes(msg.data[:7])
        for m in out:
            self.frames_out[frame_name(m.arbitration_id, unknown="UNKNOWN_ID")] += 1
        return out

    def _indistinct(self, boot: bytes) -> bool:
        """Whether the delivered BOOT status ``boot`` (bytes 0..6) cannot be told from a
        repeat of the last STATUS delivered or from its successor (module docstring)."""
        last = self._last_status
        if last is None:
            return True
        if last[0] & 0xF:  # the last status was not BOOT
            return False
        last_counter, counter = last[6] & 0xF, boot[6] & 0xF
        if counter == last_counter:
            return boot == last
        return counter == (last_counter + 1) & 0xF

    def flush(self) -> list[can.Message]:
        """A held-back segment, if any (call at the end of a run)."""
        if self._held is None:
            return []
        self.reorders_cancelled += 1
        m = self._release()
        self.frames_out[frame_name(m.arbitration_id, unknown="UNKNOWN_ID")] += 1
        return [m]

    def _release(self, timestamp: float | None = None) -> can.Message:
        assert self._held is not None
        msg, _fate = self._held
        self._held = None
        if timestamp is not None:
            msg = _copy(msg, bytearray(msg.data), timestamp)
        return msg

    def _choose(self, t_s: float, cid: int) -> str | None:
        for start, dur, target in self.spec.silences:
            if start <= t_s < start + dur and target.matches(cid):
                return "silence"
        for entry in self._exact:
            kind, at_s, target = entry
            if kind == "unknown" or t_s < at_s:
                continue
            if target.matches(cid) and _eligible(kind, cid):
                if kind == "reorder" and self._held is not None:
                    continue
                self._exact.remove(entry)
                return kind
        if not self._rates:
            return None
        u = float(self._rng.random())
        edge = 0.0
        for kind, p, target in self._rates:
            if not (target.matches(cid) and _eligible(kind, cid)):
                continue
            if kind == "reorder" and self._held is not None:
                continue
            edge += p
            if u < edge:
                return kind
        return None

    def _unknown_due(self, t_s: float, cid: int) -> bool:
        for entry in self._exact:
            kind, at_s, target = entry
            if kind == "unknown" and t_s >= at_s and target.matches(cid):
                self._exact.remove(entry)
                return True
        due = False
        for p, target in self._unknown_rates:
            if target.matches(cid) and float(self._rng.random()) < p:
                due = True
        return due

    # -- accounting ---------------------------------------------------------------------------
    def _track_scan(self, msg: can.Message) -> _ScanFate | None:
        cid = msg.arbitration_id
        if cid not in _LIDAR_IDS or not msg.data:
            return None
        scan_id = msg.data[0]
        if cid == LidarScanHeader.FRAME_ID:
            self._scan_serial += 1
            self._scan_id = scan_id
            self._scans[self._scan_serial] = _ScanFate()
        if self._scan_id != scan_id:
            return None
        return self._scans[self._scan_serial]

    def _lost(self, cid: int, how: str, fate: _ScanFate | None) -> None:
        if cid in _E2E_IDS and cid not in self._synced:
            self.unseen_losses += 1  # before the first good frame: no counter to compare with
        elif cid in _E2E_IDS:
            gap = self._gaps[cid]
            setattr(gap, how, getattr(gap, how) + 1)
        if fate is not None:
            if cid == LidarScanHeader.FRAME_ID:
                fate.header_lost = True
            elif cid == LidarSegment.FRAME_ID:
                fate.segments_lost += 1
            else:
                fate.trailer_lost = True

    def _good(self, cid: int) -> None:
        if cid in _E2E_IDS:
            self._synced.add(cid)
            gap = self._gaps.get(cid)
            if gap is not None and gap.size:
                self._closed_gaps.append((cid, gap))
                del self._gaps[cid]

    def report(self) -> dict[str, Any]:
        """Exactly what was injected (see the module docstring); JSON-serialisable."""
        injected = {k: dict(sorted(v.items())) for k, v in sorted(self.injected.items())}
        totals = {k: sum(v.values()) for k, v in injected.items()}

        def count(kind: str, *, e2e: bool | None = None) -> int:
            per = self.injected.get(kind, Counter())
            return sum(n for name, n in per.items() if e2e is None or (_name_is_e2e(name) == e2e))

        missing = missing_mod16 = lost = ambiguous = 0
        gaps_by_name: dict[str, dict[str, int]] = {}
        for cid, gap in self._closed_gaps:
            g = gaps_by_name.setdefault(
                frame_name(cid), {"gaps": 0, "frames": 0, "lost": 0, "crc": 0, "dlc": 0}
            )
            g["gaps"] += 1
            g["frames"] += gap.size
            g["lost"] += gap.lost
            g["crc"] += gap.crc
            g["dlc"] += gap.dlc
            if gap.size >= 16:
                ambiguous += 1
            missing += gap.size
            missing_mod16 += gap.size % 16
            lost += gap.lost
        scans = list(self._scans.values())
        return {
            "spec": str(self.spec),
            "seed": self.seed,
            "frames_in": dict(sorted(self.frames_in.items())),
            "frames_out": dict(sorted(self.frames_out.items())),
            "injected": injected,
            "totals": totals,
            "dropped_e2e": count("drop", e2e=True),
            "dropped_segments": count("drop", e2e=False),
            "silenced_e2e": count("silence", e2e=True),
            "silenced_segments": count("silence", e2e=False),
            "resets": self.resets,
            "watchdog_resets": self.watchdog_resets,
            "boot_status_lost": self.boot_status_lost,
            "indistinct_resets": self.indistinct_resets,
            "reorders_cancelled": self.reorders_cancelled,
            "counter_gaps": gaps_by_name,
            "gaps_hidden_by_reset": self.gaps_hidden_by_reset,
            "gaps_open": sum(1 for g in self._gaps.values() if g.size),
            "unseen_losses": self.unseen_losses,
            "ambiguous_gaps": ambiguous,
            "scans": {
                "revolutions": len(scans),
                "with_lost_segments": sum(1 for s in scans if s.segments_lost),
                "segments_lost": sum(s.segments_lost for s in scans),
                "corrupted": sum(1 for s in scans if s.corrupted),
                "corrupted_intact": sum(1 for s in scans if s.corrupted and not s.segments_lost),
                "header_lost": sum(1 for s in scans if s.header_lost),
                "trailer_lost": sum(1 for s in scans if s.trailer_lost),
                "reordered": sum(1 for s in scans if s.reordered),
                "duplicated_segments": sum(s.duplicated for s in scans),
            },
            "expected": {
                "crc_errors": count("crc"),
                "dlc_errors": count("dlc", e2e=True),
                "dlc_errors_segment": count("dlc", e2e=False),
                "duplicates": count("dup", e2e=True),
                "unknown_ids": totals.get("unknown", 0),
                "stm32_resets": self.resets,
                "counter_values_missing": missing,
                "lost_frames": lost,
                "counter_values_missing_mod16": missing_mod16,
            },
        }


def _name_is_e2e(name: str) -> bool:
    return any(name == cls.NAME and cls.E2E for cls in FRAME_CLASS_BY_ID.values())


def _copy(msg: can.Message, data: bytearray, timestamp: float | None = None) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp if timestamp is None else timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        dlc=len(data),
        data=data,
        channel=msg.channel,
        is_rx=msg.is_rx,
    )
