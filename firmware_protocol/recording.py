"""Recorded drives: the folder format of docs/protocol.md ("Recorded data sets").

A recording is a folder::

    can.log     every frame on the bus, both directions, candump -l format
    world.json  (optional) {"dimensions": [w_m, h_m], "walls": [[x1, y1, x2, y2], ...],
                "start_pose": [x_m, y_m, yaw_rad]}
    truth.csv   (optional, simulator only) header ``t,x,y,yaw``, 100 Hz, can.log's clock
    meta.json   (optional) wheelbase_m, lidar_mount, firmware version, notes ...

``can.log`` lines are exactly what can-utils' ``candump -l`` writes (and python-can's
``CanutilsLogReader`` reads)::

    (1700000000.123456) can0 100#0102030405060708
    (1700000000.124001) can0 20000080#0000080000000000      <- an error frame

candump -l records no direction; the identifier tells it (0x080..0x09F are the host's frames,
:func:`is_host_frame`).  One recording is one bus: :class:`RecordingWriter` writes its own
``channel`` (``can0``, as on the car) on every line, whatever channel name python-can put on a
message (received frames carry the bus's channel, sent ones none).  :func:`format_candump_line`
alone keeps a message's channel name (converting a multi-bus log keeps its buses apart).

Error frames are written as SocketCAN has them (linux/can.h, linux/can/error.h): identifier
``CAN_ERR_FLAG | class`` (0x20000000 | e.g. 0x40 bus-off, 0x80 bus error, 0x04 controller
problem) in 8 hex digits and the 8 data bytes with the details (``data[1]`` controller state,
``data[2..3]`` protocol violation ...), exactly as candump writes them; they are read back as
``is_error_frame`` messages with the class in ``arbitration_id`` and the data kept.
(python-can's own ``CanutilsLogReader`` recognises only lines with the bus-error bit 0x80 and
drops their data.)  The writer formats lines itself so that the file is exactly what
candump writes (python-can's own writer appends a direction `` R``/`` T`` to each line, which
candump -l never writes); the reader accepts both, and parses lines itself so that a malformed
line is reported with its file and line number -- and, when reading leniently, counted and
skipped -- instead of ending the iteration.  Both are checked against python-can's own reader
in the tests.

Any other log format python-can reads (``.asc``, ``.blf``, ``.trc``, ``.csv``, ``.db``,
``.mf4`` ...) is read through :class:`can.LogReader` by :func:`iter_messages`, with errors
wrapped the same way; :func:`write_messages` writes any format :class:`can.Logger` writes.

API: :meth:`Recording.open` (``.messages()``, ``.world``, ``.truth``, ``.meta``),
:class:`RecordingWriter` (context manager and :class:`can.Listener`; ``write_truth``),
:func:`replay` (onto a bus in real time, scaled, or as fast as possible) and
:func:`iter_messages`.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can
import numpy as np
import numpy.typing as npt

from firmware_protocol.errors import ProtocolError

__all__ = [
    "CAN_LOG",
    "META_JSON",
    "TRUTH_CSV",
    "WORLD_JSON",
    "ReadErrors",
    "Recording",
    "RecordingError",
    "RecordingWriter",
    "format_candump_line",
    "is_host_frame",
    "iter_messages",
    "parse_candump_line",
    "replay",
    "with_timestamp",
    "write_messages",
]

log = logging.getLogger(__name__)

CAN_LOG = "can.log"
WORLD_JSON = "world.json"
TRUTH_CSV = "truth.csv"
META_JSON = "meta.json"
DEFAULT_CHANNEL = "can0"

#: SocketCAN error-frame flag and error classes (linux/can.h, linux/can/error.h)
CAN_ERR_FLAG = 0x20000000
CAN_ERR_MASK = 0x1FFFFFFF
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_BUSERROR = 0x00000080
#: data bytes of a SocketCAN error frame (CAN_ERR_DLC)
CAN_ERR_DLC = 8

#: the structured dtype of :attr:`Recording.truth`
TRUTH_DTYPE = np.dtype([("t", "f8"), ("x", "f8"), ("y", "f8"), ("yaw", "f8")])


class RecordingError(ProtocolError, ValueError):
    """A recording file is malformed; the message names the file and, if known, the line."""

    def __init__(self, path: Path | str, line: int | None, reason: str) -> None:
        self.path = Path(path)
        self.line = line
        self.reason = reason
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {reason}")


def is_host_frame(msg: can.Message) -> bool:
    """True for frames the host sends (DRIVE_CMD 0x080, AUX_CMD 0x081, HOST_HEARTBEAT 0x090)."""
    return not msg.is_error_frame and not msg.is_extended_id and 0x080 <= msg.arbitration_id < 0x0A0


# ---------------------------------------------------------------------------------------------
# candump -l lines


def format_candump_line(
    msg: can.Message, channel: str = DEFAULT_CHANNEL, *, keep_msg_channel: bool = True
) -> str:
    """One ``candump -l`` line (without newline) for ``msg``.

    The interface name is ``msg.channel`` when it has one and ``keep_msg_channel`` (an integer
    channel ``n`` is written ``can<n>``), otherwise ``channel``.
    """
    ts = msg.timestamp or 0.0
    if ts < 0 or not math.isfinite(ts):
        raise ValueError(f"cannot write timestamp {ts!r} in candump format")
    sec = int(ts)
    usec = round((ts - sec) * 1e6)
    if usec >= 1_000_000:
        sec, usec = sec + 1, usec - 1_000_000
    chan = channel
    if keep_msg_channel:
        if isinstance(msg.channel, str) and msg.channel:
            chan = msg.channel
        elif isinstance(msg.channel, int) and not isinstance(msg.channel, bool):
            chan = f"can{msg.channel}"
    if msg.is_error_frame:
        err_id = CAN_ERR_FLAG | (msg.arbitration_id & CAN_ERR_MASK)
        return f"({sec:010d}.{usec:06d}) {chan} {err_id:08X}#{bytes(msg.data).hex().upper()}"
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        body = f"R{msg.dlc}" if msg.dlc else "R"
    elif msg.is_fd:
        flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
        body = f"#{flags:X}{bytes(msg.data).hex().upper()}"
    else:
        body = bytes(msg.data).hex().upper()
    return f"({sec:010d}.{usec:06d}) {chan} {ident}#{body}"


def parse_candump_line(line: str) -> can.Message | None:
    """The message of one candump ``-l``/``-L`` line (None for a blank line).

    Accepts python-can's optional trailing `` R``/`` T`` direction.  Raises ValueError with
    the reason for anything else.
    """
    text = line.strip()
    if not text:
        return None
    parts = text.split()
    is_rx = True
    if len(parts) == 4 and parts[3] in ("R", "T", "r", "t"):
        is_rx = parts[3] in ("R", "r")
        parts = parts[:3]
    if len(parts) != 3:
        raise ValueError(f"expected '(TIMESTAMP) CHANNEL ID#DATA', got {text!r}")
    ts_text, channel, frame = parts
    if not (ts_text.startswith("(") and ts_text.endswith(")")):
        raise ValueError(f"timestamp {ts_text!r} is not in parentheses")
    try:
        timestamp = float(ts_text[1:-1])
    except ValueError:
        raise ValueError(f"timestamp {ts_text!r} is not a number") from None
    if not math.isfinite(timestamp):
        raise ValueError(f"timestamp {ts_text!r} is not finite")
    ident_text, sep, data_text = frame.partition("#")
    if not sep:
        raise ValueError(f"frame {frame!r} has no '#'")
    if len(ident_text) not in (3, 8):
        raise ValueError(f"identifier {ident_text!r} must have 3 or 8 hex digits")
    try:
        can_id = int(ident_text, 16)
    except ValueError:
        raise ValueError(f"identifier {ident_text!r} is not hexadecimal") from None
    extended = len(ident_text) == 8
    if extended and can_id & CAN_ERR_FLAG:
        return _error_frame(timestamp, can_id, data_text, channel, is_rx)
    if not extended and can_id > 0x7FF:
        raise ValueError(f"identifier {ident_text} does not fit 11 bits")
    if extended and can_id > 0x1FFFFFFF:
        raise ValueError(f"identifier {ident_text} does not fit 29 bits")
    is_fd = False
    brs = esi = False
    if data_text.startswith("#"):
        if len(data_text) < 2 or data_text[1] not in "0123456789abcdefABCDEF":
            raise ValueError(f"CAN FD frame {frame!r} lacks its flags digit")
        flags = int(data_text[1], 16)
        is_fd, brs, esi = True, bool(flags & 1), bool(flags & 2)
        data_text = data_text[2:]
    if data_text[:1] in ("R", "r"):
        dlc_text = data_text[1:]
        if dlc_text and not dlc_text.isdigit():
            raise ValueError(f"remote frame {frame!r} has a bad DLC")
        return can.Message(
            timestamp=timestamp,
            arbitration_id=can_id,
            is_extended_id=extended,
            is_remote_frame=True,
            dlc=int(dlc_text) if dlc_text else 0,
            channel=channel,
            is_rx=is_rx,
        )
    if len(data_text) % 2:
        raise ValueError(f"data {data_text!r} has an odd number of hex digits")
    try:
        data = bytes.fromhex(data_text)
    except ValueError:
        raise ValueError(f"data {data_text!r} is not hexadecimal") from None
    if len(data) > (64 if is_fd else 8):
        raise ValueError(f"{len(data)} data bytes is too long for a {'FD ' if is_fd else ''}frame")
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id,
        is_extended_id=extended,
        is_fd=is_fd,
        bitrate_switch=brs,
        error_state_indicator=esi,
        dlc=len(data),
        data=data,
        channel=channel,
        is_rx=is_rx,
    )


def _error_frame(
    timestamp: float, can_id: int, data_text: str, channel: str, is_rx: bool
) -> can.Message:
    if len(data_text) % 2:
        raise ValueError(f"error frame data {data_text!r} has an odd number of hex digits")
    try:
        data = bytes.fromhex(data_text)
    except ValueError:
        raise ValueError(f"error frame data {data_text!r} is not hexadecimal") from None
    if len(data) > CAN_ERR_DLC:
        raise ValueError(f"error frame has {len(data)} data bytes, at most {CAN_ERR_DLC}")
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id & CAN_ERR_MASK,
        is_extended_id=True,
        is_error_frame=True,
        dlc=len(data),
        data=data,
        channel=channel,
        is_rx=is_rx,
    )


@dataclass
class ReadErrors:
    """Bad lines met while reading leniently: count and the first few messages."""

    count: int = 0
    first: list[str] = field(default_factory=list)

    def add(self, error: RecordingError) -> None:
        self.count += 1
        if len(self.first) < 20:
            self.first.append(str(error))
        log.warning("%s (skipped)", error)


def _iter_candump(path: Path, strict: bool, errors: ReadErrors | None) -> Iterator[can.Message]:
    try:
        fh = path.open("r", encoding="ascii", errors="replace", newline="")
    except OSError as exc:
        raise RecordingError(path, None, f"cannot open: {exc.strerror or exc}") from None
    with fh:
        for lineno, line in enumerate(fh, start=1):
            try:
                msg = parse_candump_line(line)
            except ValueError as exc:
                err = RecordingError(path, lineno, str(exc))
                if strict:
                    raise err from None
                if errors is not None:
                    errors.add(err)
                continue
            if msg is not None:
                yield msg


def iter_messages(
    path: str | os.PathLike[str],
    *,
    strict: bool = True,
    errors: ReadErrors | None = None,
) -> Iterator[can.Message]:
    """The messages of any log file python-can reads; the suffix picks the format.

    ``.log`` (candump) is parsed here line by line: with ``strict`` a bad line raises
    :class:`RecordingError` naming file and line, otherwise it is counted in ``errors`` and
    skipped.  Other formats go through :class:`can.LogReader`; a reader error becomes a
    :class:`RecordingError` naming the file and the index of the message that failed (those
    readers cannot resume after a bad record, so the rest of the file is lost: with
    ``strict=False`` the iteration ends there and the error is counted).
    """
    p = Path(path)
    if not p.is_file():
        raise RecordingError(p, None, "no such file")
    if p.suffix.lower() == ".log":
        yield from _iter_candump(p, strict, errors)
        return
    index = 0
    try:
        reader = can.LogReader(p)
    except Exception as exc:  # python-can readers raise their own types (BLFParseError ...)
        raise RecordingError(p, None, f"cannot read as a CAN log: {exc}") from None
    with contextlib.ExitStack() as stack:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stack.callback(stop)
        try:
            for msg in reader:
                index += 1
                yield msg
        except Exception as exc:  # any reader failure names the file and position
            err = RecordingError(p, None, f"bad record after message {index}: {exc!r}")
            if strict:
                raise err from None
            if errors is not None:
                errors.add(err)


def write_messages(path: str | os.PathLike[str], messages: Iterable[can.Message]) -> int:
    """Write ``messages`` to ``path`` in the format its suffix names; returns the count.

    ``.log`` is written in candump -l form (as :class:`RecordingWriter` does); every other
    suffix goes through :class:`can.Logger` (``.asc``, ``.blf``, ``.trc``, ``.csv`` ...).
    """
    p = Path(path)
    n = 0
    if p.suffix.lower() == ".log":
        with p.open("w", encoding="ascii", newline="\n") as fh:
            for msg in messages:
                fh.write(format_candump_line(msg) + "\n")
                n += 1
        return n
    logger = can.Logger(p)
    try:
        for msg in messages:
            logger.on_message_received(msg)
            n += 1
    finally:
        logger.stop()
    return n


# ---------------------------------------------------------------------------------------------
# the folder


def _read_json(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RecordingError(path, exc.lineno, f"not valid JSON: {exc.msg}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(path, None, f"cannot read: {exc}") from None
    if not isinstance(doc, dict):
        raise RecordingError(path, 1, f"expected a JSON object, got {type(doc).__name__}")
    return doc


def _check_world(path: Path, world: Mapping[str, Any]) -> None:
    dims = world.get("dimensions")
    if dims is not None and not (
        isinstance(dims, list) and len(dims) == 2 and all(_is_number(v) for v in dims)
    ):
        raise RecordingError(path, None, f"'dimensions' must be [width_m, height_m], got {dims!r}")
    walls = world.get("walls")
    if walls is None or not isinstance(walls, list):
        raise RecordingError(path, None, "'walls' must be a list of [x1, y1, x2, y2]")
    for i, wall in enumerate(walls):
        if not (isinstance(wall, list) and len(wall) == 4 and all(_is_number(v) for v in wall)):
            raise RecordingError(path, None, f"walls[{i}] must be [x1, y1, x2, y2], got {wall!r}")
    pose = world.get("start_pose")
    if pose is not None and not (
        isinstance(pose, list) and len(pose) == 3 and all(_is_number(v) for v in pose)
    ):
        raise RecordingError(path, None, f"'start_pose' must be [x_m, y_m, yaw_rad], got {pose!r}")


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _read_truth(path: Path) -> npt.NDArray[Any] | None:
    if not path.is_file():
        return None
    rows: list[tuple[float, float, float, float]] = []
    with path.open("r", encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise RecordingError(path, 1, "empty file (expected the header t,x,y,yaw)")
        if [h.strip() for h in header] != ["t", "x", "y", "yaw"]:
            raise RecordingError(path, 1, f"header must be t,x,y,yaw, got {','.join(header)}")
        for row in reader:
            lineno = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 4:
                raise RecordingError(path, lineno, f"expected 4 values, got {len(row)}")
            try:
                values = tuple(float(c) for c in row)
            except ValueError:
                raise RecordingError(path, lineno, f"not a number in {','.join(row)}") from None
            if not all(math.isfinite(v) for v in values):
                raise RecordingError(path, lineno, "values must be finite")
            if rows and values[0] < rows[-1][0]:
                raise RecordingError(path, lineno, f"time {values[0]} goes backwards")
            rows.append(values)  # type: ignore[arg-type]
    return np.array(rows, dtype=TRUTH_DTYPE)


@dataclass
class Recording:
    """A recorded drive opened with :meth:`open` (files are read lazily or once)."""

    path: Path
    world: dict[str, Any] | None
    truth: npt.NDArray[Any] | None  #: structured array (t, x, y, yaw) or None
    meta: dict[str, Any]
    log_path: Path
    strict: bool = False
    errors: ReadErrors = field(default_factory=ReadErrors)

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, strict: bool = False) -> Recording:
        """Open a recording folder (or a bare log file of any python-can format).

        ``world.json``, ``truth.csv`` and ``meta.json`` are read and checked now (a malformed
        one raises :class:`RecordingError`); ``can.log`` is read by :meth:`messages`, which
        skips and counts bad lines in ``errors`` (or raises on the first with ``strict``).
        """
        p = Path(path)
        if p.is_file():
            return cls(p.parent, None, None, {}, p, strict)
        if not p.is_dir():
            raise RecordingError(p, None, "no such recording folder")
        log_path = p / CAN_LOG
        if not log_path.is_file():
            others = sorted(q.name for q in p.iterdir() if q.suffix in (".asc", ".blf", ".trc"))
            if not others:
                raise RecordingError(log_path, None, "missing: a recording needs can.log")
            log_path = p / others[0]
        world = _read_json(p / WORLD_JSON)
        if world is not None:
            _check_world(p / WORLD_JSON, world)
        truth = _read_truth(p / TRUTH_CSV)
        meta = _read_json(p / META_JSON) or {}
        return cls(p, world, truth, meta, log_path, strict)

    def messages(self) -> Iterator[can.Message]:
        """Every message of the log in file order (each call reads the file again)."""
        return iter_messages(self.log_path, strict=self.strict, errors=self.errors)

    def __iter__(self) -> Iterator[can.Message]:
        return self.messages()


class RecordingWriter(can.Listener):
    """Write a recording folder; a context manager and a :class:`can.Listener`.

    ::

        with RecordingWriter(out, world=world, meta={"wheelbase_m": 0.26}) as rec:
            rec(msg)                       # or on_message_received(msg), or a can.Notifier
            rec.write_truth(t_s, x_m, y_m, yaw_rad)

    ``world.json`` and ``meta.json`` are written at once (``meta`` may be updated until
    :meth:`stop`, which rewrites it); ``can.log`` and ``truth.csv`` are streamed.  Thread safe
    (a Notifier calls from its own thread).

    Every line names ``channel``: one recording is one bus.  can.log is in time order (as
    candump writes it, and as readers of a drive expect): a message stamped earlier than the
    one before it (e.g. a frame received while the writer's caller was sending) is written
    with the previous timestamp, and counted -- ``timestamps_adjusted`` and
    ``timestamps_adjusted_max_s`` (the largest shift), reported in meta.json's ``can_log``
    object at :meth:`stop` (with ``frames`` and ``channel``) and logged once as a warning.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        world: Mapping[str, Any] | None = None,
        meta: Mapping[str, Any] | None = None,
        channel: str = DEFAULT_CHANNEL,
    ) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.channel = channel
        self.meta: dict[str, Any] = dict(meta or {})
        self.count = 0
        self.timestamps_adjusted = 0
        self.timestamps_adjusted_max_s = 0.0
        self._lock = threading.Lock()
        self._truth_fh: IO[str] | None = None
        self._last_ts = 0.0
        if world is not None:
            _check_world(self.path / WORLD_JSON, world)
            _write_json(self.path / WORLD_JSON, dict(world))
        _write_json(self.path / META_JSON, self.meta)
        self._log_fh: IO[str] | None = (self.path / CAN_LOG).open(
            "w", encoding="ascii", newline="\n"
        )

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if self._log_fh is None:
                raise ValueError(f"{self.path / CAN_LOG}: the recording is closed")
            if msg.timestamp < self._last_ts:
                # candump logs are in time order; keep it so, and say so
                shift_s = self._last_ts - msg.timestamp
                if self.timestamps_adjusted == 0:
                    log.warning(
                        "%s: message %d (id 0x%X) is %.6f s older than the one before; "
                        "written with the previous timestamp (counted in meta.json "
                        "can_log.timestamps_adjusted)",
                        self.path / CAN_LOG,
                        self.count + 1,
                        msg.arbitration_id,
                        shift_s,
                    )
                self.timestamps_adjusted += 1
                self.timestamps_adjusted_max_s = max(self.timestamps_adjusted_max_s, shift_s)
                msg = with_timestamp(msg, self._last_ts)
            self._last_ts = msg.timestamp
            line = format_candump_line(msg, self.channel, keep_msg_channel=False)
            self._log_fh.write(line + "\n")
            self.count += 1

    def write_truth(self, t_s: float, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Append one ground-truth row (time on can.log's clock)."""
        with self._lock:
            if self._truth_fh is None:
                self._truth_fh = (self.path / TRUTH_CSV).open("w", encoding="utf-8", newline="")
                self._truth_fh.write("t,x,y,yaw\n")
            self._truth_fh.write(f"{t_s:.6f},{x_m:.6f},{y_m:.6f},{yaw_rad:.6f}\n")

    def stop(self) -> None:
        with self._lock:
            for fh in (self._log_fh, self._truth_fh):
                if fh is not None:
                    fh.flush()
                    os.fsync(fh.fileno())
                    fh.close()
            self._log_fh = self._truth_fh = None
            _write_json(self.path / META_JSON, {**self.meta, "can_log": self.log_report()})

    def log_report(self) -> dict[str, Any]:
        """What was written to can.log: ``frames``, ``channel``, ``timestamps_adjusted``..."""
        return {
            "frames": self.count,
            "channel": self.channel,
            "timestamps_adjusted": self.timestamps_adjusted,
            "timestamps_adjusted_max_s": round(self.timestamps_adjusted_max_s, 6),
        }

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _write_json(path: Path, doc: Mapping[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def with_timestamp(msg: can.Message, timestamp: float) -> can.Message:
    """``msg`` with ``timestamp`` (a copy of every field; ``msg`` itself when it already has it)."""
    if msg.timestamp == timestamp:
        return msg
    return can.Message(
        timestamp=timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
        dlc=msg.dlc,
        data=msg.data,
        channel=msg.channel,
        is_rx=msg.is_rx,
    )


# ---------------------------------------------------------------------------------------------
# replay


def replay(
    recording: Recording | Iterable[can.Message],
    bus: can.BusABC,
    speed: float | None = 1.0,
    *,
    only: Callable[[can.Message], bool] | None = None,
    stop: threading.Event | None = None,
    skip_gaps_s: float | None = None,
    send_timeout_s: float = 1.0,
) -> int:
    """Put a recording's frames on ``bus``; returns the number of frames sent.

    ``speed=1.0`` keeps the recorded timing, ``speed=2.0`` plays twice as fast, ``None`` sends
    as fast as the bus takes them.  Timing is scheduled against a monotonic clock from the
    first frame (python-can's :class:`can.MessageSync` idea, plus the speed factor), so it
    does not drift.  ``only`` selects frames (e.g. ``lambda m: not is_host_frame(m)`` to play
    just the STM32's side); ``skip_gaps_s`` shortens recorded pauses longer than that.
    Error frames are not sent.  A frame the bus refuses (buffer full) is retried until
    ``send_timeout_s`` has passed, then :class:`can.CanError` propagates.
    """
    if speed is not None and not (speed > 0 and math.isfinite(speed)):
        raise ValueError(f"speed must be a positive number or None, got {speed!r}")
    messages = recording.messages() if isinstance(recording, Recording) else iter(recording)
    sent = 0
    start_wall: float | None = None
    first_ts = 0.0
    skipped_s = 0.0
    last_ts: float | None = None
    for msg in messages:
        if stop is not None and stop.is_set():
            break
        if msg.is_error_frame or (only is not None and not only(msg)):
            continue
        if speed is not None:
            if start_wall is None:
                start_wall, first_ts = time.monotonic(), msg.timestamp
            if last_ts is not None and skip_gaps_s is not None:
                gap = msg.timestamp - last_ts
                if gap > skip_gaps_s:
                    skipped_s += gap - skip_gaps_s
            last_ts = msg.timestamp
            due = start_wall + (msg.timestamp - first_ts - skipped_s) / speed
            delay = due - time.monotonic()
            if delay > 0:
                if stop is not None:
                    if stop.wait(delay):
                        break
                else:
                    time.sleep(delay)
        _send(bus, msg, send_timeout_s)
        sent += 1
    return sent


def _send(bus: can.BusABC, msg: can.Message, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            bus.send(msg, timeout=timeout_s)
            return
        except can.CanError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.001)
