"""The daemon's ZeroMQ streams as a viewer sees them: pose 50 Hz, scan, map, diag 1 Hz."""

from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Harness, make_config

from carslam.transport.client import StreamClient
from carslam.transport.config import free_port_pair

pytestmark = pytest.mark.slow


def _watch(pub: str, router: str, seconds: float) -> tuple[StreamClient, list[float]]:
    client = StreamClient(pub, router)
    pose_times: list[float] = []
    try:
        t_end = time.monotonic() + seconds
        last = None
        while time.monotonic() < t_end:
            client.poll(0.01)
            if client.pose is not None and client.pose is not last:
                last = client.pose
                pose_times.append(client.pose.t_s)
    finally:
        client.close()
    return client, pose_times


def test_viewer_gets_pose_scan_map_and_diag(tmp_path: Path) -> None:
    async def main() -> None:
        port = free_port_pair()
        pub, router = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}"
        cfg = make_config(
            transport={"pub_endpoint": pub, "router_endpoint": router},
            daemon={"map_publish_period_s": 0.5, "diag_period_s": 0.5},
        )
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            await h.run_for(0.5)
            loop = asyncio.get_running_loop()
            client, poses = await loop.run_in_executor(None, _watch, pub, router, 3.0)
        st = client.stats
        assert st["received_pose"] >= 100
        rate = (len(poses) - 1) / (poses[-1] - poses[0])
        assert 40.0 <= rate <= 52.0  # 50 Hz (rate-limited by odometry time; CI jitter)
        assert st["received_scan"] >= 12 and st["missed_scan"] == 0
        assert client.scan is not None and client.scan.ranges_m.shape == (360,)
        assert client.map.state is not None
        grid = client.map.state.grid
        assert (np.asarray(grid) == 100).sum() > 20  # walls of the fake STM32's room
        diag = client.diag
        assert diag is not None
        data = diag.data
        assert data["stm32"]["state"] in ("IDLE", "BOOT")
        for key in ("scans_complete", "scans_partial", "scans_dropped", "crc_errors"):
            assert key in data["can"]
        assert data["queues"]["slam"] >= 0 and "cpu_pct" in data
        assert data["slam"]["particles"] > 0 and data["slam"]["neff"] > 0
        assert "pub" in data["transport"]

    asyncio.run(main())
