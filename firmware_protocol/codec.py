"""Encode and decode carslam CAN frames; the DBC is the single source of truth.

``dbc/carslam.dbc`` (installed as ``firmware_protocol/carslam.dbc``) is loaded once with
cantools.  From each loaded message this module *generates* a specialised Python decoder and
encoder at import time: the 8 data bytes become one integer (``int.from_bytes(data,
"little")``) and every signal is a shift and a mask taken from the DBC's start bit and
length (sign extension by ``(x ^ m) - m`` for signed signals).  This is the same idea as
cantools' own codec, compiled per message, without its generic per-signal loop; encoding is
about ten times faster than ``Database.encode_message`` and decoding into a typed frame
costs less than cantools' decode into a dict, which matters at ~840 frames/s on a small ARM
core.  The tests check the
generated codec against ``cantools`` on random frames, and check the DBC against the
contract's tables, so there is exactly one description of the bits.

Public API:

``decode(msg, *, check_crc=False) -> Frame``
    a :mod:`can.Message` to a typed frame (:mod:`firmware_protocol.frames`).  Raises
    :class:`UnknownFrameError` for identifiers the contract does not define (and extended
    identifiers and CAN FD frames, even with 8 data bytes: the contract is classic CAN),
    :class:`MalformedFrameError` for a DLC other than 8, error/remote frames
    and enum values outside their tables; with ``check_crc`` an :class:`E2EError` for a
    wrong E2E CRC.  Does not track counters (that is :class:`~firmware_protocol.e2e.E2EChecker`).
``decode_data(frame_id, data) -> Frame``
    the same for raw bytes.
``encode(frame, timestamp=0.0, *, strict=True) -> can.Message``
    a frame to an 8-byte standard-identifier message with the E2E CRC filled in.  Every
    field must be an integer in range: with ``strict`` the DBC's [min|max] (e.g. throttle
    -100..100), otherwise only what the signal's bits can carry (to test the firmware's
    clamping).  Violations raise :class:`EncodeRangeError` naming the frame and field.
``encode_data(frame, *, strict=True) -> bytes``
    the 8 data bytes only.
``layout(frame_id) -> MessageLayout`` / ``LAYOUTS``
    the compiled description of each message (signals, counter bit, cycle time).
``database()``
    the loaded :class:`cantools.database.Database`.
"""

from __future__ import annotations

import operator
import types
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

import can
import cantools

from firmware_protocol.e2e import e2e_crc
from firmware_protocol.errors import (
    DbcError,
    E2EError,
    EncodeRangeError,
    MalformedFrameError,
    UnknownFrameError,
)
from firmware_protocol.frames import FRAME_CLASS_BY_ID, Frame

__all__ = [
    "DBC_PATH",
    "LAYOUTS",
    "MessageLayout",
    "SignalLayout",
    "database",
    "decode",
    "decode_data",
    "encode",
    "encode_data",
    "layout",
]


def _find_dbc() -> Path:
    here = Path(__file__).resolve().parent
    for candidate in (here / "carslam.dbc", here.parent / "dbc" / "carslam.dbc"):
        if candidate.is_file():
            return candidate
    raise DbcError(f"carslam.dbc not found next to {here} nor in {here.parent / 'dbc'}")


DBC_PATH = _find_dbc()


@lru_cache(maxsize=1)
def database() -> Any:
    """The DBC loaded with cantools (once)."""
    try:
        return cantools.database.load_file(str(DBC_PATH), strict=True)
    except Exception as exc:  # cantools raises several parse error types
        raise DbcError(f"{DBC_PATH}: cannot load: {exc}") from exc


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """One signal as the codec uses it (raw integer limits already converted)."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    unit: str
    raw_min: int  # from the DBC [min|max], intersected with what the bits can carry
    raw_max: int
    bits_min: int  # what the bits can carry
    bits_max: int

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


@dataclass(frozen=True, slots=True)
class MessageLayout:
    """One message: its frame class, signals (without crc), E2E details and compiled codec."""

    frame_id: int
    name: str
    cls: type[Frame]
    signals: tuple[SignalLayout, ...]
    counter_shift: int | None  # bit position of the E2E counter, None without E2E
    cycle_s: float | None  # DBC GenMsgCycleTime for cyclic messages
    senders: tuple[str, ...]  # DBC transmitting nodes (STM32 or HOST)
    decode_int: Callable[[int], Frame]
    encode_int: Callable[[Frame], int]  # strict ranges; includes the CRC byte
    encode_int_loose: Callable[[Frame], int]
    source: str  # the generated code, for inspection

    @property
    def e2e(self) -> bool:
        return self.counter_shift is not None


def _signal_layout(msg_name: str, sig: Any) -> SignalLayout:
    if sig.byte_order != "little_endian":
        raise DbcError(f"{DBC_PATH}: {msg_name}.{sig.name} must be little-endian (@1)")
    if sig.is_float:
        raise DbcError(f"{DBC_PATH}: {msg_name}.{sig.name} must be an integer signal")
    if sig.start + sig.length > 64:
        raise DbcError(f"{DBC_PATH}: {msg_name}.{sig.name} does not fit in 8 bytes")
    if sig.is_signed:
        bits_min, bits_max = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        bits_min, bits_max = 0, (1 << sig.length) - 1
    scale = float(sig.scale)
    offset = float(sig.offset)
    raw_min, raw_max = bits_min, bits_max
    if sig.minimum is not None:
        raw_min = max(bits_min, round((float(sig.minimum) - offset) / scale))
    if sig.maximum is not None:
        raw_max = min(bits_max, round((float(sig.maximum) - offset) / scale))
    if scale < 0:
        raw_min, raw_max = raw_max, raw_min
    return SignalLayout(
        sig.name,
        sig.start,
        sig.length,
        bool(sig.is_signed),
        scale,
        offset,
        sig.unit or "",
        raw_min,
        raw_max,
        bits_min,
        bits_max,
    )


def _extract_expr(s: SignalLayout) -> str:
    expr = f"(v >> {s.start})" if s.start else "v"
    expr = f"({expr} & 0x{s.mask:X})"
    if s.signed:
        m = 1 << (s.length - 1)
        expr = f"(({expr} ^ 0x{m:X}) - 0x{m:X})"
    return expr


def _compile(
    frame_id: int, name: str, cls: type[Frame], sigs: tuple[SignalLayout, ...], e2e: bool
) -> tuple[Callable[[int], Frame], Callable[[Frame], int], Callable[[Frame], int], str]:
    enums = getattr(cls, "ENUMS", {})
    ns: dict[str, Any] = {
        "_cls": cls,
        "_index": operator.index,
        "_crc": e2e_crc,
        "_range": _range_error,
    }
    exprs = []
    for s in sigs:
        expr = _extract_expr(s)
        if s.name in enums:
            ns[f"_enum_{s.name}"] = enums[s.name]
            expr = f"_enum_{s.name}({expr})"
        exprs.append((s.name, expr))
    slots = {n: cls.__dict__.get(n) for n, _ in exprs}
    if all(isinstance(d, types.MemberDescriptorType) for d in slots.values()):
        # A frozen dataclass' __init__ pays object.__setattr__ per field; filling the slots
        # directly is 2-3 times faster and gives an equal object (no __post_init__ exists).
        ns["_new"] = object.__new__
        lines = [f"def decode_{name}(v):", "    o = _new(_cls)"]
        for field_name, expr in exprs:
            ns[f"_set_{field_name}"] = slots[field_name].__set__  # type: ignore[union-attr]
            lines.append(f"    _set_{field_name}(o, {expr})")
        lines += ["    return o", ""]
    else:
        args = ", ".join(f"{n}={e}" for n, e in exprs)
        lines = [f"def decode_{name}(v):", f"    return _cls({args})", ""]
    for variant, limits in (("strict", "raw"), ("loose", "bits")):
        lines.append(f"def encode_{name}_{variant}(f):")
        terms = []
        for i, s in enumerate(sigs):
            lo = s.raw_min if limits == "raw" else s.bits_min
            hi = s.raw_max if limits == "raw" else s.bits_max
            lines.append(f"    x{i} = _index(f.{s.name})")
            lines.append(f"    if not {lo} <= x{i} <= {hi}:")
            lines.append(f"        raise _range({name!r}, {s.name!r}, x{i}, {lo}, {hi})")
            term = f"(x{i} & 0x{s.mask:X})" if s.signed else f"x{i}"
            terms.append(f"({term} << {s.start})" if s.start else term)
        lines.append(f"    v = {' | '.join(terms) if terms else '0'}")
        if e2e:
            lines.append(f"    v |= _crc({frame_id}, v.to_bytes(8, 'little')) << 56")
        lines.append("    return v")
        lines.append("")
    source = "\n".join(lines)
    code = compile(source, f"<carslam.dbc codec {name}>", "exec")
    exec(code, ns)
    return (
        ns[f"decode_{name}"],
        ns[f"encode_{name}_strict"],
        ns[f"encode_{name}_loose"],
        source,
    )


def _range_error(frame: str, field: str, value: int, lo: int, hi: int) -> EncodeRangeError:
    return EncodeRangeError(f"{frame}.{field} = {value} is outside {lo}..{hi} (raw units)")


def _build_layouts() -> dict[int, MessageLayout]:
    db = database()
    layouts: dict[int, MessageLayout] = {}
    by_id = {m.frame_id: m for m in db.messages}
    for frame_id, cls in FRAME_CLASS_BY_ID.items():
        msg = by_id.get(frame_id)
        where = f"{DBC_PATH}: {cls.NAME} (0x{frame_id:03X})"
        if msg is None:
            raise DbcError(f"{where}: message missing")
        if msg.name != cls.NAME or msg.is_extended_frame or msg.length != 8:
            raise DbcError(f"{where}: expected an 8-byte standard frame named {cls.NAME}")
        sigs = {s.name: _signal_layout(msg.name, s) for s in msg.signals}
        names = [f.name for f in fields(cls)]
        counter_shift = None
        if cls.E2E:
            crc = sigs.pop("crc", None)
            if crc is None or (crc.start, crc.length, crc.signed) != (56, 8, False):
                raise DbcError(f"{where}: E2E frame needs an unsigned crc signal at 56|8")
            counter = sigs.get("counter")
            if counter is None or counter.length != 4 or counter.start not in (48, 52):
                raise DbcError(f"{where}: E2E frame needs a 4-bit counter at bit 48 or 52")
            counter_shift = counter.start
        if sorted(sigs) != sorted(names):
            raise DbcError(f"{where}: signals {sorted(sigs)} != frame fields {sorted(names)}")
        ordered = tuple(sigs[n] for n in names)
        dec, enc, enc_loose, source = _compile(frame_id, msg.name, cls, ordered, cls.E2E)
        cycle = None
        if msg.cycle_time and getattr(msg, "send_type", None) in (None, "Cyclic"):
            cycle = msg.cycle_time / 1000.0
        layouts[frame_id] = MessageLayout(
            frame_id,
            msg.name,
            cls,
            ordered,
            counter_shift,
            cycle,
            tuple(msg.senders),
            dec,
            enc,
            enc_loose,
            source,
        )
    extra = set(by_id) - set(FRAME_CLASS_BY_ID)
    if extra:
        raise DbcError(f"{DBC_PATH}: messages without a frame class: {sorted(extra)}")
    return layouts


LAYOUTS: dict[int, MessageLayout] = _build_layouts()
_DECODERS: dict[int, Callable[[int], Frame]] = {k: v.decode_int for k, v in LAYOUTS.items()}
_from_bytes = int.from_bytes


def layout(frame_id: int) -> MessageLayout:
    """The compiled layout of ``frame_id``; :class:`UnknownFrameError` if not in the DBC."""
    try:
        return LAYOUTS[frame_id]
    except KeyError:
        raise UnknownFrameError(f"identifier 0x{frame_id:03X} is not in the protocol") from None


def decode_data(frame_id: int, data: bytes | bytearray, *, check_crc: bool = False) -> Frame:
    """Decode 8 data bytes of identifier ``frame_id`` (see :func:`decode`)."""
    decoder = _DECODERS.get(frame_id)
    if decoder is None:
        raise UnknownFrameError(f"identifier 0x{frame_id:03X} is not in the protocol")
    if len(data) != 8:
        name = LAYOUTS[frame_id].name
        raise MalformedFrameError(f"{name} (0x{frame_id:03X}): DLC {len(data)}, expected 8")
    if check_crc and LAYOUTS[frame_id].e2e:
        crc = e2e_crc(frame_id, data)
        if crc != data[7]:
            raise E2EError(
                f"{LAYOUTS[frame_id].name} (0x{frame_id:03X}): CRC 0x{data[7]:02X}, "
                f"expected 0x{crc:02X}"
            )
    try:
        return decoder(_from_bytes(data, "little"))
    except ValueError as exc:  # an enum value outside its table
        raise MalformedFrameError(
            f"{LAYOUTS[frame_id].name} (0x{frame_id:03X}) {bytes(data).hex()}: {exc}"
        ) from None


def decode(msg: can.Message, *, check_crc: bool = False) -> Frame:
    """Decode a python-can message into its typed frame (raw integer fields)."""
    if msg.is_error_frame:
        raise MalformedFrameError("CAN error frame")
    if msg.is_extended_id:
        raise UnknownFrameError(f"extended identifier 0x{msg.arbitration_id:08X}")
    if msg.is_fd:  # the contract is classic CAN 2.0A; an FD frame is not one of its frames
        raise UnknownFrameError(f"CAN FD frame 0x{msg.arbitration_id:03X}")
    if msg.is_remote_frame:
        raise MalformedFrameError(f"remote frame 0x{msg.arbitration_id:03X}")
    return decode_data(msg.arbitration_id, msg.data, check_crc=check_crc)


def encode_data(frame: Frame, *, strict: bool = True) -> bytes:
    """The 8 data bytes of ``frame`` (E2E CRC filled in)."""
    try:
        lay = LAYOUTS[frame.FRAME_ID]
    except (KeyError, AttributeError):
        raise EncodeRangeError(f"{frame!r} is not a protocol frame") from None
    try:
        v = lay.encode_int(frame) if strict else lay.encode_int_loose(frame)
    except TypeError as exc:
        raise EncodeRangeError(
            f"{lay.name}: every field must be an integer in raw units ({exc})"
        ) from None
    return v.to_bytes(8, "little")


def encode(frame: Frame, timestamp: float = 0.0, *, strict: bool = True) -> can.Message:
    """``frame`` as an 8-byte standard-identifier :class:`can.Message` (see module doc)."""
    data = encode_data(frame, strict=strict)
    return can.Message(
        timestamp=timestamp, arbitration_id=frame.FRAME_ID, is_extended_id=False, dlc=8, data=data
    )
