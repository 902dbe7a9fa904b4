"""A recorded drive folder as SLAM input, decoded through the daemon's own pipeline.

The folder (docs/protocol.md, "Recorded data sets") holds ``can.log`` (every frame of both
sides of the bus) and optionally ``meta.json``, ``world.json`` and ``truth.csv``.  The frames go,
in file order, through :class:`carslam.odometry.gateway.Gateway`, the receive path the daemon
itself runs:

1. :class:`firmware_protocol.receiver.FrameReceiver` — decode, E2E checks, scan reassembly;
2. :class:`carslam.sensor.can_source.CanSource` — tick -> host clock, pulse unwrapping,
   ``LaserScan`` with bin statuses and the lidar mount;
3. :class:`carslam.odometry.fusion.OdometryFusion` — gyro + Hall dead reckoning;
4. :class:`carslam.sensor.collate.OrderedMultiQueue` — a scan is released only once odometry
   up to its time has arrived, and then paired with ``fusion.pose_at(scan.t_s)``.

"Now" is the newest frame timestamp of the log (the recording's clock), so an offline run sees
the same releases the car would (with the daemon's ``scan_queue_size`` and
``odometry_timeout_s``).  Host frames (DRIVE_CMD, AUX_CMD, HOST_HEARTBEAT) are counted.

Configuration: the ``can``, ``odometry`` and ``daemon`` sections of a
:class:`carslam.config.CarslamConfig`; without one, the defaults, with the lidar mount taken
from ``meta.json``'s ``lidar_mount`` ``[x_m, y_m, yaw_rad]`` when the recording states it.
A malformed ``can.log`` line is skipped and counted (``input_stats.log_errors``); a malformed
``meta.json`` / ``world.json`` / ``truth.csv`` is an :class:`~carslam.errors.InputError`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from carslam.config import CarslamConfig, build, with_values
from carslam.daemon_config import DaemonConfig
from carslam.errors import ConfigError, InputError
from carslam.odometry.config import OdometryConfig
from carslam.odometry.gateway import Gateway
from carslam.sensor.config import CanConfig
from carslam.sensor.types import LaserScan, OdometryPose
from firmware_protocol.frames import LidarScanHeader
from firmware_protocol.recording import Recording, RecordingError


def _mount_from_meta(can_cfg: CanConfig, meta: dict[str, Any], where: Path) -> CanConfig:
    mount = meta.get("lidar_mount")
    if mount is None:
        return can_cfg
    if (
        not isinstance(mount, list | tuple)
        or len(mount) != 3
        or not all(isinstance(v, int | float) and math.isfinite(v) for v in mount)
    ):
        raise InputError(f"{where}: lidar_mount must be [x_m, y_m, yaw_rad], got {mount!r}")
    values = {
        "lidar_mount_x_m": float(mount[0]),
        "lidar_mount_y_m": float(mount[1]),
        "lidar_mount_yaw_rad": float(mount[2]),
    }
    try:
        return with_values(can_cfg, "can", values)
    except ConfigError as exc:
        raise InputError(f"{where}: lidar_mount: {exc}") from None


class DriveInput:
    """A recorded drive as a :class:`carslam.io.inputs.MapInput`."""

    kind = "drive"

    def __init__(self, path: Path, config: CarslamConfig | None = None) -> None:
        self.path = Path(path)
        try:
            self.recording = Recording.open(self.path)
        except RecordingError as exc:
            raise InputError(str(exc)) from None
        if config is None:  # the defaults, with the lidar mount the recording states
            can_cfg = _mount_from_meta(
                build(CanConfig, {}, "can"), self.recording.meta, self.path / "meta.json"
            )
            odometry_cfg = build(OdometryConfig, {}, "odometry")
            daemon = build(DaemonConfig, {}, "daemon")
        else:
            can_cfg, odometry_cfg, daemon = config.can, config.odometry, config.daemon
        self.can_config = can_cfg
        self.odometry_config = odometry_cfg
        self.odometry_timeout_s = float(daemon.odometry_timeout_s)
        self.scan_queue_size = int(daemon.scan_queue_size)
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
        gateway = Gateway(
            self.can_config,
            self.odometry_config,
            scan_queue_size=self.scan_queue_size,
            odometry_timeout_s=self.odometry_timeout_s,
        )
        index = 0
        try:
            for msg in self.recording.messages():
                now_s = max(gateway.newest_frame_s, float(msg.timestamp or 0.0))
                _, ready = gateway.feed(msg, now_s)
                for scan, odom in ready:
                    yield scan.with_index(index), odom
                    index += 1
            for scan, odom in gateway.finish():
                yield scan.with_index(index), odom
                index += 1
        except RecordingError as exc:
            raise InputError(str(exc)) from None
        finally:
            self._stats = {
                "format": "drive",
                "scans": index,
                "log_errors": self.recording.errors.count,
                "log_problems": list(self.recording.errors.first),
                "malformed_lines": self.recording.errors.count,
                **gateway.stats(),
                "meta": {k: v for k, v in self.recording.meta.items() if k != "model_toml"},
            }

    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    @property
    def truth_path(self) -> Path | None:
        p = self.path / "truth.csv"
        return p if p.is_file() else None
