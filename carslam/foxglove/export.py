"""A recorded drive (and optionally its ``carslam map`` / ``carslam replay`` output) as one MCAP.

:func:`export_drive` reads ``can.log`` through the daemon's own receive path
(:class:`carslam.odometry.gateway.Gateway`: decode, E2E, scan reassembly, tick clock, odometry
fusion, collation), so the file holds what the daemon saw, on the drive's own time line:

- ``/can/<FRAME>`` every decoded, E2E-valid frame (LIDAR_SEGMENTs travel as ``/scan``);
- ``/odom`` the fused odometry pose (100 Hz), ``/tf`` ``odom -> base_link -> laser`` with it,
  and ``map -> odom`` once a SLAM pose is known (``--map``);
- ``/scan`` every scan released to SLAM;
- ``/diagnostics`` once per second of the drive: the receive, odometry and STM32 counters as
  the daemon's diag has them (``can``, ``gateway``, ``stm32``, ``source``, ``tick_clock``,
  ``odometry``, ``collate``);
- with ``map_dir``: ``/map`` (the final map, stamped at the drive's start so it shows while
  scrubbing), ``/path`` (trajectory.csv so far, at each of its poses) and ``/pose`` (the SLAM pose
  of the last scan moved by the odometry since, at ``transport.pose_rate_hz``, as the daemon
  streams it);
- simulator drives: ``/truth`` (truth.csv, in ``world``), ``/world`` (the walls, SceneUpdate)
  and ``/tf_static`` ``world -> map`` (the truth anchored at the first pose).

A damaged log exports what is good: malformed lines are skipped (``log_errors``), frames failing
the E2E checks are not exported (the receiver's counters say how many and why), and the report
(:class:`ExportReport`, also written into the MCAP as metadata ``carslam.export``) lists it all.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError
from carslam.foxglove import require_sdk
from carslam.foxglove.convert import (
    MAP,
    SE2,
    WORLD,
    TopicWriter,
    compose,
    invert,
    transform,
)
from carslam.foxglove.convert import pose as pose_of

DIAG_PERIOD_S = 1.0
#: /pose at most this often, as the daemon streams it (``transport.pose_rate_hz``)
POSE_RATE_HZ = 50.0


@dataclass
class ExportReport:
    """What went into the MCAP and what was skipped."""

    out: str
    frames_read: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, Any] = field(default_factory=dict)
    log_errors_first: list[str] = field(default_factory=list)
    start_s: float | None = None
    end_s: float | None = None
    wall_s: float = 0.0
    cpu_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _truth_at(truth: npt.NDArray[Any], t_s: float) -> SE2 | None:
    t = np.asarray(truth["t"], dtype=np.float64)
    if t.size == 0:
        return None
    i = int(np.clip(np.searchsorted(t, t_s), 0, t.size - 1))
    return (float(truth["x"][i]), float(truth["y"][i]), float(truth["yaw"][i]))


def _load_map_dir(map_dir: Path) -> tuple[Any, Any, npt.NDArray[np.float64], npt.NDArray[Any]]:
    from carslam.io.mapfiles import load_map
    from carslam.io.trajectory import read_trajectory_csv

    if not map_dir.is_dir():
        raise InputError(f"--map {map_dir}: no such folder (the OUT of carslam map / replay)")
    t, poses = read_trajectory_csv(map_dir / "trajectory.csv")
    occ = meta = None
    if (map_dir / "map.yaml").is_file():
        occ, meta = load_map(map_dir / "map.yaml")
    return occ, meta, t, poses


def export_drive(
    drive: Path,
    out: Path,
    *,
    map_dir: Path | None = None,
    config: Any = None,
    progress: Callable[[int], None] | None = None,
) -> ExportReport:
    """Write ``drive`` (a recorded drive folder) to the MCAP file ``out``; see the module doc."""
    fg = require_sdk()
    from carslam.foxglove.canframes import CanFrames
    from carslam.io.drive import DriveInput
    from firmware_protocol.recording import RecordingError

    wall0, cpu0 = time.perf_counter(), time.process_time()
    drive = Path(drive)
    inp = DriveInput(drive, config)  # the recording, with the lidar mount of meta.json
    rec = inp.recording
    occ = meta = None
    traj_t = np.zeros(0)
    traj = np.zeros((0, 3))
    if map_dir is not None:
        occ, meta, traj_t, traj = _load_map_dir(Path(map_dir))
    traj_index = {float(t): i for i, t in enumerate(traj_t.tolist())}
    traj_poses = [pose_of((float(x), float(y), float(yaw))) for x, y, yaw in traj.tolist()]

    cfg = inp.can_config
    mount: SE2 = (
        float(cfg.lidar_mount_x_m),
        float(cfg.lidar_mount_y_m),
        float(cfg.lidar_mount_yaw_rad),
    )

    pose_rate_hz = float(config.transport.pose_rate_hz) if config is not None else POSE_RATE_HZ
    pose_interval_s = 0.999 / pose_rate_hz

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    report = ExportReport(out=str(out))
    ctx = fg.Context()
    writer = fg.open_mcap(tmp, allow_overwrite=True, context=ctx)
    topics = TopicWriter(ctx)
    frames = CanFrames(
        topics,
        inp.can_config,
        inp.odometry_config,
        scan_queue_size=inp.scan_queue_size,
        odometry_timeout_s=inp.odometry_timeout_s,
    )
    gw = frames.gateway
    static_ch = fg.channels.FrameTransformsChannel("/tf_static", context=ctx)
    state: dict[str, Any] = {
        "started": False,
        "anchor": None,  # (slam map pose, odometry pose) of the last scan with a SLAM pose
        "next_diag": -math.inf,
        "path_n": 0,
        "last_pose_t": -math.inf,
        "scans_unmatched": 0,
    }

    def start(t_s: float, odom: SE2) -> None:
        state["started"] = True
        report.start_s = t_s
        if occ is not None and meta is not None:
            topics.map(t_s, occ, (meta.origin[0], meta.origin[1]), meta.resolution_m)
        if rec.world is not None:
            topics.walls(t_s, rec.world.get("walls", []))
        anchor = _truth_at(rec.truth, t_s) if rec.truth is not None else None
        if anchor is not None:
            world_map = compose(anchor, invert(odom))
            msg = fg.messages.FrameTransforms(transforms=[transform(t_s, WORLD, MAP, world_map)])
            static_ch.log(msg, log_time=topics._time("/tf_static", t_s))

    def on_pose(p: Any) -> None:
        odom = (p.x_m, p.y_m, p.yaw_rad)
        if not state["started"]:
            start(p.t_s, odom)
        anchor = state["anchor"]
        map_pose = None
        if anchor is not None:
            map_pose = compose(anchor[0], compose(invert(anchor[1]), odom))
            last = state["last_pose_t"]
            if not last <= p.t_s < last + pose_interval_s:  # the daemon's pose_rate_hz
                state["last_pose_t"] = p.t_s
                topics.pose(p.t_s, map_pose, MAP)
        topics.tf(p.t_s, map_pose, odom, mount)
        topics.odom(p.t_s, odom, p.v_m_s, p.yaw_rate_rad_s)
        report.end_s = p.t_s
        if p.t_s >= state["next_diag"]:
            state["next_diag"] = p.t_s + DIAG_PERIOD_S
            topics.diagnostics(p.t_s, gw.stats())

    def on_pair(scan: Any, odom_pose: Any) -> None:
        if not state["started"]:  # a log without odometry before its first scan
            start(scan.t_s, (odom_pose.x_m, odom_pose.y_m, odom_pose.yaw_rad))
        topics.scan(scan)
        k = traj_index.get(float(scan.t_s))
        if k is None:
            if traj_index:
                state["scans_unmatched"] += 1
            return
        slam = (float(traj[k, 0]), float(traj[k, 1]), float(traj[k, 2]))
        state["anchor"] = (slam, (odom_pose.x_m, odom_pose.y_m, odom_pose.yaw_rad))
        topics.path_of(float(traj_t[k]), traj_poses[: k + 1])
        state["path_n"] += 1

    try:
        try:
            n = 0
            for msg in rec.messages():
                n += 1
                poses, pairs = frames.feed(msg)
                for p in poses:
                    on_pose(p)
                for scan, odom_pose in pairs:
                    on_pair(scan, odom_pose)
                if progress is not None and n % 4096 == 0:
                    progress(n)
            for scan, odom_pose in frames.finish():
                on_pair(scan, odom_pose)
        except RecordingError as exc:
            raise InputError(str(exc)) from None
        report.frames_read = n
        if rec.truth is not None:
            for row in rec.truth:
                topics.truth(float(row["t"]), (float(row["x"]), float(row["y"]), float(row["yaw"])))
        stats = gw.stats()
        can = stats["can"]
        report.topics = dict(sorted(topics.counts.items()))
        report.skipped = {
            "log_lines": rec.errors.count,
            **{
                k: int(can.get(k, 0))
                for k in (
                    "crc_errors",
                    "dlc_errors",
                    "duplicates",
                    "unknown_ids",
                    "malformed_frames",
                    "error_frames",
                    "lost_frames",
                    "scans_dropped",
                    "scans_partial",
                )
                if k in can
            },
            "odometry_out_of_order": int(stats["source"].get("odometry_out_of_order", 0)),
            "trajectory_poses_unmatched": max(0, len(traj_t) - state["path_n"]),
            "scans_without_slam_pose": state["scans_unmatched"],
            "reordered": {k[10:]: v for k, v in topics.stats.items() if k.startswith("reordered")},
        }
        report.log_errors_first = list(rec.errors.first)
        report.wall_s = time.perf_counter() - wall0
        writer.write_metadata(
            "carslam.export",
            {
                "drive": str(drive),
                "map": "" if map_dir is None else str(map_dir),
                "report": json.dumps(report.as_dict()),
            },
        )
        topics.close()
        static_ch.close()
        writer.close()
        os.replace(tmp, out)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    report.wall_s = time.perf_counter() - wall0
    report.cpu_s = time.process_time() - cpu0
    return report
