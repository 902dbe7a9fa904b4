"""Replaying a recorded drive through the daemon: what ``carslam replay`` does.

Feeds a recorded drive (docs/protocol.md, "Recorded data sets") through the very same
:class:`carslam.daemon.Daemon` that runs on the car, on a private ``virtual`` bus: the recorded
frames keep their timestamps (``preserve_timestamps``) and the daemon's clock is the newest frame
time (``data_clock``), so a replay sees the same tick mapping, collation and timeouts as the
car did.  The daemon is read-only (it never transmits) and teleop is off.

``--speed X`` plays X times real time (1 = as recorded); scans the SLAM worker cannot keep up
with are dropped and counted, as on the car.  ``--fast`` (the default) plays as fast as the
daemon takes the frames: the feeder waits for the SLAM worker, so no scan is dropped and the
result does not depend on the machine.  ``--serve`` binds the daemon's PUB socket there (and
ROUTER on PORT + 1, the transport's convention) so a viewer can watch while it plays.

``OUT`` receives exactly what ``carslam map`` writes (trajectory.csv, online.csv, map.pgm,
map.yaml, map.png, stats.json with the same keys), and stats.json also has the daemon's
counters: ``can`` (the receive statistics: frames, crc_errors, dlc_errors, duplicates,
counter_values_missing, lost_frames, unknown_ids, error_frames, stm32_resets, scans_complete,
scans_partial, scans_dropped, checksum_mismatches, ...), ``odometry``, ``collate``,
``tick_clock``, ``stm32``, ``daemon``; with a ``truth.csv`` in the recording, ``truth`` holds
the accuracy against it (:func:`carslam.evaluate.truth.evaluate_truth`).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from carslam.config import CarslamConfig, load_config, replace_sections
from carslam.errors import ConfigError, InputError

log = logging.getLogger(__name__)

_unique = itertools.count()
#: frames the feeder may be ahead of the daemon
WINDOW = 64


def router_for(pub_endpoint: str) -> str:
    """``tcp://HOST:PORT`` -> ``tcp://HOST:PORT+1`` (the transport's port convention)."""
    from carslam.transport.config import router_endpoint_for

    try:
        return router_endpoint_for(pub_endpoint)
    except ValueError as exc:
        raise ConfigError(f"--serve {pub_endpoint!r}: {exc}") from None


def replay_config(
    config: CarslamConfig,
    *,
    channel: str,
    serve: str | None,
    speed: float | None,
    meta: dict[str, Any],
    explicit_config: bool,
) -> CarslamConfig:
    """The daemon's config for a replay: virtual bus, listen-only, no periodic saves."""
    can_over: dict[str, Any] = {"interface": "virtual", "channel": channel, "listen_only": True}
    mount = meta.get("lidar_mount")
    if not explicit_config and isinstance(mount, list | tuple) and len(mount) == 3:
        can_over.update(
            lidar_mount_x_m=float(mount[0]),
            lidar_mount_y_m=float(mount[1]),
            lidar_mount_yaw_rad=float(mount[2]),
        )
    daemon_over: dict[str, Any] = {"save_period_s": 0.0, "warm_up_kernels": False}
    if speed is None:  # the feeder waits for SLAM: the queue never has to drop
        daemon_over["slam_queue_size"] = max(config.daemon.slam_queue_size, 16)
    transport_over: dict[str, Any] = {"teleop_enabled": False}
    if serve:
        transport_over.update(pub_endpoint=serve, router_endpoint=router_for(serve))
    return replace_sections(config, can=can_over, daemon=daemon_over, transport=transport_over)


def _consistency(
    path: Path, cfg: CarslamConfig, t_s: Any, trajectory: Any
) -> dict[str, Any] | None:
    """stats.json's ``"consistency"`` of a replay: the drive's scans (decoded again through
    the same gateway) at the trajectory's poses, matched by scan time."""
    from carslam.io.inputs import open_input
    from carslam.io.report import jsonable
    from carslam.mapping.offline import map_consistency

    row_of = {float(t): i for i, t in enumerate(np.asarray(t_s).tolist())}
    poses = np.asarray(trajectory, dtype=np.float64)

    def pairs() -> Any:
        for scan, _odom in open_input(path, drive_config=cfg):
            i = row_of.get(float(scan.t_s))
            if i is not None:
                yield scan, poses[i]

    return jsonable(map_consistency(pairs(), cfg.slam, len(row_of)), nonfinite_as_none=True)


async def replay_drive(
    path: Path,
    out: Path,
    config: CarslamConfig | None = None,
    *,
    speed: float | None = None,
    serve: str | None = None,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Replay ``path`` through the daemon; write OUT's files; return stats.json's content."""
    from carslam import jit
    from carslam.daemon import Daemon
    from carslam.io.mapfiles import write_map, write_map_png
    from carslam.io.report import KERNELS_MODULE, jsonable, peak_rss_mb
    from carslam.io.trajectory import write_trajectory_csv
    from carslam.progress import Progress
    from firmware_protocol.bus import open_bus
    from firmware_protocol.recording import Recording, RecordingError

    if speed is not None and not (speed > 0 and math.isfinite(speed)):
        raise ConfigError(f"--speed must be a positive number, got {speed}")
    try:
        rec = Recording.open(path)
    except RecordingError as exc:
        raise InputError(str(exc)) from None
    explicit = config is not None
    base = config if config is not None else load_config(None)
    channel = f"carslam-replay-{os.getpid()}-{next(_unique)}"
    cfg = replay_config(
        base, channel=channel, serve=serve, speed=speed, meta=rec.meta, explicit_config=explicit
    )
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    daemon_bus = open_bus("virtual", channel)
    feed_bus = open_bus("virtual", channel, preserve_timestamps=True)
    daemon = Daemon(
        cfg,
        bus=daemon_bus,
        data_clock=True,
        serve=serve is not None,
        state_dir=out,
        read_only=True,
        save_on_exit=False,
        notify=lambda **_kw: False,
    )
    task = asyncio.create_task(daemon.run(), name="daemon")
    sent = 0
    try:
        ready = asyncio.create_task(daemon.ready.wait())
        await asyncio.wait({ready, task}, return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            ready.cancel()
            await task  # raises the start-up error
            raise InputError("the daemon stopped before it was ready")
        total = _count_lines(rec.log_path)
        first_ts: float | None = None
        start = time.monotonic()
        with Progress(total, "replay", enabled=progress) as bar:
            for msg in rec.messages():
                if speed is not None:
                    if first_ts is None:
                        first_ts = float(msg.timestamp)
                    due = start + (float(msg.timestamp) - first_ts) / speed
                    delay = due - time.monotonic()
                    if delay > 0:
                        await asyncio.sleep(delay)
                feed_bus.send(msg)
                sent += 1
                bar.update()
                if sent - daemon.counters.frames_received > WINDOW or (
                    speed is None and daemon.slam_pending()
                ):
                    await _catch_up(daemon, sent, speed is None)
                elif sent % 16 == 0:
                    await asyncio.sleep(0)
            await _catch_up(daemon, sent, True, full=True)
        await daemon.drain(timeout_s=300.0)
        snap = await daemon.take_snapshot()
        stats = daemon.stats()
    finally:
        daemon.request_stop()
        try:
            await asyncio.wait_for(asyncio.shield(task), 60)
        finally:
            feed_bus.shutdown()
            daemon_bus.shutdown()

    records = daemon.records
    n = len(records)
    if n == 0:
        raise InputError(f"{path}: no laser scans reached the SLAM filter")
    write_trajectory_csv(out / "trajectory.csv", snap.t_s, snap.trajectory)
    write_trajectory_csv(out / "online.csv", snap.t_s, snap.online)
    if snap.occupancy is not None:
        write_map(out, snap.occupancy, snap.resolution_m, snap.origin_xy_m)
        write_map_png(
            out / "map.png",
            snap.occupancy,
            snap.resolution_m,
            snap.origin_xy_m,
            snap.trajectory[:, :2],
        )
    processed = [r for r in records if r.processed]
    cpu_s_total = float(sum(r.cpu_s for r in records))
    neffs = [r.neff for r in processed]
    doc: dict[str, Any] = {
        "scans": n,
        "processed_scans": len(processed),
        "particles": records[-1].n_particles,
        "cpu_s_total": cpu_s_total,
        "cpu_ms_per_processed_scan": 1000.0 * cpu_s_total / len(processed) if processed else None,
        "peak_rss_mb": peak_rss_mb(),
        "resamplings": sum(1 for r in records if r.resampled),
        "wall_s": time.perf_counter() - wall0,
        "seed": cfg.daemon.seed,
        "input": str(path),
        "input_kind": "drive",
        "input_stats": {
            "frames": sent,
            "log_errors": rec.errors.count,
            "log_errors_first": list(rec.errors.first),
        },
        "neff_min": min(neffs) if neffs else None,
        "neff_mean": float(np.mean(neffs)) if neffs else None,
        "map_cells": (
            [int(snap.occupancy.shape[1]), int(snap.occupancy.shape[0])]
            if snap.occupancy is not None
            else None
        ),
        "map_resolution_m": snap.resolution_m,
        "map_origin_xy_m": list(snap.origin_xy_m),
        "filter_stats": jsonable(snap.filter_stats, nonfinite_as_none=True),
        # the per-scan diagnostics (scans.csv) are `carslam map`'s: the daemon keeps no
        # per-scan filter figures
        "diagnostics": None,
        # the pose graph is `carslam map`'s offline step: the daemon does not run it
        "pose_graph": None,
        "slam_config": jsonable(cfg.slam, nonfinite_as_none=True),
        "kernel_backend": jit.backend(KERNELS_MODULE),
        "replay": {"speed": speed, "served": serve},
        **{k: jsonable(v, nonfinite_as_none=True) for k, v in stats.items()},
    }
    if rec.truth is not None and len(rec.truth):
        doc["truth"] = _truth_metrics(snap.t_s, snap.trajectory, rec.truth)
    # the relation-free map check (as `carslam map` does): the drive decoded again, each scan
    # at its final pose; off the event loop (the daemon has stopped, but the loop is ours)
    doc["consistency"] = await asyncio.to_thread(_consistency, path, cfg, snap.t_s, snap.trajectory)
    # the daemon's phases are not separated: the whole replay is one
    doc["peak_rss_mb_by_phase"] = {"replay": peak_rss_mb()}
    (out / "stats.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return doc


def _truth_metrics(t_s: Any, traj: Any, truth: Any) -> dict[str, Any]:
    from carslam.evaluate.truth import evaluate_truth
    from carslam.io.report import jsonable

    names = truth.dtype.names or ()
    if {"t", "x", "y", "yaw"} <= set(names):
        t_truth = np.asarray(truth["t"], dtype=np.float64)
        poses = np.column_stack([truth["x"], truth["y"], truth["yaw"]]).astype(np.float64)
    else:
        arr = np.asarray(truth, dtype=np.float64).reshape(-1, 4)
        t_truth, poses = arr[:, 0], arr[:, 1:]
    try:
        return jsonable(evaluate_truth(t_s, traj, t_truth, poses), nonfinite_as_none=True)
    except InputError as exc:
        return {"error": str(exc)}


async def _catch_up(daemon: Any, sent: int, wait_slam: bool, *, full: bool = False) -> None:
    """Wait until the daemon has taken the frames sent (and SLAM is idle, when asked)."""
    limit = 0 if full else WINDOW // 2
    while sent - daemon.counters.frames_received > limit or (wait_slam and daemon.slam_pending()):
        if daemon.stopped.is_set():
            raise InputError("the daemon stopped during the replay")
        await asyncio.sleep(0.001)


def _count_lines(path: Path) -> int:
    try:
        with open(path, "rb") as fh:
            return sum(1 for _ in fh)
    except OSError:
        return 1
