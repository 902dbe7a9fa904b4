"""A recorded drive folder as SLAM input, decoded through the daemon's own pipeline.

The folder (docs/protocol.md, "Recorded data sets") holds ``can.log`` (every frame of both
sides of the bus) and optionally ``meta.json``, ``world.json`` and ``truth.csv``.  The frames go,
in file order, through exactly the stages the daemon runs (carslam/daemon.py):

1. :class:`firmware_protocol.receiver.FrameReceiver` — decode, E2E checks, scan reassembly;
2. :class:`carslam.sensor.can_source.CanSource` — tick -> host clock, pulse unwrapping,
   ``LaserScan`` with bin statuses and the lidar mount;
3. :class:`carslam.odometry.fusion.OdometryFusion` — gyro + Hall dead reckoning;
4. :class:`carslam.sensor.collate.OrderedMultiQueue` — a scan is released only once odometry
   up to its time has arrived, and then paired with ``fusion.pose_at(scan.t_s)``.

The "now" of every stage is the frame's timestamp in the log (the recording's clock), so an
offline run sees the same releases the car would.  Host frames (DRIVE_CMD, AUX_CMD,
HOST_HEARTBEAT) are counted and otherwise ignored.

Configuration: the ``can``, ``odometry`` and ``daemon`` sections of a
:class:`carslam.config.CarslamConfig`; without one, the defaults, with the lidar mount taken
from ``meta.json``'s ``lidar_mount`` ``[x_m, y_m, yaw_rad]`` when the recording states it.
A malformed ``can.log`` line is skipped and counted (``input_stats.log_errors``); a malformed
``meta.json`` / ``world.json`` / ``truth.csv`` is an :class:`~carslam.errors.InputError`.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from carslam.config import build, section_class
from carslam.errors import ConfigError, InputError
from carslam.io.inputs import with_index
from carslam.odometry.fusion import OdometryFusion
from carslam.sensor.can_source import CanSource
from carslam.sensor.collate import OrderedMultiQueue, Released
from carslam.sensor.types import LaserScan, OdometryPose
from firmware_protocol.frames import LidarScanHeader, Odometry, Stm32Status
from firmware_protocol.receiver import FrameEvent, FrameReceiver
from firmware_protocol.recording import Recording, RecordingError
from firmware_protocol.scan import ReassembledScan


def _section(config: Any, name: str) -> Any:
    if config is not None:
        return getattr(config, name)
    return build(section_class(name), {}, name)


def _mount_from_meta(can_cfg: Any, meta: dict[str, Any], where: Path) -> Any:
    mount = meta.get("lidar_mount")
    if mount is None:
        return can_cfg
    if (
        not isinstance(mount, list | tuple)
        or len(mount) != 3
        or not all(isinstance(v, int | float) and math.isfinite(v) for v in mount)
    ):
        raise InputError(f"{where}: lidar_mount must be [x_m, y_m, yaw_rad], got {mount!r}")
    values = {f.name: getattr(can_cfg, f.name) for f in dataclasses.fields(can_cfg)}
    values.update(
        lidar_mount_x_m=float(mount[0]),
        lidar_mount_y_m=float(mount[1]),
        lidar_mount_yaw_rad=float(mount[2]),
    )
    try:
        return build(type(can_cfg), values, "can")
    except ConfigError as exc:
        raise InputError(f"{where}: lidar_mount: {exc}") from None


class DriveInput:
    """A recorded drive as a :class:`carslam.io.inputs.MapInput`."""

    kind = "drive"

    def __init__(self, path: Path, config: Any = None) -> None:
        self.path = Path(path)
        try:
            self.recording = Recording.open(self.path)
        except RecordingError as exc:
            raise InputError(str(exc)) from None
        can_cfg = _section(config, "can")
        if config is None:
            can_cfg = _mount_from_meta(can_cfg, self.recording.meta, self.path / "meta.json")
        self.can_config = can_cfg
        self.odometry_config = _section(config, "odometry")
        self.odometry_timeout_s = float(_section(config, "daemon").odometry_timeout_s)
        self._stats: dict[str, Any] = {"format": "drive"}

    def count(self) -> int:
        """LIDAR_SCAN_HEADER frames in a candump ``can.log`` (0 if another format)."""
        log = self.recording.log_path
        if log.suffix.lower() != ".log":
            return 0
        pattern = re.compile(rb"\s%03X#" % LidarScanHeader.FRAME_ID, re.IGNORECASE)
        with log.open("rb") as fh:
            return sum(1 for line in fh if pattern.search(line))

    def __iter__(self) -> Iterator[tuple[LaserScan, OdometryPose]]:
        receiver = FrameReceiver(min_scan_fraction=self.can_config.min_scan_fraction)
        source = CanSource(self.can_config)
        fusion = OdometryFusion(self.odometry_config)
        queue = OrderedMultiQueue(timeout_s=self.odometry_timeout_s)
        queue.add_stream("odometry")
        queue.add_stream("scan", waits_for=("odometry",), capacity=1_000_000)
        counts = {"messages": 0, "host_frames": 0, "scans_released": 0, "scans_forced": 0}
        now = -math.inf

        def released(items: list[Released]) -> Iterator[tuple[LaserScan, OdometryPose]]:
            for r in items:
                if r.stream != "scan":
                    continue
                scan: LaserScan = with_index(r.item, counts["scans_released"])
                counts["scans_released"] += 1
                counts["scans_forced"] += int(r.forced)
                yield scan, fusion.pose_at(scan.t_s)

        def handle(event: Any) -> list[Released]:
            if isinstance(event, ReassembledScan):
                scan = source.scan(
                    scan_id=event.scan_id,
                    tick_ms=event.tick_ms,
                    period_s=event.period_s,
                    ranges_mm=event.ranges_mm,
                    missing=event.missing,
                    complete=event.complete,
                    host_rx_s=event.timestamp,
                )
                return queue.push("scan", scan.t_s, scan, now)
            if not isinstance(event, FrameEvent):
                return []
            frame, t_rx = event.frame, event.timestamp
            if isinstance(frame, Odometry):
                sample = source.odometry(
                    tick_ms=frame.tick_ms,
                    gyro_z_lsb=frame.gyro_z,
                    wheel_speed_cm_s=frame.wheel_speed,
                    pulses_left=frame.pulses_left,
                    pulses_right=frame.pulses_right,
                    reverse=bool(frame.reverse),
                    host_rx_s=t_rx,
                )
                if sample is None:
                    return []
                pose = fusion.update(sample)
                return queue.push("odometry", pose.t_s, pose, now)
            if isinstance(frame, Stm32Status):
                source.status(
                    state=int(frame.state),
                    fault_flags=int(frame.fault_flags),
                    battery_mv=frame.battery_mv,
                    imu_temp_degc=frame.imu_temp,
                    protocol_version=frame.protocol_version,
                    host_rx_s=t_rx,
                )
            else:
                counts["host_frames"] += 1
            return []

        try:
            for msg in self.recording.messages():
                counts["messages"] += 1
                if msg.timestamp and msg.timestamp > now:
                    now = float(msg.timestamp)
                for event in receiver.feed(msg):
                    yield from released(handle(event))
                yield from released(queue.pop_ready(now))
            for event in receiver.flush():
                yield from released(handle(event))
            yield from released(queue.flush())
        except RecordingError as exc:
            raise InputError(str(exc)) from None
        finally:
            self._stats = {
                "format": "drive",
                **counts,
                "log_errors": self.recording.errors.count,
                "log_problems": list(self.recording.errors.first),
                "malformed_lines": self.recording.errors.count,
                "receiver": receiver.stats.as_dict(),
                "can_source": source.counters.as_dict(),
                "odometry": fusion.counters.as_dict(),
                "collate": queue.stats(),
                "meta": {k: v for k, v in self.recording.meta.items() if k != "model_toml"},
            }

    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    @property
    def truth_path(self) -> Path | None:
        p = self.path / "truth.csv"
        return p if p.is_file() else None
