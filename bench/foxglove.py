"""Foxglove benchmark: the bridge's CPU at the daemon's full stream rate, and the MCAP export.

``bridge``
    A child process publishes with the daemon's own transport (:class:`StreamPublisher` and
    :class:`CommandServer` for snapshots) at the daemon's full rate: pose at 50 Hz, a 360-bin
    scan at 5.5 Hz (with NO_RETURN and MISSING bins), the map every second (1 s is the daemon's
    ``map_publish_period_s``) -- a 40 m x 40 m grid (800 x 800 cells) being explored along a
    loop, so the updates are deltas of dirty tiles with a keyframe every 5 s -- and diag at
    1 Hz, and the ``can`` topic (schema 1.1) at the bus's rate -- ODOMETRY 100 Hz, DRIVE_CMD
    50 Hz, STM32_STATUS and HOST_HEARTBEAT 10 Hz, in batches every 100 ms -- with the odometry
    pose on each pose.  Another child process is a Foxglove WebSocket client subscribed to every
    channel (the app with all panels open).  The bridge runs here; its CPU over the measured window
    (this process's CPU time, the SDK's WebSocket threads included) per wall second, after a
    warm-up.  Target: <= 10 % of one core.  Measured twice, side by side: first with what a
    schema-1.0 daemon sends (no ``can``, no odom keys; the baseline), then the full stream.
``export``
    ``carslam export`` of a 150 s simulator drive (office world, made once into a temporary
    folder), without and with its ``carslam map`` output (8 particles).  The figure judged is
    the export's CPU time (SDK threads included); the wall time is shown beside it (on a machine
    shared with other loads it also counts the time spent waiting for a core).  Target: <= 5 s.
``daemon can``
    What the ``can`` topic costs the daemon: the same 150 s drive's frames through the daemon's
    receive path (:class:`~carslam.odometry.gateway.Gateway`) as fast as possible, the batch
    flushed every 50 ms of drive time (the housekeeping cadence), side by side: without the
    topic, with it but nobody subscribed, and with a subscriber (a child process) -- this
    process's CPU time (libzmq's I/O thread included), and the difference per second of drive
    as a share of one core of this machine.

    python -m bench foxglove [--seconds 20] [--skip-bridge] [--skip-export] [--skip-can]
                             [--drive DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench._report import table, write_json

TARGET_BRIDGE_CORE = 0.10
TARGET_EXPORT_S = 5.0
DRIVE_S = 150.0
POSE_HZ, SCAN_HZ, MAP_PERIOD_S, DIAG_PERIOD_S = 50.0, 5.5, 1.0, 1.0
CAN_HZ = 170.0  # ODOMETRY 100 + DRIVE_CMD 50 + STM32_STATUS 10 + HOST_HEARTBEAT 10
MAP_SIDE = 800
REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- children


def publish(endpoint: str, seconds: float, with_can: bool = True) -> None:
    """The daemon's streams at full rate for ``seconds`` (child process); ``with_can``: the
    ``can`` topic and the pose's odom keys too (schema 1.1), else what a 1.0 daemon sends."""
    import zmq

    from carslam.config import build
    from carslam.sensor.types import LaserScan
    from carslam.transport.config import TransportConfig
    from carslam.transport.publisher import StreamPublisher
    from carslam.transport.server import CommandServer

    port = int(endpoint.rpartition(":")[2])
    cfg = build(
        TransportConfig,
        {"pub_endpoint": endpoint, "router_endpoint": f"tcp://127.0.0.1:{port + 1}"},
        "transport",
    )
    ctx: zmq.Context[Any] = zmq.Context()
    from carslam.transport.canstream import CanBatcher
    from firmware_protocol.frames import DriveCmd, HostHeartbeat, Odometry, Stm32Status

    pub = StreamPublisher(ctx, cfg)
    server = CommandServer(ctx, cfg, pub.map_snapshot)
    can = CanBatcher(pub)
    rng = np.random.default_rng(1)
    grid = np.full((MAP_SIDE, MAP_SIDE), -1, dtype=np.int8)
    res = 0.05
    angles = np.arange(360) * (2 * math.pi / 360)

    async def serve() -> None:
        async for _cmd in server:
            pass

    async def run() -> None:
        task = asyncio.create_task(serve())
        t0 = time.time()
        start = time.monotonic()
        n = 0
        next_scan = next_map = next_diag = 0.0
        while (now := time.monotonic() - start) < seconds:
            t = t0 + n / POSE_HZ  # the car's time: exactly 50 Hz (never rate-limited)
            a = 0.1 * now
            x, y, yaw = 10.0 * math.cos(a), 10.0 * math.sin(a), a + math.pi / 2
            odom = (x, y, yaw) if with_can else None
            pub.publish_pose(t, x, y, yaw, v_m_s=1.0, yaw_rate_rad_s=0.1, odom=odom)
            for k in (
                (0, 1) if with_can else ()
            ):  # the bus at its rate: ODOMETRY 100 Hz, DRIVE_CMD 50 Hz...
                tick = (20 * n + 10 * k) % 2048
                can.add(t + 0.01 * k, Odometry(gyro_z=13, wheel_speed=100, tick_ms=tick))
            if with_can:
                can.add(t, DriveCmd(throttle=20, steering=-5, enable=1, counter=n % 16))
            if n % 5 == 0 and with_can:
                can.add(t, Stm32Status(state=2, battery_mv=7400, counter=(n // 5) % 16))
                can.add(t, HostHeartbeat(counter=(n // 5) % 16))
            can.flush()
            if now >= next_scan:
                next_scan += 1.0 / SCAN_HZ
                status = rng.choice([0, 1, 2], size=360, p=[0.9, 0.08, 0.02]).astype(np.uint8)
                scan = LaserScan(
                    t_s=t,
                    ranges_m=rng.uniform(0.2, 8.0, 360),
                    status=status,
                    angle_min_rad=0.0,
                    angle_increment_rad=float(angles[1]),
                    range_min_m=0.15,
                    range_max_m=12.0,
                    mount=(0.1, 0.0, 0.0),
                )
                pub.publish_scan(scan, (x, y, yaw))
            if now >= next_map:
                next_map += MAP_PERIOD_S
                r0 = int((y + 20.0) / res) - 60
                c0 = int((x + 20.0) / res) - 60
                patch = rng.choice([0, 100], size=(120, 120), p=[0.9, 0.1]).astype(np.int8)
                grid[max(r0, 0) : r0 + 120, max(c0, 0) : c0 + 120] = patch[
                    max(-r0, 0) :, max(-c0, 0) :
                ][: MAP_SIDE - max(r0, 0), : MAP_SIDE - max(c0, 0)]
                pub.publish_map(grid, (-20.0, -20.0), res)
            if now >= next_diag:
                next_diag += DIAG_PERIOD_S
                pub.publish_diag(
                    {
                        "cpu_pct": 40.0,
                        "slam": {"particles": 30, "neff": 12.5 + math.sin(now)},
                        "can": {"frames": n, "crc_errors": 0},
                        "stm32": {"state": "DRIVING", "battery_mv": 7400},
                    }
                )
            n += 1
            await asyncio.sleep(max(0.0, start + n / POSE_HZ - time.monotonic()))
        task.cancel()
        print(json.dumps({"published": dict(pub.stats)}), file=sys.stderr)

    try:
        asyncio.run(run())
    finally:
        server.close()
        pub.close()
        ctx.term()


def subscribe(url: str, seconds: float) -> None:
    """A Foxglove WebSocket client subscribed to everything; prints message counts (child)."""
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    counts: dict[str, int] = {}
    topics: dict[int, str] = {}
    subs: dict[int, int] = {}
    protocols = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]
    with connect(url, subprotocols=protocols, max_size=None) as ws:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                data = ws.recv(timeout=left)
            except TimeoutError:
                break
            if isinstance(data, str):
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        topics[ch["id"]] = ch["topic"]
                        subs[len(subs) + 1] = ch["id"]
                        new.append({"id": len(subs), "channelId": ch["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif data[0] == 1:
                sid = int.from_bytes(data[1:5], "little")
                topic = topics.get(subs.get(sid, -1), "?")
                counts[topic] = counts.get(topic, 0) + 1
    print(json.dumps(counts))


# --------------------------------------------------------------------------- measurements


def bench_bridge(seconds: float, with_can: bool = True) -> dict[str, Any]:
    from carslam.foxglove.bridge import Bridge
    from carslam.transport.config import free_port_pair

    port = free_port_pair()
    endpoint = f"tcp://127.0.0.1:{port}"
    warm = 3.0
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    publisher = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.foxglove",
            "--publish",
            endpoint,
            str(seconds + warm + 3),
            *(() if with_can else ("--no-can",)),
        ],
        cwd=REPO,
        env=env,
    )
    bridge = Bridge(endpoint, listen="127.0.0.1:0")
    stop = threading.Event()
    runner = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
    runner.start()
    client = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.foxglove",
            "--subscribe",
            f"ws://127.0.0.1:{bridge.port}",
            str(seconds + warm + 1),
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(warm)
        before = dict(bridge.stats)
        cpu0, wall0 = time.process_time(), time.monotonic()
        time.sleep(seconds)
        cpu1, wall1 = time.process_time(), time.monotonic()
        after = dict(bridge.stats)
        out, _ = client.communicate(timeout=seconds + 30)
    finally:
        stop.set()
        runner.join(10)
        bridge.close()
        publisher.wait(30)
    received = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    wall = wall1 - wall0
    core = (cpu1 - cpu0) / wall
    rate = {
        k: (after.get(k, 0) - before.get(k, 0)) / wall
        for k in ("poses", "scans", "diags", "can_frames")
    }
    return {
        "case": "bridge" if with_can else "bridge, 1.0 stream (baseline)",
        "seconds": round(wall, 1),
        "pose_hz": round(rate["poses"], 1),
        "scan_hz": round(rate["scans"], 2),
        "maps_per_s": round((after.get("maps_sent", 0) - before.get("maps_sent", 0)) / wall, 2),
        "can_frames_hz": round(rate["can_frames"], 1),
        "map_cells": MAP_SIDE * MAP_SIDE,
        "cpu_core": round(core, 4),
        "target_core": TARGET_BRIDGE_CORE,
        "ws_messages": sum(received.values()),
        "missed_scan": int(bridge.client.stats.get("missed_scan", 0)),
        "ok": core <= TARGET_BRIDGE_CORE
        and rate["poses"] > 0.9 * POSE_HZ
        and (not with_can or rate["can_frames"] > 0.9 * CAN_HZ),
    }


def can_subscriber(endpoint: str, seconds: float) -> None:
    """A client subscribed to the daemon's can topic alone; prints the frames it got (child)."""
    import zmq

    from carslam.transport import schema

    ctx: zmq.Context[Any] = zmq.Context()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, schema.topic_prefix("can"))
    sock.connect(endpoint)
    frames = batches = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if sock.poll(100):
            msg = schema.decode_pub(sock.recv(), max_bytes=64 << 20)
            assert isinstance(msg, schema.CanMsg)
            batches += 1
            frames += len(msg)
    print(json.dumps({"batches": batches, "frames": frames}))
    sock.close(0)
    ctx.term()


def bench_daemon_can(drive: Path) -> list[dict[str, Any]]:
    """The daemon's receive path over ``drive`` without / with the can topic (see the module
    docstring)."""
    import zmq

    from carslam.config import build, section_class
    from carslam.odometry.gateway import Gateway
    from carslam.transport.canstream import CanBatcher
    from carslam.transport.config import TransportConfig
    from carslam.transport.publisher import StreamPublisher
    from firmware_protocol.recording import Recording

    messages = list(Recording.open(drive).messages())
    span = float(messages[-1].timestamp - messages[0].timestamp)
    can_cfg = build(section_class("can"), {}, "can")
    odo_cfg = build(section_class("odometry"), {}, "odometry")
    ctx: zmq.Context[Any] = zmq.Context()
    cfg = build(TransportConfig, {"pub_endpoint": "tcp://127.0.0.1:*"}, "transport")
    pub = StreamPublisher(ctx, cfg)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    rows: list[dict[str, Any]] = []
    base_cpu = None
    for case in ("no can topic", "can, not subscribed", "can, subscribed"):
        child = None
        if case == "can, subscribed":
            child = subprocess.Popen(
                [sys.executable, "-m", "bench.foxglove", "--can-subscribe", pub.endpoint, "600"],
                cwd=REPO,
                env=env,
                stdout=subprocess.DEVNULL,
            )
            end = time.monotonic() + 30
            while not pub.subscribed("can") and time.monotonic() < end:
                time.sleep(0.05)
        gw = Gateway(can_cfg, odo_cfg)
        batcher = None
        if case != "no can topic":
            batcher = CanBatcher(pub, period_s=0.1)
            gw.frame_sink = batcher.add
        sent0, frames0 = pub.stats["sent_can"], pub.stats["can_frames"]
        next_flush = -math.inf
        cpu0 = time.process_time()
        for msg in messages:
            now = max(gw.newest_frame_s, float(msg.timestamp))
            gw.feed(msg, now)
            if batcher is not None and now >= next_flush:
                next_flush = now + 0.05  # the housekeeping loop's cadence
                batcher.flush(now)
        cpu = time.process_time() - cpu0
        if batcher is not None:
            batcher.flush(math.inf)
        if child is not None:  # the publisher's counters say what went out
            child.terminate()
            child.wait(30)
        base_cpu = cpu if base_cpu is None else base_cpu
        rows.append(
            {
                "case": case,
                "drive_s": round(span, 1),
                "frames": len(messages),
                "can_batches_sent": pub.stats["sent_can"] - sent0,
                "can_frames": pub.stats["can_frames"] - frames0,
                "cpu_s": round(cpu, 3),
                "extra_cpu_s": round(cpu - base_cpu, 3),
                "extra_core_pct": round(100.0 * (cpu - base_cpu) / span, 3),
            }
        )
    pub.close()
    ctx.term()
    return rows


def make_drive(folder: Path) -> Path:
    from carslam.sim.drives import load_drive
    from carslam.sim.model import CarModel
    from carslam.sim.runner import run_offline
    from carslam.sim.world import load_world

    if (folder / "can.log").is_file():
        return folder
    model = CarModel()
    run_offline(
        load_world("office"),
        model,
        load_drive("office", model.car),
        seed=1,
        duration_s=DRIVE_S,
        out_dir=folder,
        progress=False,
    )
    return folder


def bench_export(drive: Path, tmp: Path) -> list[dict[str, Any]]:
    from carslam.cli import main
    from carslam.foxglove.export import export_drive

    map_dir = tmp / "map"
    if not (map_dir / "trajectory.csv").is_file():
        cfg = tmp / "slam.toml"
        cfg.write_text("[slam]\nparticles = 8\nparticles_min = 2\nparticles_max = 16\n")
        rc = main(["map", str(drive), "--out", str(map_dir), "--config", str(cfg), "--no-progress"])
        if rc != 0:
            raise RuntimeError("carslam map failed")
    export_drive(drive, tmp / "warm.mcap")  # imports and the first-use caches, not timed
    rows = []
    for label, m in (("export", None), ("export --map", map_dir)):
        r = export_drive(drive, tmp / "out.mcap", map_dir=m)
        span = (r.end_s or 0.0) - (r.start_s or 0.0)
        rows.append(
            {
                "case": label,
                "drive_s": round(span, 1),
                "frames": r.frames_read,
                "messages": sum(r.topics.values()),
                "mcap_mb": round((tmp / "out.mcap").stat().st_size / 1e6, 2),
                "cpu_s": round(r.cpu_s, 3),
                "wall_s": round(r.wall_s, 3),
                "target_s": TARGET_EXPORT_S,
                "ok": r.cpu_s <= TARGET_EXPORT_S,
            }
        )
    return rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench foxglove", description=__doc__)
    ap.add_argument("--seconds", type=float, default=20.0, help="bridge measuring window")
    ap.add_argument("--skip-bridge", action="store_true")
    ap.add_argument("--skip-export", action="store_true")
    ap.add_argument("--drive", type=Path, help="a 150 s drive folder to reuse (made if empty)")
    ap.add_argument("--publish", nargs=2, metavar=("ENDPOINT", "SECONDS"), help=argparse.SUPPRESS)
    ap.add_argument("--subscribe", nargs=2, metavar=("URL", "SECONDS"), help=argparse.SUPPRESS)
    ap.add_argument("--can-subscribe", nargs=2, metavar=("EP", "SECONDS"), help=argparse.SUPPRESS)
    ap.add_argument("--skip-can", action="store_true", help="skip the daemon's can-topic cost")
    ap.add_argument("--no-can", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.can_subscribe:
        can_subscriber(args.can_subscribe[0], float(args.can_subscribe[1]))
        return 0
    if args.publish:
        publish(args.publish[0], float(args.publish[1]), with_can=not args.no_can)
        return 0
    if args.subscribe:
        subscribe(args.subscribe[0], float(args.subscribe[1]))
        return 0
    bridge_rows: list[dict[str, Any]] = []
    export_rows: list[dict[str, Any]] = []
    can_rows: list[dict[str, Any]] = []
    if not args.skip_bridge:
        bridge_rows.append(bench_bridge(args.seconds, with_can=False))  # side by side
        bridge_rows.append(bench_bridge(args.seconds))
        print(table(bridge_rows))
    if not (args.skip_export and args.skip_can):
        with tempfile.TemporaryDirectory() as tmp:
            drive = make_drive(args.drive or Path(tmp) / "drive")
            if not args.skip_export:
                export_rows = bench_export(drive, Path(tmp))
                print(table(export_rows))
            if not args.skip_can:
                can_rows = bench_daemon_can(drive)
                print(table(can_rows))
    load = os.getloadavg()[0]
    path = write_json(
        "foxglove",
        {
            "target_bridge_core": TARGET_BRIDGE_CORE,
            "target_export_s": TARGET_EXPORT_S,
            "load_average_1min": load,
            "bridge": bridge_rows,
            "export": export_rows,
            "daemon_can": can_rows,
        },
    )
    # the baseline row is for comparison (side by side): the targets are the full stream's
    ok = all(r["ok"] for r in bridge_rows[1:] + export_rows)
    print(f"load average {load:.1f}; {'all targets met' if ok else 'TARGET MISSED'}; {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
