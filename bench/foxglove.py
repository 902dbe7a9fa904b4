"""Foxglove benchmark: the bridge's CPU at the daemon's full stream rate, and the MCAP export.

``bridge``
    A child process publishes with the daemon's own transport (:class:`StreamPublisher` and
    :class:`CommandServer` for snapshots) at the daemon's full rate: pose at 50 Hz, a 360-bin
    scan at 5.5 Hz (with NO_RETURN and MISSING bins), the map every second (1 s is the daemon's
    ``map_publish_period_s``) -- a 40 m x 40 m grid (800 x 800 cells) being explored along a
    loop, so the updates are deltas of dirty tiles with a keyframe every 5 s -- and diag at
    1 Hz.  Another child process is a Foxglove WebSocket client subscribed to every channel
    (the app with all panels open).  The bridge runs here; its CPU over the measured window
    (this process's CPU time, the SDK's WebSocket threads included) per wall second, after a
    warm-up.  Target: <= 10 % of one core.
``export``
    ``carslam export`` of a 150 s simulator drive (office world, made once into a temporary
    folder), without and with its ``carslam map`` output (8 particles).  The figure judged is
    the export's CPU time (SDK threads included); the wall time is shown beside it (on a machine
    shared with other loads it also counts the time spent waiting for a core).  Target: <= 5 s.

    python -m bench foxglove [--seconds 20] [--skip-bridge] [--skip-export] [--drive DIR]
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
MAP_SIDE = 800
REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- children


def publish(endpoint: str, seconds: float) -> None:
    """The daemon's streams at full rate for ``seconds`` (child process)."""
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
    pub = StreamPublisher(ctx, cfg)
    server = CommandServer(ctx, cfg, pub.map_snapshot)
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
            pub.publish_pose(t, x, y, yaw, v_m_s=1.0, yaw_rate_rad_s=0.1)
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


def bench_bridge(seconds: float) -> dict[str, Any]:
    from carslam.foxglove.bridge import Bridge
    from carslam.transport.config import free_port_pair

    port = free_port_pair()
    endpoint = f"tcp://127.0.0.1:{port}"
    warm = 3.0
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    publisher = subprocess.Popen(
        [sys.executable, "-m", "bench.foxglove", "--publish", endpoint, str(seconds + warm + 3)],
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
    rate = {k: (after.get(k, 0) - before.get(k, 0)) / wall for k in ("poses", "scans", "diags")}
    return {
        "case": "bridge",
        "seconds": round(wall, 1),
        "pose_hz": round(rate["poses"], 1),
        "scan_hz": round(rate["scans"], 2),
        "maps_per_s": round((after.get("maps_sent", 0) - before.get("maps_sent", 0)) / wall, 2),
        "map_cells": MAP_SIDE * MAP_SIDE,
        "cpu_core": round(core, 4),
        "target_core": TARGET_BRIDGE_CORE,
        "ws_messages": sum(received.values()),
        "missed_scan": int(bridge.client.stats.get("missed_scan", 0)),
        "ok": core <= TARGET_BRIDGE_CORE and rate["poses"] > 0.9 * POSE_HZ,
    }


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
    args = ap.parse_args(argv)
    if args.publish:
        publish(args.publish[0], float(args.publish[1]))
        return 0
    if args.subscribe:
        subscribe(args.subscribe[0], float(args.subscribe[1]))
        return 0
    bridge_rows: list[dict[str, Any]] = []
    export_rows: list[dict[str, Any]] = []
    if not args.skip_bridge:
        bridge_rows.append(bench_bridge(args.seconds))
        print(table(bridge_rows))
    if not args.skip_export:
        with tempfile.TemporaryDirectory() as tmp:
            drive = make_drive(args.drive or Path(tmp) / "drive")
            export_rows = bench_export(drive, Path(tmp))
        print(table(export_rows))
    load = os.getloadavg()[0]
    path = write_json(
        "foxglove",
        {
            "target_bridge_core": TARGET_BRIDGE_CORE,
            "target_export_s": TARGET_EXPORT_S,
            "load_average_1min": load,
            "bridge": bridge_rows,
            "export": export_rows,
        },
    )
    ok = all(r["ok"] for r in bridge_rows + export_rows)
    print(f"load average {load:.1f}; {'all targets met' if ok else 'TARGET MISSED'}; {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
