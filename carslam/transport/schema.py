"""The versioned wire schema of carslam's ZeroMQ streams (docs/transport.md is the contract).

Every message is ONE msgpack map (a ZeroMQ frame).  Its first key ``v`` is the schema version
``[major, minor]``; ``type`` names the message.  A peer with another *major* version is refused
(:class:`VersionMismatchError`); a newer *minor* version only adds optional keys, which are
ignored.  Arrays travel as msgpack ``bin`` holding the raw little-endian values of a dtype the
schema fixes per field (``ranges_m``: float32, ``status``: uint8, map ``cells``: int8, map
``tile_rc``: uint32 pairs), so a message decodes without any pickling and with numpy only.

PUB messages are one frame ``topic + b"\\0" + msgpack``: a SUB socket filters on the prefix and,
because nothing is multipart, a subscriber may set ``ZMQ_CONFLATE`` (multipart messages and
conflation do not mix in libzmq).  ROUTER requests and replies are the same msgpack maps.

Decoding is defensive: anything that is too large, not msgpack, of another major version, of an
unknown type or with a missing / mistyped / out-of-range field raises :class:`SchemaError`
whose ``reason`` (one of :data:`REJECT_REASONS`) is the counter the caller increments.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import msgpack
import numpy as np
import numpy.typing as npt

from carslam.errors import TransportError
from carslam.teleop import TeleopCommand

#: the schema version this code speaks: (major, minor)
SCHEMA_VERSION: tuple[int, int] = (1, 2)
#: PUB topics; the frame starts with ``topic + TOPIC_SEP``
#: (``can`` since 1.1: sent only while a subscriber is subscribed to it)
TOPICS: tuple[str, ...] = ("pose", "scan", "map", "diag", "can")
TOPIC_SEP = b"\x00"
#: why a message was rejected: the counter names (``rejected_<reason>``)
REJECT_REASONS: tuple[str, ...] = ("oversized", "malformed", "version", "unknown_type", "invalid")

#: sanity bounds of map geometry on the wire
MAX_MAP_SIDE_CELLS = 65_535
MAX_TILE_CELLS = 4_096
#: teleop percentages (the firmware's DRIVE_CMD range)
PCT_MIN, PCT_MAX = -100, 100
MAX_SEQ = (1 << 63) - 1
#: bounds of a ``can`` batch on the wire
MAX_CAN_FRAMES = 4_096
MAX_CAN_NAMES = 64
MAX_CAN_SIGNALS = 64
MAX_CAN_NAME_CHARS = 64
#: the ``explore`` request's actions (1.2)
EXPLORE_ACTIONS: tuple[str, ...] = ("start", "pause", "stop", "status")
#: an ``explore_status`` reply's ``counters`` holds at most this many entries
MAX_EXPLORE_COUNTERS = 64


class SchemaError(TransportError):
    """A message that does not follow the schema; ``reason`` is the counter to increment."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class VersionMismatchError(SchemaError):
    """The peer speaks another major schema version."""

    def __init__(self, peer_version: tuple[int, int], where: str = "peer") -> None:
        mine = ".".join(map(str, SCHEMA_VERSION))
        theirs = ".".join(map(str, peer_version))
        super().__init__(
            "version",
            f"{where} speaks transport schema {theirs}, this carslam speaks {mine}: "
            f"the major versions differ, install matching carslam versions on both ends",
        )
        self.peer_version = peer_version


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class PoseMsg:
    """Best-particle pose of the base in the map frame (topic ``pose``)."""

    stream: int  #: id of the publisher instance (changes when the daemon restarts)
    seq: int  #: per-topic sequence number
    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    v_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    #: since 1.1, optional: the fused odometry pose (x_m, y_m, yaw_rad, odom frame) this pose
    #: was computed from (``map -> odom`` = pose ∘ odom⁻¹); None from a 1.0 daemon
    odom: tuple[float, float, float] | None = None

    TYPE = "pose"


@dataclass(frozen=True, eq=False)
class ScanMsg:
    """One laser scan with the pose it was taken at (topic ``scan``)."""

    stream: int
    seq: int
    t_s: float
    scan_id: int
    pose: tuple[float, float, float]  #: base pose in the map frame: x_m, y_m, yaw_rad
    mount: tuple[float, float, float]  #: laser pose in the base frame
    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float
    range_max_m: float
    ranges_m: npt.NDArray[np.float32]
    status: npt.NDArray[np.uint8]  #: carslam.sensor.types.BinStatus per bin

    TYPE = "scan"

    def points_xy_m(self) -> npt.NDArray[np.float64]:
        """(k, 2) map-frame end points of the bins with status HIT (0)."""
        hit = self.status == 0
        n = self.ranges_m.shape[0]
        angles = self.angle_min_rad + self.angle_increment_rad * np.arange(n, dtype=np.float64)
        x, y, yaw = self.pose
        mx, my, myaw = self.mount
        lx = x + math.cos(yaw) * mx - math.sin(yaw) * my
        ly = y + math.sin(yaw) * mx + math.cos(yaw) * my
        r = self.ranges_m[hit].astype(np.float64)
        a = angles[hit] + yaw + myaw
        return np.column_stack((lx + r * np.cos(a), ly + r * np.sin(a)))


@dataclass(frozen=True, eq=False)
class MapMsg:
    """A map keyframe (``key``: start from all-unknown) or a delta of dirty tiles (topic ``map``).

    The grid is ``height`` x ``width`` int8 cells (-1 unknown, 0..100 occupancy), row 0 = lowest
    y (nav_msgs/OccupancyGrid); ``origin_xy_m`` is the map-frame corner of cell (0, 0).  Tiles are
    ``tile_cells`` square (clipped at the far edges); ``tile_rc[i] = (tile_row, tile_col)`` and
    ``cells`` is the concatenation of the tiles' cells, each tile in C order.  A delta whose
    geometry differs from the receiver's grid shifts the old cells by the origin difference first.
    """

    stream: int
    seq: int
    key: bool
    origin_xy_m: tuple[float, float]
    resolution_m: float
    width: int
    height: int
    tile_cells: int
    tile_rc: npt.NDArray[np.uint32]  #: (k, 2)
    cells: npt.NDArray[np.int8]  #: (sum of tile sizes,)

    TYPE = "map"

    def tile_shape(self, row: int, col: int) -> tuple[int, int]:
        t = self.tile_cells
        return (min(t, self.height - row * t), min(t, self.width - col * t))


@dataclass(frozen=True)
class DiagMsg:
    """Daemon diagnostics (topic ``diag``): a nested map of counters and gauges."""

    stream: int
    seq: int
    t_s: float
    data: Mapping[str, Any] = field(default_factory=dict)

    TYPE = "diag"


@dataclass(frozen=True)
class CanSeries:
    """The frames of one DBC message in a ``can`` batch, by column: ``t_s[i]`` is frame i's
    car time, ``signals[name][i]`` its signal ``name`` in DBC units (raw * scale + offset)."""

    t_s: list[float]
    signals: dict[str, list[float | int]]


@dataclass(frozen=True)
class CanMsg:
    """A batch of decoded STM32/host CAN frames (topic ``can``, since 1.1), by DBC message name.

    ``t_s`` is the newest frame time in the batch; ``dropped`` the frames the daemon could not
    put in a batch (it was full) since the previous batch.
    """

    stream: int
    seq: int
    t_s: float
    frames: Mapping[str, CanSeries]
    dropped: int = 0

    TYPE = "can"

    def __len__(self) -> int:
        return sum(len(s.t_s) for s in self.frames.values())


@dataclass(frozen=True)
class SnapshotRequest:
    """Ask for the whole current map (the clone pattern's state request)."""

    seq: int
    TYPE = "snapshot_req"


@dataclass(frozen=True)
class PingRequest:
    """Ask the server for its version and whether teleop is enabled."""

    seq: int
    TYPE = "ping"


@dataclass(frozen=True)
class ExploreRequest:
    """Start, pause, stop the daemon's explorer or ask for its state (1.2)."""

    seq: int
    action: str
    TYPE = "explore"


@dataclass(frozen=True)
class SnapshotReply:
    """Answer to :class:`SnapshotRequest`: a ``key`` map message, or ``None`` (no map yet)."""

    seq: int
    map: MapMsg | None
    TYPE = "snapshot"


@dataclass(frozen=True)
class PongReply:
    seq: int
    teleop_enabled: bool
    TYPE = "pong"


@dataclass(frozen=True)
class AckReply:
    """Answer to a teleop command: accepted, or rejected with the reason."""

    seq: int
    accepted: bool
    reason: str = ""
    TYPE = "ack"


@dataclass(frozen=True)
class ExploreReply:
    """Answer to :class:`ExploreRequest`: accepted (or why not), the explorer's state and its
    counters (numbers, strings, bools, ``None``: the ``status`` of the daemon's driver)."""

    seq: int
    accepted: bool
    reason: str
    state: str
    counters: dict[str, Any] = field(default_factory=dict)
    TYPE = "explore_status"


@dataclass(frozen=True)
class ErrorReply:
    """The request could not be read; ``reason`` is one of REJECT_REASONS."""

    reason: str
    detail: str
    TYPE = "error"


PubMessage: TypeAlias = PoseMsg | ScanMsg | MapMsg | DiagMsg | CanMsg
Request: TypeAlias = TeleopCommand | SnapshotRequest | PingRequest | ExploreRequest
Reply: TypeAlias = SnapshotReply | PongReply | AckReply | ExploreReply | ErrorReply
Message: TypeAlias = PubMessage | Request | Reply

_TELEOP_BOOLS = (
    "enable",
    "estop",
    "headlights",
    "brake_light",
    "indicator_left",
    "indicator_right",
    "hazard",
)

# --------------------------------------------------------------------------- encoding


def _f(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SchemaError("invalid", f"{name} = {value!r:.40} is not a number") from None
    if not math.isfinite(v):
        raise SchemaError("invalid", f"{name} = {value!r} is not finite")
    return v


def _map_body(m: MapMsg, compression: str) -> dict[str, Any]:
    cells = np.ascontiguousarray(m.cells, dtype=np.int8).tobytes()
    if compression == "zlib":
        cells = zlib.compress(cells, 1)
    elif compression != "none":
        raise SchemaError("invalid", f"unknown map compression {compression!r}")
    return {
        "stream": int(m.stream),
        "seq": int(m.seq),
        "key": bool(m.key),
        "origin_xy_m": [_f(m.origin_xy_m[0], "origin_x_m"), _f(m.origin_xy_m[1], "origin_y_m")],
        "resolution_m": _f(m.resolution_m, "resolution_m"),
        "width": int(m.width),
        "height": int(m.height),
        "tile_cells": int(m.tile_cells),
        "tile_rc": np.ascontiguousarray(m.tile_rc, dtype="<u4").tobytes(),
        "compression": compression,
        "cells": cells,
    }


_ODOM_KEYS = ("odom_x_m", "odom_y_m", "odom_yaw_rad")


def _odom_body(odom: tuple[float, float, float] | None) -> dict[str, float]:
    if odom is None:
        return {}
    if len(odom) != 3:
        raise SchemaError("invalid", f"pose odom = {odom!r:.60} is not (x_m, y_m, yaw_rad)")
    return {k: _f(v, k) for k, v in zip(_ODOM_KEYS, odom, strict=True)}


def _can_number(v: Any, where: str) -> float | int:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise SchemaError("invalid", f"{where} = {v!r:.40} is not a number")
    if isinstance(v, float) and not math.isfinite(v):
        raise SchemaError("invalid", f"{where} = {v!r} is not finite")
    return v


def _can_body(msg: CanMsg) -> dict[str, Any]:
    frames: dict[str, Any] = {}
    total = 0
    for name, series in msg.frames.items():
        n = len(series.t_s)
        total += n
        signals = {}
        for sig, values in series.signals.items():
            if len(values) != n:
                raise SchemaError("invalid", f"can {name}.{sig}: {len(values)} values, {n} times")
            signals[sig] = values
        frames[name] = {"t_s": [_f(t, f"can {name}.t_s") for t in series.t_s], "signals": signals}
    if total > MAX_CAN_FRAMES or len(frames) > MAX_CAN_NAMES:
        raise SchemaError("invalid", f"can batch of {total} frames exceeds {MAX_CAN_FRAMES}")
    return {
        "stream": int(msg.stream),
        "seq": int(msg.seq),
        "t_s": _f(msg.t_s, "t_s"),
        "dropped": int(msg.dropped),
        "frames": frames,
    }


def _body(msg: Message, compression: str) -> dict[str, Any]:
    if isinstance(msg, PoseMsg):
        return {
            "stream": int(msg.stream),
            "seq": int(msg.seq),
            "t_s": _f(msg.t_s, "t_s"),
            "x_m": _f(msg.x_m, "x_m"),
            "y_m": _f(msg.y_m, "y_m"),
            "yaw_rad": _f(msg.yaw_rad, "yaw_rad"),
            "v_m_s": _f(msg.v_m_s, "v_m_s"),
            "yaw_rate_rad_s": _f(msg.yaw_rate_rad_s, "yaw_rate_rad_s"),
            **_odom_body(msg.odom),
        }
    if isinstance(msg, CanMsg):
        return _can_body(msg)
    if isinstance(msg, ScanMsg):
        ranges = np.ascontiguousarray(msg.ranges_m, dtype="<f4")
        status = np.ascontiguousarray(msg.status, dtype=np.uint8)
        if ranges.ndim != 1 or ranges.shape != status.shape:
            raise SchemaError("invalid", "scan ranges_m and status must be equal 1-D arrays")
        return {
            "stream": int(msg.stream),
            "seq": int(msg.seq),
            "t_s": _f(msg.t_s, "t_s"),
            "scan_id": int(msg.scan_id),
            "pose": [_f(v, "pose") for v in msg.pose],
            "mount": [_f(v, "mount") for v in msg.mount],
            "angle_min_rad": _f(msg.angle_min_rad, "angle_min_rad"),
            "angle_increment_rad": _f(msg.angle_increment_rad, "angle_increment_rad"),
            "range_min_m": _f(msg.range_min_m, "range_min_m"),
            "range_max_m": _f(msg.range_max_m, "range_max_m"),
            "ranges_m": ranges.tobytes(),
            "status": status.tobytes(),
        }
    if isinstance(msg, MapMsg):
        return _map_body(msg, compression)
    if isinstance(msg, DiagMsg):
        return {
            "stream": int(msg.stream),
            "seq": int(msg.seq),
            "t_s": _f(msg.t_s, "t_s"),
            "data": plain(msg.data, "diag"),
        }
    if isinstance(msg, TeleopCommand):
        body: dict[str, Any] = {
            "seq": int(msg.seq),
            "throttle_pct": int(msg.throttle_pct),
            "steering_pct": int(msg.steering_pct),
            "buzzer": int(msg.buzzer),
        }
        for name in _TELEOP_BOOLS:
            body[name] = bool(getattr(msg, name))
        return body
    if isinstance(msg, SnapshotRequest | PingRequest):
        return {"seq": int(msg.seq)}
    if isinstance(msg, ExploreRequest):
        if msg.action not in EXPLORE_ACTIONS:
            raise SchemaError(
                "invalid",
                f"explore action {msg.action!r:.40} is not one of {', '.join(EXPLORE_ACTIONS)}",
            )
        return {"seq": int(msg.seq), "action": str(msg.action)}
    if isinstance(msg, ExploreReply):
        return {
            "seq": int(msg.seq),
            "accepted": bool(msg.accepted),
            "reason": str(msg.reason),
            "state": str(msg.state),
            "counters": plain(msg.counters, "counters"),
        }
    if isinstance(msg, SnapshotReply):
        return {
            "seq": int(msg.seq),
            "map": None if msg.map is None else _map_body(msg.map, compression),
        }
    if isinstance(msg, PongReply):
        return {"seq": int(msg.seq), "teleop_enabled": bool(msg.teleop_enabled)}
    if isinstance(msg, AckReply):
        return {"seq": int(msg.seq), "accepted": bool(msg.accepted), "reason": str(msg.reason)}
    if isinstance(msg, ErrorReply):
        return {"reason": str(msg.reason), "detail": str(msg.detail)}
    raise TypeError(f"not a transport message: {type(msg).__name__}")


def encode(msg: Message, *, compression: str = "zlib") -> bytes:
    """The msgpack bytes of ``msg`` (version and type first)."""
    body = {"v": list(SCHEMA_VERSION), "type": msg.TYPE}
    body.update(_body(msg, compression))
    packed: bytes = msgpack.packb(body, use_bin_type=True)
    return packed


def pack_map(msg: MapMsg, *, compression: str = "zlib") -> bytes:
    """The msgpack of a map body alone, to be reused by :func:`encode_snapshot_reply`."""
    packed: bytes = msgpack.packb(_map_body(msg, compression), use_bin_type=True)
    return packed


def encode_snapshot_reply(seq: int, packed_map: bytes | None) -> bytes:
    """A ``snapshot`` reply around an already packed map (no re-encoding per request)."""
    head: bytes = msgpack.packb(
        {"v": list(SCHEMA_VERSION), "type": SnapshotReply.TYPE, "seq": int(seq)},
        use_bin_type=True,
    )
    # a msgpack map is its size header and the key/value pairs: append the "map" pair
    assert head[0] == 0x83
    tail: bytes = msgpack.packb("map") + (b"\xc0" if packed_map is None else packed_map)
    return b"\x84" + head[1:] + tail


def encode_pub(msg: PubMessage, *, compression: str = "zlib") -> bytes:
    """One PUB frame: ``topic + b"\\0" + msgpack``."""
    return msg.TYPE.encode("ascii") + TOPIC_SEP + encode(msg, compression=compression)


def plain(value: Any, where: str) -> Any:
    """``value`` as msgpack-able plain data (numpy scalars/arrays converted); else SchemaError."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise SchemaError("invalid", f"{where}: key {k!r} is not a string")
            out[k] = plain(v, f"{where}.{k}")
        return out
    if isinstance(value, list | tuple):
        return [plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise SchemaError("invalid", f"{where}: {type(value).__name__} cannot be sent")


# --------------------------------------------------------------------------- decoding


def _need(body: Mapping[str, Any], key: str, where: str) -> Any:
    try:
        return body[key]
    except KeyError:
        raise SchemaError("malformed", f"{where}: missing key {key!r}") from None


def _int(body: Mapping[str, Any], key: str, where: str, lo: int, hi: int) -> int:
    v = _need(body, key, where)
    if isinstance(v, bool) or not isinstance(v, int):
        raise SchemaError("malformed", f"{where}.{key}: expected an integer, got {v!r:.40}")
    if not lo <= v <= hi:
        raise SchemaError("invalid", f"{where}.{key} = {v} is outside {lo}..{hi}")
    return v


def _float(body: Mapping[str, Any], key: str, where: str, default: float | None = None) -> float:
    if default is not None and key not in body:
        return default
    v = _need(body, key, where)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise SchemaError("malformed", f"{where}.{key}: expected a number, got {v!r:.40}")
    if not math.isfinite(v):
        raise SchemaError("invalid", f"{where}.{key} = {v} is not finite")
    return float(v)


def _bool(body: Mapping[str, Any], key: str, where: str) -> bool:
    v = _need(body, key, where)
    if not isinstance(v, bool):
        raise SchemaError("malformed", f"{where}.{key}: expected true/false, got {v!r:.40}")
    return v


def _bytes(body: Mapping[str, Any], key: str, where: str) -> bytes:
    v = _need(body, key, where)
    if not isinstance(v, bytes):
        raise SchemaError("malformed", f"{where}.{key}: expected binary data")
    return v


def _floats(body: Mapping[str, Any], key: str, where: str, n: int) -> tuple[float, ...]:
    v = _need(body, key, where)
    if not isinstance(v, list) or len(v) != n:
        raise SchemaError("malformed", f"{where}.{key}: expected {n} numbers")
    return tuple(_float({"x": x}, "x", f"{where}.{key}") for x in v)


def _decode_map(body: Mapping[str, Any], where: str) -> MapMsg:
    if not isinstance(body, Mapping):
        raise SchemaError("malformed", f"{where}: expected a map")
    width = _int(body, "width", where, 0, MAX_MAP_SIDE_CELLS)
    height = _int(body, "height", where, 0, MAX_MAP_SIDE_CELLS)
    tile = _int(body, "tile_cells", where, 1, MAX_TILE_CELLS)
    resolution = _float(body, "resolution_m", where)
    if resolution <= 0:
        raise SchemaError("invalid", f"{where}.resolution_m = {resolution} must be > 0")
    ox, oy = _floats(body, "origin_xy_m", where, 2)
    raw_rc = _bytes(body, "tile_rc", where)
    if len(raw_rc) % 8:
        raise SchemaError("malformed", f"{where}.tile_rc: {len(raw_rc)} bytes is not k pairs")
    rc = np.frombuffer(raw_rc, dtype="<u4").reshape(-1, 2).astype(np.uint32)
    n_tr = -(-height // tile)
    n_tc = -(-width // tile)
    if rc.shape[0] and (int(rc[:, 0].max()) >= n_tr or int(rc[:, 1].max()) >= n_tc):
        raise SchemaError("invalid", f"{where}.tile_rc: a tile lies outside the grid")
    rows = np.minimum(tile, height - rc[:, 0].astype(np.int64) * tile)
    cols = np.minimum(tile, width - rc[:, 1].astype(np.int64) * tile)
    expected = int((rows * cols).sum())
    compression = _need(body, "compression", where)
    data = _bytes(body, "cells", where)
    if compression == "zlib":
        try:
            d = zlib.decompressobj()
            data = d.decompress(data, expected + 1)
        except zlib.error as exc:
            raise SchemaError("malformed", f"{where}.cells: bad zlib data: {exc}") from None
    elif compression != "none":
        raise SchemaError("invalid", f"{where}.compression = {compression!r:.40} is unknown")
    if len(data) != expected:
        raise SchemaError(
            "malformed", f"{where}.cells: {len(data)} cells for tiles needing {expected}"
        )
    return MapMsg(
        stream=_int(body, "stream", where, 0, MAX_SEQ),
        seq=_int(body, "seq", where, 0, MAX_SEQ),
        key=_bool(body, "key", where),
        origin_xy_m=(ox, oy),
        resolution_m=resolution,
        width=width,
        height=height,
        tile_cells=tile,
        tile_rc=rc,
        cells=np.frombuffer(data, dtype=np.int8).copy(),
    )


def _decode_odom(body: Mapping[str, Any], where: str) -> tuple[float, float, float] | None:
    present = [k in body for k in _ODOM_KEYS]
    if not any(present):
        return None  # a 1.0 daemon
    if not all(present):
        raise SchemaError("malformed", f"{where}: {', '.join(_ODOM_KEYS)} go together")
    x, y, yaw = (_float(body, k, where) for k in _ODOM_KEYS)
    return (x, y, yaw)


def _decode_can(body: Mapping[str, Any], where: str) -> CanMsg:
    raw = _need(body, "frames", where)
    if not isinstance(raw, Mapping) or len(raw) > MAX_CAN_NAMES:
        raise SchemaError("malformed", f"{where}.frames: expected a map of <= {MAX_CAN_NAMES}")
    frames: dict[str, CanSeries] = {}
    total = 0
    for name, series in raw.items():
        w = f"{where}.frames.{str(name)[:MAX_CAN_NAME_CHARS]}"
        if not isinstance(name, str) or not 0 < len(name) <= MAX_CAN_NAME_CHARS:
            raise SchemaError("malformed", f"{w}: a frame name must be 1..64 characters")
        if not isinstance(series, Mapping):
            raise SchemaError("malformed", f"{w}: expected a map")
        times = _need(series, "t_s", w)
        signals = _need(series, "signals", w)
        if not isinstance(times, list) or not isinstance(signals, Mapping):
            raise SchemaError("malformed", f"{w}: t_s must be a list, signals a map")
        total += len(times)
        if total > MAX_CAN_FRAMES or len(signals) > MAX_CAN_SIGNALS:
            raise SchemaError("invalid", f"{w}: more than {MAX_CAN_FRAMES} frames in a batch")
        n = len(times)
        cols: dict[str, list[float | int]] = {}
        for sig, values in signals.items():
            if not isinstance(sig, str) or not 0 < len(sig) <= MAX_CAN_NAME_CHARS:
                raise SchemaError("malformed", f"{w}.signals: a signal name must be a string")
            if not isinstance(values, list) or len(values) != n:
                raise SchemaError("malformed", f"{w}.{sig}: expected {n} values")
            cols[sig] = [_can_number(v, f"{w}.{sig}") for v in values]
        frames[name] = CanSeries([_float({"t": t}, "t", f"{w}.t_s") for t in times], cols)
    return CanMsg(
        stream=_int(body, "stream", where, 0, MAX_SEQ),
        seq=_int(body, "seq", where, 0, MAX_SEQ),
        t_s=_float(body, "t_s", where),
        frames=frames,
        dropped=_int(body, "dropped", where, 0, MAX_SEQ) if "dropped" in body else 0,
    )


def _decode_body(kind: str, body: Mapping[str, Any], where: str) -> Message:
    w = f"{where} {kind}"
    if kind == "pose":
        return PoseMsg(
            stream=_int(body, "stream", w, 0, MAX_SEQ),
            seq=_int(body, "seq", w, 0, MAX_SEQ),
            t_s=_float(body, "t_s", w),
            x_m=_float(body, "x_m", w),
            y_m=_float(body, "y_m", w),
            yaw_rad=_float(body, "yaw_rad", w),
            v_m_s=_float(body, "v_m_s", w, 0.0),
            yaw_rate_rad_s=_float(body, "yaw_rate_rad_s", w, 0.0),
            odom=_decode_odom(body, w),
        )
    if kind == "can":
        return _decode_can(body, w)
    if kind == "scan":
        ranges_raw = _bytes(body, "ranges_m", w)
        status_raw = _bytes(body, "status", w)
        if len(ranges_raw) != 4 * len(status_raw):
            raise SchemaError("malformed", f"{w}: ranges_m and status lengths differ")
        pose = _floats(body, "pose", w, 3)
        mount = _floats(body, "mount", w, 3)
        return ScanMsg(
            stream=_int(body, "stream", w, 0, MAX_SEQ),
            seq=_int(body, "seq", w, 0, MAX_SEQ),
            t_s=_float(body, "t_s", w),
            scan_id=_int(body, "scan_id", w, -(1 << 62), 1 << 62),
            pose=(pose[0], pose[1], pose[2]),
            mount=(mount[0], mount[1], mount[2]),
            angle_min_rad=_float(body, "angle_min_rad", w),
            angle_increment_rad=_float(body, "angle_increment_rad", w),
            range_min_m=_float(body, "range_min_m", w),
            range_max_m=_float(body, "range_max_m", w),
            ranges_m=np.frombuffer(ranges_raw, dtype="<f4").astype(np.float32),
            status=np.frombuffer(status_raw, dtype=np.uint8).copy(),
        )
    if kind == "map":
        return _decode_map(body, w)
    if kind == "diag":
        data = _need(body, "data", w)
        if not isinstance(data, Mapping):
            raise SchemaError("malformed", f"{w}.data: expected a map")
        return DiagMsg(
            stream=_int(body, "stream", w, 0, MAX_SEQ),
            seq=_int(body, "seq", w, 0, MAX_SEQ),
            t_s=_float(body, "t_s", w),
            data=dict(data),
        )
    if kind == "teleop":
        return TeleopCommand(
            seq=_int(body, "seq", w, 0, MAX_SEQ),
            throttle_pct=_int(body, "throttle_pct", w, PCT_MIN, PCT_MAX),
            steering_pct=_int(body, "steering_pct", w, PCT_MIN, PCT_MAX),
            enable=_bool(body, "enable", w),
            estop=_bool(body, "estop", w),
            headlights=_bool(body, "headlights", w),
            brake_light=_bool(body, "brake_light", w),
            indicator_left=_bool(body, "indicator_left", w),
            indicator_right=_bool(body, "indicator_right", w),
            hazard=_bool(body, "hazard", w),
            buzzer=_int(body, "buzzer", w, 0, 2),
        )
    if kind == "snapshot_req":
        return SnapshotRequest(seq=_int(body, "seq", w, 0, MAX_SEQ))
    if kind == "ping":
        return PingRequest(seq=_int(body, "seq", w, 0, MAX_SEQ))
    if kind == "explore":
        action = _need(body, "action", w)
        if not isinstance(action, str):
            raise SchemaError("malformed", f"{w}.action: expected a string, got {action!r:.40}")
        if action not in EXPLORE_ACTIONS:
            raise SchemaError(
                "invalid", f"{w}.action {action!r:.40} is not one of {', '.join(EXPLORE_ACTIONS)}"
            )
        return ExploreRequest(seq=_int(body, "seq", w, 0, MAX_SEQ), action=action)
    if kind == "explore_status":
        counters = body.get("counters", {})
        if not isinstance(counters, Mapping) or len(counters) > MAX_EXPLORE_COUNTERS:
            raise SchemaError(
                "malformed", f"{w}.counters: expected a map of <= {MAX_EXPLORE_COUNTERS} entries"
            )
        reason, state = body.get("reason", ""), _need(body, "state", w)
        return ExploreReply(
            seq=_int(body, "seq", w, 0, MAX_SEQ),
            accepted=_bool(body, "accepted", w),
            reason=reason if isinstance(reason, str) else repr(reason),
            state=state if isinstance(state, str) else repr(state),
            counters=dict(counters),
        )
    if kind == "snapshot":
        raw_map = _need(body, "map", w)
        return SnapshotReply(
            seq=_int(body, "seq", w, 0, MAX_SEQ),
            map=None if raw_map is None else _decode_map(raw_map, f"{w}.map"),
        )
    if kind == "pong":
        return PongReply(
            seq=_int(body, "seq", w, 0, MAX_SEQ), teleop_enabled=_bool(body, "teleop_enabled", w)
        )
    if kind == "ack":
        reason = body.get("reason", "")
        return AckReply(
            seq=_int(body, "seq", w, 0, MAX_SEQ),
            accepted=_bool(body, "accepted", w),
            reason=reason if isinstance(reason, str) else repr(reason),
        )
    if kind == "error":
        reason, detail = body.get("reason", ""), body.get("detail", "")
        return ErrorReply(reason=str(reason), detail=str(detail))
    raise SchemaError("unknown_type", f"{where}: unknown message type {kind!r:.40}")


def decode(
    data: bytes,
    *,
    max_bytes: int,
    where: str = "message",
    allowed: tuple[str, ...] | None = None,
) -> Message:
    """Decode and validate one msgpack message; raise :class:`SchemaError` (with ``reason``)."""
    if len(data) > max_bytes:
        raise SchemaError("oversized", f"{where}: {len(data)} bytes exceeds the {max_bytes} limit")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise SchemaError("malformed", f"{where}: not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise SchemaError("malformed", f"{where}: expected a msgpack map")
    version = body.get("v")
    if (
        not isinstance(version, list)
        or len(version) != 2
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in version)
    ):
        raise SchemaError("malformed", f"{where}: missing schema version 'v' = [major, minor]")
    if version[0] != SCHEMA_VERSION[0]:
        raise VersionMismatchError((version[0], version[1]), where)
    kind = body.get("type")
    if not isinstance(kind, str):
        raise SchemaError("malformed", f"{where}: missing message 'type'")
    if allowed is not None and kind not in allowed:
        raise SchemaError("unknown_type", f"{where}: message type {kind!r:.40} not expected here")
    return _decode_body(kind, body, where)


def decode_pub(frame: bytes, *, max_bytes: int, where: str = "PUB frame") -> PubMessage:
    """Decode one PUB frame (``topic\\0msgpack``); the topic must match the body's type."""
    if len(frame) > max_bytes:
        raise SchemaError("oversized", f"{where}: {len(frame)} bytes exceeds the {max_bytes} limit")
    topic, sep, payload = frame.partition(TOPIC_SEP)
    if not sep or topic.decode("ascii", "replace") not in TOPICS:
        raise SchemaError("unknown_type", f"{where}: unknown topic {topic[:20]!r}")
    msg = decode(payload, max_bytes=max_bytes, where=where, allowed=(topic.decode("ascii"),))
    return msg  # type: ignore[return-value]


def topic_prefix(topic: str) -> bytes:
    """The SUB subscription prefix of ``topic``."""
    if topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r} (known: {', '.join(TOPICS)})")
    return topic.encode("ascii") + TOPIC_SEP
