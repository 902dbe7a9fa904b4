"""Reliability of the live daemon: faults on the bus, stalls, vanishing and hostile clients.

Every test runs the daemon embedded on a virtual bus with the fake STM32 in real time beside
it (tests/daemon/harness.py); the fault injector's exact report is compared with the counts
the daemon reports.
"""

from __future__ import annotations

import asyncio
import itertools
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Harness, make_config

from carslam.transport.client import StreamClient
from carslam.transport.config import free_port_pair
from carslam.transport.curve import client_security, generate_keys
from firmware_protocol.frames import HostHeartbeat, HostState
from firmware_protocol.source import CircleSource

pytestmark = pytest.mark.slow

E2E_KEYS = ("crc_errors", "dlc_errors", "duplicates", "unknown_ids", "stm32_resets")


async def _settle(h: Harness) -> None:
    """Stop the fake STM32 and wait until the daemon has taken every frame it sent."""
    await h.stop_stm32()
    deadline = time.monotonic() + 5.0
    while h.daemon.counters.frames_received < h.summary.frames_sent and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    assert h.daemon.counters.frames_received == h.summary.frames_sent


def _assert_counts_match(h: Harness) -> dict[str, Any]:
    assert h.injector is not None
    rep = h.injector.report()
    exp = rep["expected"]
    got = h.daemon.stats()["can"]
    for key in E2E_KEYS:
        assert got[key] == exp[key], (key, got[key], exp[key], rep["injected"])
    if rep["ambiguous_gaps"] == 0:
        assert got["counter_values_missing"] == exp["counter_values_missing"]
        assert got["lost_frames"] == exp["lost_frames"]
    return rep


@pytest.mark.parametrize(
    "spec",
    [
        "drop=0.3",
        "drop=0.1,crc=0.05,dup=0.05,dlc=0.03,reorder=0.05,unknown=0.02,reset@1.5",
    ],
)
def test_bus_faults_counted_exactly(tmp_path: Path, spec: str) -> None:
    async def main() -> None:
        src = CircleSource(mode="circle", seed=4)
        async with Harness(tmp_path, faults=spec, source=src) as h:
            await h.run_for(3.0)
            await _settle(h)
            rep = _assert_counts_match(h)
            st = h.daemon.stats()
            assert st["daemon"]["scans_to_slam"] >= 5  # scans still get through
            if "reset" in spec:
                assert rep["resets"] == 1 and st["stm32"]["resets"] >= 1
                assert st["tick_clock"]["resets"] >= 1

    asyncio.run(main())


def _watch_states(h: Harness, out: list[tuple[float, HostState, tuple[str, ...]]]) -> Any:
    async def watch() -> None:
        t0 = time.monotonic()
        while True:
            out.append((time.monotonic() - t0, h.daemon.host_state, h.daemon.degraded_reasons))
            await asyncio.sleep(0.05)

    return asyncio.create_task(watch())


def test_lidar_stall_degraded_slam_pauses_and_recovers(tmp_path: Path) -> None:
    async def main() -> None:
        states: list[tuple[float, HostState, tuple[str, ...]]] = []
        async with Harness(tmp_path, faults="silence=2.5@1.0/lidar") as h:
            watcher = _watch_states(h, states)
            # the scan open at t = 1.0 is closed (partial) ~0.35 s later: the last one
            await h.run_for(2.7)
            during = h.daemon.counters.scans_to_slam
            assert h.daemon.host_state == HostState.DEGRADED
            assert "lidar_stalled" in h.daemon.degraded_reasons
            await h.run_for(0.5)
            assert h.daemon.counters.scans_to_slam == during  # SLAM paused: nothing to do
            await h.run_for(2.0)  # the lidar is back at t = 3.5
            watcher.cancel()
            assert h.daemon.host_state == HostState.RUNNING
            assert h.daemon.counters.scans_to_slam > during + 3
        hb = [r.frame.host_state for r in h.host_frames if isinstance(r.frame, HostHeartbeat)]
        assert HostState.DEGRADED in hb and hb.index(HostState.DEGRADED) < len(hb) - 5
        assert hb[-1] in (HostState.RUNNING, HostState.STOPPING)

    asyncio.run(main())


def test_odometry_stall_degrades_and_scans_are_released_by_timeout(tmp_path: Path) -> None:
    async def main() -> None:
        cfg = make_config(daemon={"odometry_timeout_s": 0.25})
        async with Harness(tmp_path, config=cfg, faults="silence=0.8@1.0/odometry") as h:
            await h.run_for(1.6)
            assert "odometry_stalled" in h.daemon.degraded_reasons
            await h.run_for(1.2)
            st = h.daemon.stats()
            assert st["gateway"]["scans_forced"] >= 1
            assert st["odometry"]["long_gaps"] + st["odometry"]["gaps"] >= 1
            assert h.daemon.host_state == HostState.RUNNING

    asyncio.run(main())


def _drive_client(
    pub: str,
    router: str,
    seconds: float,
    done: list[float],
    security: Any = None,
    throttle: int = 30,
) -> StreamClient:
    """A client in a thread: enable 0 then throttle commands at 20 Hz, then it vanishes."""
    client = StreamClient(pub, router, security=security)
    try:
        client.send_command(enable=False)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            client.send_command(throttle_pct=throttle, steering_pct=10, enable=True)
            done.append(time.monotonic())
            client.poll(0.05)
    finally:
        client.close()  # gone: no goodbye, no neutral command
    return client


def test_client_vanishing_mid_teleop_throttle_zero_within_250_ms(tmp_path: Path) -> None:
    async def main() -> None:
        port = free_port_pair()
        pub, router = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}"
        cfg = make_config(
            transport={"pub_endpoint": pub, "router_endpoint": router, "teleop_enabled": True}
        )
        sent: list[float] = []
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            await h.run_for(0.3)
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(None, _drive_client, pub, router, 1.5, sent)
            await h.run_for(0.6)
            assert h.daemon.teleop.counters.commands >= 20
        drives = h.drive_frames()
        moving = [r for r in drives if r.frame.throttle == 30 and r.frame.enable == 1]
        assert len(moving) >= 40  # it did drive for ~1.5 s at 50 Hz
        last_cmd = sent[-1]
        assert moving[-1].t_mono - last_cmd < 0.25 + 0.03
        assert all(
            r.frame.throttle == 0 and r.frame.enable == 0
            for r in drives
            if r.t_mono > last_cmd + 0.28
        )

    asyncio.run(main())


def test_slow_subscriber_does_not_stall_the_daemon(tmp_path: Path) -> None:
    async def main() -> None:
        port = free_port_pair()
        pub = f"tcp://127.0.0.1:{port}"
        cfg = make_config(
            transport={
                "pub_endpoint": pub,
                "router_endpoint": f"tcp://127.0.0.1:{port + 1}",
                "send_hwm": 2,
                "pose_rate_hz": 200.0,
            }
        )
        ctx = zmq.Context()
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.RCVHWM, 1)
        sub.setsockopt(zmq.RCVBUF, 4096)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(pub)  # ... and never reads
        try:
            async with Harness(tmp_path, config=cfg, serve=True) as h:
                await h.run_for(3.0)
                await _settle(h)
                pubstats = h.daemon.publisher.diag()
                # every scan was either sent or dropped at the HWM (counted) - never blocked on
                # (whether the socket buffers fill within 3 s depends on the kernel)
                assert pubstats.get("sent_scan", 0) + pubstats.get("dropped_scan", 0) >= 12
                assert h.daemon.counters.scans_to_slam >= 12
            drives = h.drive_frames()
            gaps = [b.t_mono - a.t_mono for a, b in itertools.pairwise(drives)]
            span = drives[-1].t_mono - drives[0].t_mono
            # the 50 Hz DRIVE_CMD kept flowing (a blocked send would stop it for good); the
            # bound on single gaps is the firmware's 200 ms deadman (a busy CI may add jitter)
            assert len(drives) >= 0.8 * 50 * span
            assert max(gaps) < 0.19
        finally:
            sub.close(0)
            ctx.term()

    asyncio.run(main())


def test_malformed_and_oversized_zmq_requests_are_counted(tmp_path: Path) -> None:
    async def main() -> None:
        port = free_port_pair()
        router = f"tcp://127.0.0.1:{port + 1}"
        cfg = make_config(
            transport={
                "pub_endpoint": f"tcp://127.0.0.1:{port}",
                "router_endpoint": router,
                "teleop_enabled": True,
                "max_message_bytes": 4096,
            }
        )
        ctx = zmq.Context()
        dealer = ctx.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.connect(router)
        try:
            async with Harness(tmp_path, config=cfg, serve=True) as h:
                await h.run_for(0.2)
                for body in (b"\xc1garbage", b"\x93\x01\x02\x03", b"x" * 6000, b""):
                    dealer.send(body)
                dealer.send_multipart([b"a", b"b", b"c"])
                await h.run_for(0.5)
                rejected = {
                    k: v for k, v in h.daemon.server.stats.items() if k.startswith("rejected_")
                }
                assert sum(rejected.values()) >= 4, rejected
                assert h.daemon.host_state == HostState.RUNNING
                sent: list[float] = []
                pub = f"tcp://127.0.0.1:{port}"
                loop = asyncio.get_running_loop()
                await loop.run_in_executor(None, _drive_client, pub, router, 0.5, sent)
                await h.run_for(0.1)
            assert any(r.frame.throttle == 30 for r in h.drive_frames())  # still drivable
        finally:
            dealer.close(0)
            ctx.term()

    asyncio.run(main())


def test_unauthenticated_client_cannot_drive_with_curve(tmp_path: Path) -> None:
    async def main() -> None:
        keys = tmp_path / "keys"
        generate_keys(keys, ["server", "good"])
        generate_keys(tmp_path / "other", ["bad"])
        port = free_port_pair()
        pub, router = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}"
        good_pub = (keys / "good.key").read_text()
        allowed = next(ln.split('"')[1] for ln in good_pub.splitlines() if "public-key" in ln)
        cfg = make_config(
            transport={
                "pub_endpoint": pub,
                "router_endpoint": router,
                "teleop_enabled": True,
                "curve_server_secret_key_file": str(keys / "server.key_secret"),
                "curve_allowed_client_keys": [allowed],
            }
        )
        loop = asyncio.get_running_loop()
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            await h.run_for(0.3)
            plain: list[float] = []
            await loop.run_in_executor(None, _drive_client, pub, router, 0.6, plain)
            wrong = client_security(keys / "server.key", tmp_path / "other" / "bad.key_secret")
            await loop.run_in_executor(
                None, lambda: _drive_client(pub, router, 0.6, [], security=wrong, throttle=40)
            )
            await h.run_for(0.1)
            assert not any(r.frame.enable for r in h.drive_frames())
            assert h.daemon.teleop.counters.commands == 0
            good = client_security(keys / "server.key", keys / "good.key_secret")
            await loop.run_in_executor(
                None, lambda: _drive_client(pub, router, 0.6, [], security=good, throttle=20)
            )
            await h.run_for(0.1)
        assert any(r.frame.throttle == 20 and r.frame.enable for r in h.drive_frames())
        assert not any(r.frame.throttle in (30, 40) for r in h.drive_frames())

    asyncio.run(main())


def test_threads_left_behind() -> None:
    names = [t.name for t in threading.enumerate() if t.name.startswith("carslam-")]
    assert names == []
