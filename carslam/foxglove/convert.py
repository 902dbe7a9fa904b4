"""carslam data -> Foxglove messages: the converters the bridge and the export share.

Everything here is on the *car's* time line: a message is stamped (its ``timestamp`` and its
log time) with the time the data was taken -- the STM32 tick mapped to the daemon's clock for
poses, odometry and scans (``t_s`` of :class:`carslam.transport.schema.PoseMsg` /
``ScanMsg``, of :class:`carslam.sensor.types.OdometryPose`), the receive time on the car for
frames that carry no tick -- never the time a message reached the laptop.

Frames (REP-105, REP-103 axes): ``map -> odom -> base_link -> laser``, plus ``world -> map`` for
simulator drives (the simulator's world frame, anchored at the first pose as
:func:`carslam.evaluate.truth.evaluate_truth` does).  ``map -> odom`` is the SLAM correction
``pose_map ∘ pose_odom⁻¹``, ``odom -> base_link`` the odometry pose, ``base_link -> laser`` the
lidar mount.

:class:`TopicWriter` owns the channels of one Foxglove :class:`foxglove.Context` (a WebSocket
server's or an MCAP writer's) and keeps, per topic, the log time monotonic (a message older than
the last one of its topic is stamped with the last time and counted, ``reordered_<topic>``) and
the message count (``stats``).
"""

from __future__ import annotations

import json
import math
import operator
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from carslam.foxglove import require_sdk

_fg = require_sdk()
from foxglove import Channel, Context  # noqa: E402
from foxglove.channels import (  # noqa: E402
    FrameTransformsChannel,
    GridChannel,
    LaserScanChannel,
    OdometryChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (  # noqa: E402
    Color,
    FrameTransform,
    FrameTransforms,
    Grid,
    LaserScan,
    LinePrimitive,
    LinePrimitiveLineType,
    Odometry,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector2,
    Vector3,
)

WORLD, MAP, ODOM, BASE, LASER = "world", "map", "odom", "base_link", "laser"

#: topic names (docs/foxglove.md)
T_MAP, T_TF, T_POSE, T_PATH, T_SCAN = "/map", "/tf", "/pose", "/path", "/scan"
T_DIAG, T_TRUTH, T_WORLD, T_ODOM = "/diagnostics", "/truth", "/world", "/odom"
CAN_PREFIX = "/can/"

#: bytes per map cell in the Grid: occupancy (int8), red, green, blue, alpha (uint8)
CELL_STRIDE = 5
HIT, NO_RETURN, MISSING = 0, 1, 2  # carslam.sensor.types.BinStatus

SE2 = tuple[float, float, float]


# --------------------------------------------------------------------------- small geometry


def ns(t_s: float) -> int:
    """Seconds -> integer nanoseconds (the log time of a message); negative times clamp to 0."""
    return max(0, round(t_s * 1e9))


def stamp(t_s: float) -> Timestamp:
    """The message timestamp of ``t_s``: the same nanosecond as its log time (:func:`ns`)."""
    sec, nsec = divmod(ns(t_s), 1_000_000_000)
    return Timestamp(sec, nsec)


def compose(a: SE2, b: SE2) -> SE2:
    """``a ∘ b`` (b expressed in a's frame)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def invert(a: SE2) -> SE2:
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2])


def quaternion(yaw_rad: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw_rad / 2.0), w=math.cos(yaw_rad / 2.0))


def pose(p: SE2) -> Pose:
    return Pose(position=Vector3(x=p[0], y=p[1], z=0.0), orientation=quaternion(p[2]))


def transform(t_s: float, parent: str, child: str, p: SE2) -> FrameTransform:
    return FrameTransform(
        timestamp=stamp(t_s),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=p[0], y=p[1], z=0.0),
        rotation=quaternion(p[2]),
    )


# --------------------------------------------------------------------------- converters


def frame_transforms(
    t_s: float, map_pose: SE2 | None, odom_pose: SE2, mount: SE2 | None
) -> FrameTransforms:
    """``map -> odom`` (when the SLAM pose is known), ``odom -> base_link``, ``base_link ->
    laser`` (when the mount is known) at ``t_s``."""
    out = []
    if map_pose is not None:
        out.append(transform(t_s, MAP, ODOM, compose(map_pose, invert(odom_pose))))
    out.append(transform(t_s, ODOM, BASE, odom_pose))
    if mount is not None:
        out.append(transform(t_s, BASE, LASER, mount))
    return FrameTransforms(transforms=out)


def odometry(t_s: float, p: SE2, v_m_s: float, yaw_rate_rad_s: float) -> Odometry:
    """The odometry pose in ``odom`` with the base's speed and yaw rate (in ``base_link``, as
    nav_msgs/Odometry has its twist)."""
    return Odometry(
        timestamp=stamp(t_s),
        frame_id=ODOM,
        body_frame_id=BASE,
        pose=pose(p),
        linear_velocity=Vector3(x=float(v_m_s), y=0.0, z=0.0),
        angular_velocity=Vector3(x=0.0, y=0.0, z=float(yaw_rate_rad_s)),
    )


def pose_in_frame(t_s: float, p: SE2, frame: str = MAP) -> PoseInFrame:
    return PoseInFrame(timestamp=stamp(t_s), frame_id=frame, pose=pose(p))


def poses_in_frame(
    t_s: float, poses: Sequence[SE2] | npt.NDArray[np.float64], frame: str = MAP
) -> PosesInFrame:
    return PosesInFrame(
        timestamp=stamp(t_s),
        frame_id=frame,
        poses=[pose((float(x), float(y), float(yaw))) for x, y, yaw in poses],
    )


class ScanLike(Protocol):
    """What a scan needs: :class:`carslam.sensor.types.LaserScan` and ``schema.ScanMsg`` fit."""

    @property
    def t_s(self) -> float: ...
    @property
    def ranges_m(self) -> npt.NDArray[Any]: ...
    @property
    def status(self) -> npt.NDArray[np.uint8]: ...
    @property
    def angle_min_rad(self) -> float: ...
    @property
    def angle_increment_rad(self) -> float: ...
    @property
    def range_min_m(self) -> float: ...
    @property
    def range_max_m(self) -> float: ...


def scan_ranges(scan: ScanLike) -> npt.NDArray[np.float64]:
    """The LaserScan ranges: HIT bins inside the sensor limits keep their range, NO_RETURN bins
    (nothing within range) are +inf and MISSING bins (no sample) NaN, as REP-117 has them; a
    HIT outside [range_min_m, range_max_m] is NaN too (the viewer draws finite values only)."""
    r = np.asarray(scan.ranges_m, dtype=np.float64).copy()
    st = np.asarray(scan.status)
    ok = (st == HIT) & (r >= scan.range_min_m) & (r <= scan.range_max_m)
    r[~ok] = np.nan
    r[st == NO_RETURN] = np.inf
    return r


def laser_scan(scan: ScanLike, frame: str = LASER) -> LaserScan:
    """A ``foxglove.LaserScan`` in the laser frame: bin i at ``start_angle + i * step`` with
    ``step = angle_increment_rad`` (``end_angle = start + (n - 1) * step``)."""
    n = int(np.asarray(scan.ranges_m).shape[0])
    start = float(scan.angle_min_rad)
    end = start + float(scan.angle_increment_rad) * max(n - 1, 0)
    return LaserScan(
        timestamp=stamp(scan.t_s),
        frame_id=frame,
        pose=pose((0.0, 0.0, 0.0)),
        start_angle=start,
        end_angle=end,
        ranges=scan_ranges(scan).tolist(),
        intensities=[],
    )


def _occupancy_lut() -> npt.NDArray[np.uint8]:
    """RGBA per int8 value (indexed by the byte): unknown -1 transparent grey, 0 free white ..
    100 occupied black, anything else magenta."""
    lut = np.zeros((256, 4), dtype=np.uint8)
    lut[:] = (255, 0, 255, 255)
    p = np.arange(101)
    grey = np.round(255 - 2.55 * p).astype(np.uint8)
    lut[:101, 0] = lut[:101, 1] = lut[:101, 2] = grey
    lut[:101, 3] = 255
    lut[255] = (128, 128, 128, 40)  # -1
    return lut


_LUT = _occupancy_lut()
_GRID_FIELDS = [
    ("occupancy", 0, PackedElementFieldNumericType.Int8),
    ("red", 1, PackedElementFieldNumericType.Uint8),
    ("green", 2, PackedElementFieldNumericType.Uint8),
    ("blue", 3, PackedElementFieldNumericType.Uint8),
    ("alpha", 4, PackedElementFieldNumericType.Uint8),
]


def grid_cells(grid: npt.NDArray[np.int8]) -> bytes:
    """The Grid's data: per cell occupancy (int8, -1 unknown, 0..100) then its RGBA colour."""
    g = np.ascontiguousarray(grid, dtype=np.int8)
    h, w = g.shape
    cells = np.empty((h, w, CELL_STRIDE), dtype=np.uint8)
    raw = g.view(np.uint8)
    cells[:, :, 0] = raw
    cells[:, :, 1:] = _LUT[raw]
    return cells.tobytes()


def occupancy_grid(
    t_s: float, grid: npt.NDArray[np.int8], origin_xy_m: tuple[float, float], resolution_m: float
) -> Grid:
    """The map as a ``foxglove.Grid`` in ``map``: row 0 = lowest y, its corner at the origin
    (nav_msgs/OccupancyGrid conventions, as the transport has them)."""
    w = grid.shape[1]
    return Grid(
        timestamp=stamp(t_s),
        frame_id=MAP,
        pose=pose((float(origin_xy_m[0]), float(origin_xy_m[1]), 0.0)),
        column_count=int(w),
        cell_size=Vector2(x=float(resolution_m), y=float(resolution_m)),
        row_stride=int(w) * CELL_STRIDE,
        cell_stride=CELL_STRIDE,
        fields=[PackedElementField(name=n, offset=o, type=t) for n, o, t in _GRID_FIELDS],
        data=grid_cells(grid),
    )


def walls_scene(t_s: float, walls: Sequence[Sequence[float]], frame: str = WORLD) -> SceneUpdate:
    """The world's walls (``[x1, y1, x2, y2]`` segments) as one SceneUpdate entity of lines."""
    points = []
    for x1, y1, x2, y2 in walls:
        points += [Point3(x=float(x1), y=float(y1), z=0.0), Point3(x=float(x2), y=float(y2), z=0.0)]
    entity = SceneEntity(
        timestamp=stamp(t_s),
        frame_id=frame,
        id="walls",
        frame_locked=True,
        lines=[
            LinePrimitive(
                type=LinePrimitiveLineType.LineList,
                pose=pose((0.0, 0.0, 0.0)),
                thickness=0.03,
                scale_invariant=False,
                points=points,
                color=Color(r=0.2, g=0.4, b=1.0, a=1.0),
            )
        ],
    )
    return SceneUpdate(entities=[entity])


# --------------------------------------------------------------------------- JSON topics


def json_schema_of(value: Any, title: str | None = None) -> dict[str, Any]:
    """A JSON schema describing ``value`` (nested objects, numbers, strings, booleans, arrays):
    what the Plot panel's message-path completion reads.  Objects allow other keys."""
    out: dict[str, Any]
    if isinstance(value, Mapping):
        out = {
            "type": "object",
            "properties": {str(k): json_schema_of(v) for k, v in value.items()},
            "additionalProperties": True,
        }
    elif isinstance(value, bool):
        out = {"type": "boolean"}
    elif isinstance(value, int | float):
        out = {"type": "number"}
    elif isinstance(value, str):
        out = {"type": "string"}
    elif isinstance(value, list | tuple):
        out = {"type": "array"}
        if value:
            out["items"] = json_schema_of(value[0])
    else:
        out = {}
    if title:
        out["title"] = title
    return out


def jsonable(value: Any) -> Any:
    """Plain JSON data (non-finite floats -> None, numpy scalars -> Python)."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _counters(*names: str) -> dict[str, int]:
    return dict.fromkeys(names, 0)


#: the shape of the daemon's diag document (``Daemon.stats()``, docs/transport.md ``diag``)
#: and the bridge's additions: the JSON schema of ``/diagnostics`` is made from it, so the Plot
#: panel completes these paths; other keys are allowed and travel as well.
DIAG_TEMPLATE: dict[str, Any] = {
    "host_state": "RUNNING",
    "degraded": ["reason"],
    "cpu_pct": 0.0,
    "loop_cores": 0.0,
    "slam_budget_cores": 0.0,
    "daemon_time_s": 0.0,
    "can": _counters(
        "frames",
        "crc_errors",
        "dlc_errors",
        "duplicates",
        "counter_values_missing",
        "lost_frames",
        "unknown_ids",
        "error_frames",
        "malformed_frames",
        "stm32_resets",
        "scans_complete",
        "scans_partial",
        "scans_dropped",
        "checksum_mismatches",
    ),
    "gateway": _counters(
        "messages", "host_frames_seen", "receiver_failures", "scans_released", "scans_forced"
    ),
    "stm32": {
        "state": "IDLE",
        "fault_flags": 0,
        "faults": ["name"],
        "battery_mv": 0,
        "imu_temp_degc": 0,
        "protocol_version": 0,
        "resets": 0,
    },
    "source": _counters(
        "odometry_samples", "odometry_out_of_order", "scans", "status_frames", "clock_resyncs"
    ),
    "tick_clock": {"offset_s": 0.0, "resyncs": 0, "resets": 0, "late_frames": 0, "epoch": 0},
    "odometry": {"gyro_bias_dps": 0.0, "standstill": False},
    "teleop": {"estop_latched": False, "rearm_required": False},
    "queues": _counters("slam", "slam_dropped", "collate_scan"),
    "slam": {"particles": 0, "neff": 0.0, "scans": 0, "processed": 0},
    "transport": {
        "pub": _counters(
            "sent_pose",
            "sent_scan",
            "sent_map",
            "sent_diag",
            "dropped_pose",
            "dropped_scan",
            "dropped_map",
            "dropped_diag",
            "sent_bytes",
            "map_keyframes",
            "map_deltas",
            "map_seq",
        ),
        "router": {},
    },
    "bridge": {
        **_counters("poses", "scans", "diags", "maps_sent", "daemon_restarts"),
        "client": _counters("missed_scan", "missed_diag", "snapshot_requests"),
        "map": _counters("keyframes", "deltas", "gaps", "snapshots", "seq"),
        "subscriptions": {},
    },
}
DIAG_SCHEMA = json_schema_of(DIAG_TEMPLATE, "carslam.Diagnostics")


class CanFrameCodec:
    """Decoded frames -> ``/can/<FRAME>`` JSON: every DBC signal by its name in its DBC unit
    (raw * scale + offset), plus ``counter`` for E2E frames; schema and units from the DBC."""

    def __init__(self) -> None:
        from firmware_protocol.codec import LAYOUTS

        self.layouts = LAYOUTS
        self._fields: dict[type, list[tuple[str, float, float]]] = {}

    def topic(self, frame: Any) -> str:
        return CAN_PREFIX + type(frame).NAME

    def _signals(self, cls: type) -> list[tuple[str, float, float]]:
        got = self._fields.get(cls)
        if got is None:
            lay = self.layouts[cls.FRAME_ID]  # type: ignore[attr-defined]
            got = [(s.name, float(s.scale), float(s.offset)) for s in lay.signals]
            self._fields[cls] = got
        return got

    def schema(self, cls: type) -> dict[str, Any]:
        lay = self.layouts[cls.FRAME_ID]  # type: ignore[attr-defined]
        props: dict[str, Any] = {}
        for s in lay.signals:
            integer = s.scale == 1.0 and s.offset == 0.0
            desc = f"{s.name} [{s.unit}]" if s.unit else s.name
            props[s.name] = {"type": "integer" if integer else "number", "description": desc}
        return {
            "type": "object",
            "title": f"carslam.can.{lay.name}",
            "description": f"CAN frame 0x{lay.frame_id:03X} {lay.name} (dbc/carslam.dbc)",
            "properties": props,
        }

    def units(self, cls: type) -> dict[str, str]:
        lay = self.layouts[cls.FRAME_ID]  # type: ignore[attr-defined]
        return {f"unit.{s.name}": s.unit for s in lay.signals if s.unit}

    def encoder(self, cls: type) -> Callable[[Any], bytes]:
        """``frame -> JSON bytes`` of :meth:`values` for frames of ``cls``, formatted from a
        template (the export writes tens of thousands of these)."""
        signals = self._signals(cls)
        body = ",".join(f'"{name}":{{}}' for name, _, _ in signals)
        fmt = ("{{" + body + "}}").format
        get = operator.attrgetter(*(name for name, _, _ in signals))
        scaled = [
            (i, scale, offset)
            for i, (_, scale, offset) in enumerate(signals)
            if scale != 1.0 or offset != 0.0
        ]

        def encode(frame: Any) -> bytes:
            raw = get(frame)
            values = list(raw) if isinstance(raw, tuple) else [raw]
            for i, scale, offset in scaled:
                values[i] = int(values[i]) * scale + offset
            return fmt(*(v if isinstance(v, float) else int(v) for v in values)).encode()

        return encode

    def encode(self, frame: Any) -> bytes:
        return self.encoder(type(frame))(frame)

    def values(self, frame: Any) -> dict[str, float | int]:
        out: dict[str, float | int] = {}
        for name, scale, offset in self._signals(type(frame)):
            raw = int(getattr(frame, name, 0))
            out[name] = raw if scale == 1.0 and offset == 0.0 else raw * scale + offset
        return out


# --------------------------------------------------------------------------- the writer


class TopicWriter:
    """The carslam topics on one Foxglove context (see the module docstring)."""

    def __init__(self, context: Context, *, live: bool = False) -> None:
        """``live``: make every live topic's channel now (a WebSocket client then sees them all
        advertised when it connects), not at the topic's first message."""
        self.context = context
        self.stats: Counter[str] = Counter()
        self._last_ns: dict[str, int] = {}
        self.map_ch = GridChannel(T_MAP, context=context)
        self.tf_ch = FrameTransformsChannel(T_TF, context=context)
        self.pose_ch = PoseInFrameChannel(T_POSE, context=context)
        self.path_ch = PosesInFrameChannel(T_PATH, context=context)
        self._scan_ch: LaserScanChannel | None = None
        self._json: dict[str, Channel] = {}
        self._can = CanFrameCodec()
        self._can_channels: dict[type, tuple[str, Channel, Callable[[Any], bytes]]] = {}
        self._can_by_name = {
            lay.name: lay.cls for lay in self._can.layouts.values() if lay.name != "LIDAR_SEGMENT"
        }
        self._opt: dict[str, Any] = {}
        if live:
            self._scan_channel(None)
            self._optional(T_ODOM, OdometryChannel)
            self._json_channel(T_DIAG, DIAG_SCHEMA, None)

    def _time(self, topic: str, t_s: float) -> int:
        t = round(t_s * 1e9) if t_s > 0 else 0
        last = self._last_ns.get(topic, -1)
        if t < last:
            self.stats[f"reordered_{topic}"] += 1
            t = last
        self._last_ns[topic] = t
        self.stats[topic] += 1
        return t

    def reset_times(self, topic: str | None = None) -> None:
        """Forget the last log times (of ``topic``, or all: a new session, whose times may
        start earlier)."""
        if topic is None:
            self._last_ns.clear()
        else:
            self._last_ns.pop(topic, None)

    def _optional(self, topic: str, make: Any) -> Any:
        ch = self._opt.get(topic)
        if ch is None:
            ch = self._opt[topic] = make(topic, context=self.context)
        return ch

    # -- topics ------------------------------------------------------------------------
    def map(
        self,
        t_s: float,
        grid: npt.NDArray[np.int8],
        origin_xy_m: tuple[float, float],
        resolution_m: float,
    ) -> None:
        msg = occupancy_grid(t_s, grid, origin_xy_m, resolution_m)
        self.map_ch.log(msg, log_time=self._time(T_MAP, t_s))

    def tf(self, t_s: float, map_pose: SE2 | None, odom_pose: SE2, mount: SE2 | None) -> None:
        msg = frame_transforms(t_s, map_pose, odom_pose, mount)
        self.tf_ch.log(msg, log_time=self._time(T_TF, t_s))

    def static_tf(self, t_s: float, parent: str, child: str, p: SE2) -> None:
        msg = FrameTransforms(transforms=[transform(t_s, parent, child, p)])
        self.tf_ch.log(msg, log_time=self._time(T_TF, t_s))

    def pose(self, t_s: float, p: SE2, frame: str = MAP) -> None:
        self.pose_ch.log(pose_in_frame(t_s, p, frame), log_time=self._time(T_POSE, t_s))

    def path(self, t_s: float, poses: Sequence[SE2] | npt.NDArray[np.float64]) -> None:
        self.path_ch.log(poses_in_frame(t_s, poses), log_time=self._time(T_PATH, t_s))

    def path_of(self, t_s: float, poses: Sequence[Pose]) -> None:
        """``/path`` from ready-made ``Pose`` objects (a growing path reuses them: building
        Pose objects is what costs, not sending them)."""
        msg = PosesInFrame(timestamp=stamp(t_s), frame_id=MAP, poses=list(poses))
        self.path_ch.log(msg, log_time=self._time(T_PATH, t_s))

    def _scan_channel(self, scan: ScanLike | None) -> LaserScanChannel:
        """The /scan channel; made at the first scan, its metadata has the sensor's limits."""
        if self._scan_ch is None:
            meta = {"frame_id": LASER, "no_return": "+inf", "missing": "NaN"}
            if scan is not None:
                meta.update(
                    angle_increment_rad=repr(float(scan.angle_increment_rad)),
                    range_min_m=repr(float(scan.range_min_m)),
                    range_max_m=repr(float(scan.range_max_m)),
                )
            self._scan_ch = LaserScanChannel(T_SCAN, metadata=meta, context=self.context)
        return self._scan_ch

    def scan(self, scan: ScanLike) -> None:
        ch = self._scan_channel(scan)
        ch.log(laser_scan(scan), log_time=self._time(T_SCAN, scan.t_s))

    def truth(self, t_s: float, p: SE2) -> None:
        ch = self._optional(T_TRUTH, PoseInFrameChannel)
        ch.log(pose_in_frame(t_s, p, WORLD), log_time=self._time(T_TRUTH, t_s))

    def odom(self, t_s: float, p: SE2, v_m_s: float, yaw_rate_rad_s: float) -> None:
        ch = self._optional(T_ODOM, OdometryChannel)
        msg = odometry(t_s, p, v_m_s, yaw_rate_rad_s)
        ch.log(msg, log_time=self._time(T_ODOM, t_s))

    def walls(self, t_s: float, walls: Sequence[Sequence[float]]) -> None:
        ch = self._optional(T_WORLD, SceneUpdateChannel)
        ch.log(walls_scene(t_s, walls), log_time=self._time(T_WORLD, t_s))

    def json(
        self,
        topic: str,
        t_s: float,
        payload: Mapping[str, Any],
        schema: dict[str, Any] | None = None,
        metadata: dict[str, str] | None = None,
    ) -> None:
        """A JSON message; the channel (and its JSON schema: given, or of the first payload)
        is made at the first message of the topic."""
        ch = self._json.get(topic)
        if ch is None:
            sch = schema if schema is not None else json_schema_of(payload, title=topic)
            ch = self._json_channel(topic, sch, metadata)
        data = json.dumps(jsonable(payload), allow_nan=False, separators=(",", ":"))
        ch.log(data.encode("utf-8"), log_time=self._time(topic, t_s))

    def _json_channel(
        self, topic: str, schema: dict[str, Any], metadata: dict[str, str] | None
    ) -> Channel:
        ch = self._json[topic] = Channel(
            topic, schema=schema, metadata=metadata, context=self.context
        )
        return ch

    def diagnostics(self, t_s: float, data: Mapping[str, Any]) -> None:
        """The daemon's diag map as JSON, with :data:`DIAG_SCHEMA` (the Plot panel completes
        message paths such as ``/diagnostics.slam.neff`` from it)."""
        self.json(T_DIAG, t_s, data, DIAG_SCHEMA)

    def _can_channel(self, cls: type) -> tuple[str, Channel, Callable[[Any], bytes]]:
        known = self._can_channels.get(cls)
        if known is None:
            topic = CAN_PREFIX + cls.NAME  # type: ignore[attr-defined]
            meta = {"frame_id": f"0x{cls.FRAME_ID:03X}", **self._can.units(cls)}  # type: ignore[attr-defined]
            ch = self._json_channel(topic, self._can.schema(cls), meta)
            known = self._can_channels[cls] = (topic, ch, self._can.encoder(cls))
        return known

    def can_channels(self) -> None:
        """Make every ``/can/<FRAME>`` channel now (LIDAR_SEGMENT travels as ``/scan``)."""
        from firmware_protocol.frames import LidarSegment

        for lay in self._can.layouts.values():
            if lay.cls is not LidarSegment:
                self._can_channel(lay.cls)

    def can_frame(self, t_s: float, frame: Any) -> None:
        """A decoded frame on ``/can/<FRAME>`` (signals in DBC units, see CanFrameCodec)."""
        topic, ch, encode = self._can_channel(type(frame))
        ch.log(encode(frame), log_time=self._time(topic, t_s))

    def can_values(self, t_s: float, name: str, values: Mapping[str, float | int]) -> bool:
        """Frame ``name``'s signals (in DBC units: the daemon's ``can`` topic) on
        ``/can/<name>``; a name the DBC does not know is counted (``can_unknown``), not sent."""
        cls = self._can_by_name.get(name)
        if cls is None:
            self.stats["can_unknown"] += 1
            return False
        topic, ch, _ = self._can_channel(cls)
        data = json.dumps(values, allow_nan=False, separators=(",", ":"))
        ch.log(data.encode("utf-8"), log_time=self._time(topic, t_s))
        return True

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {k: v for k, v in self.stats.items() if k.startswith("/")}

    def close(self) -> None:
        for ch in (self.map_ch, self.tf_ch, self.pose_ch, self.path_ch, self._scan_ch):
            if ch is not None:
                ch.close()
        for c in [*self._json.values(), *self._opt.values()]:
            c.close()
