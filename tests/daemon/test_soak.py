"""Soak: a daemon fed a simulated hour of driving, faster than real time, under subscription
churn on its PUB socket, stays within a stated RSS bound.

The scans (a square room seen from a circle drive, 5.5 Hz) go straight into the daemon's SLAM
worker and the poses (50 Hz) onto its pose stream -- the CAN path has its own tests; what is
soaked here is what grows per scan and per subscriber: the per-scan records, the publisher's
subscriptions, the map stream.  A subscriber process meanwhile subscribes and unsubscribes
known and junk topics and reconnects, all the time.

Bound: after the first simulated 6 minutes (the map is built, the allocators warm), RSS grows
less than :data:`RSS_GROWTH_BOUND_MIB` over the remaining 54 minutes.  (The unbounded per-scan
record list alone grew ~7.7 MiB an hour.)
"""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import numpy as np
import psutil
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import make_config, unique_channel

from carslam.daemon import Daemon
from carslam.sensor.types import LaserScan, OdometryPose
from carslam.transport.config import free_port_pair

pytestmark = pytest.mark.slow

SIM_S = float(os.environ.get("CARSLAM_SOAK_SIM_S", "3600"))
SCAN_HZ = 5.5
POSE_HZ = 50.0
RSS_GROWTH_BOUND_MIB = 4.0
HISTORY = 5000  #: record_history_scans for the soak (the ring is exercised: 19,800 scans)

CHURN = textwrap.dedent(
    """
    import os, sys, time, zmq
    ctx = zmq.Context()
    end = time.monotonic() + float(sys.argv[2])
    i = 0
    while time.monotonic() < end:
        s = ctx.socket(zmq.XSUB)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(sys.argv[1])
        for k in range(20):
            i += 1
            s.send(b"\\x01pose\\x00")
            s.send(b"\\x01" + b"junk%d" % i + os.urandom(40))
            s.send(b"\\x00pose\\x00")
        time.sleep(0.02)
        s.close(0)
    """
)


def _room_scan(t_s: float, x: float, y: float, yaw: float, n: int = 180) -> LaserScan:
    """A 6 x 6 m square room seen from (x, y, yaw)."""
    ang = np.linspace(-math.pi, math.pi, n, endpoint=False)
    a = ang + yaw
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (3 - x) / c, np.where(c < 0, (-3 - x) / c, np.inf))
        ty = np.where(s > 0, (3 - y) / s, np.where(s < 0, (-3 - y) / s, np.inf))
    r = np.minimum(tx, ty)
    return LaserScan(
        t_s=t_s,
        ranges_m=r,
        status=np.zeros(n, np.uint8),
        angle_min_rad=-math.pi,
        angle_increment_rad=2 * math.pi / n,
    )


def _rss_mib() -> float:
    return psutil.Process(os.getpid()).memory_info().rss / 2**20


def test_simulated_hour_under_subscription_churn_stays_bounded(tmp_path: Path) -> None:
    async def main() -> dict[str, float]:
        port = free_port_pair()
        pub = f"tcp://127.0.0.1:{port}"
        cfg = make_config(
            # GMapping-like update thresholds: a scan is processed every ~10 s of this drive
            slam={"linear_update_m": 0.5, "angular_update_rad": 0.5},
            transport={"pub_endpoint": pub, "router_endpoint": f"tcp://127.0.0.1:{port + 1}"},
            daemon={
                "save_period_s": 0.0,
                "warm_up_kernels": False,
                "record_history_scans": HISTORY,
                "slam_queue_size": 64,
                "map_publish_period_s": 0.2,
            },
        )
        # a bus nobody sends on: the soak feeds the SLAM worker and the pose stream itself
        bus = can.Bus(interface="virtual", channel=unique_channel(), ignore_config=True)
        d = Daemon(
            cfg,
            bus=bus,
            serve=True,
            read_only=True,
            state_dir=tmp_path / "state",
            notify=lambda **k: False,
        )
        task = asyncio.create_task(d.run())
        await asyncio.wait_for(d.ready.wait(), 120)
        churn = subprocess.Popen([sys.executable, "-c", CHURN, pub, "600"])
        rss: dict[str, float] = {}
        n_scans = int(SIM_S * SCAN_HZ)
        poses_per_scan = round(POSE_HZ / SCAN_HZ)
        radius, omega = 1.0, 0.05  # one lap every ~2 minutes at 5 cm/s
        try:
            for k in range(n_scans):
                t = k / SCAN_HZ
                for j in range(poses_per_scan):
                    tp = t + j / POSE_HZ
                    d._publish_pose(_odom(tp, radius, omega))
                o = _odom(t, radius, omega)
                d.slam.put([(_room_scan(t, o.x_m, o.y_m, o.yaw_rad), o)])
                while d.slam_pending() > 32:
                    await asyncio.sleep(0.001)
                if k % 64 == 0:
                    d.publisher.publish_diag({"k": k})  # type: ignore[union-attr]
                    await asyncio.sleep(0)
                if k == n_scans // 10:
                    await d.drain()
                    rss["warm"] = _rss_mib()
            await d.drain(120)
            rss["end"] = _rss_mib()
            rss["records"] = len(d.records)
            rss["records_dropped"] = d.records.dropped
            rss["refused"] = d.publisher.stats["subscriptions_refused"]  # type: ignore[union-attr]
            rss["subscription_keys"] = len(d.publisher.subscriptions)  # type: ignore[union-attr]
            rss["processed"] = d.counters.scans_processed
        finally:
            churn.kill()
            churn.wait()
            d.request_stop()
            await asyncio.wait_for(task, 60)
            bus.shutdown()
        return rss

    t0 = time.monotonic()
    rss = asyncio.run(main())
    print(f"soak: {rss} in {time.monotonic() - t0:.0f} s")
    assert rss["records"] <= HISTORY and rss["records_dropped"] > 0
    assert rss["refused"] > 1000 and rss["subscription_keys"] <= 5
    assert rss["processed"] > SIM_S / 30
    assert rss["end"] - rss["warm"] < RSS_GROWTH_BOUND_MIB, rss


def _odom(t: float, radius: float, omega: float) -> OdometryPose:
    a = omega * t
    return OdometryPose(
        t, radius * math.sin(a), radius * (1 - math.cos(a)), a, radius * omega, omega
    )
