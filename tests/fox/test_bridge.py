"""``carslam foxglove``: the bridge against a real daemon (``carslam replay --serve``) on
loopback, read by a ``foxglove.websocket.v1`` client -- channels, schemas, map, pose, scan,
diagnostics, and a killed and restarted daemon."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from carslam.transport.client import StreamClient
from carslam.transport.config import free_port_pair

from .conftest import require_extra, small_config

require_extra()

from .wsclient import FoxgloveClient  # noqa: E402

pytestmark = pytest.mark.slow

EXPECTED_SCHEMAS = {
    "/map": ("foxglove.Grid", "protobuf"),
    "/tf": ("foxglove.FrameTransforms", "protobuf"),
    "/pose": ("foxglove.PoseInFrame", "protobuf"),
    "/odom": ("foxglove.Odometry", "protobuf"),
    "/path": ("foxglove.PosesInFrame", "protobuf"),
    "/scan": ("foxglove.LaserScan", "protobuf"),
    "/diagnostics": ("carslam.Diagnostics", "jsonschema"),
}


class Watcher:
    """A plain StreamClient (the viewer's) on its own thread: what the daemon published."""

    def __init__(self, endpoint: str) -> None:
        port = int(endpoint.rpartition(":")[2])
        self.client = StreamClient(endpoint, f"tcp://127.0.0.1:{port + 1}")
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            self.client.poll(0.02)

    def close(self) -> StreamClient:
        self.stop.set()
        self.thread.join(10)
        self.client.close()
        return self.client


def start_replay(drive: Path, out: Path, endpoint: str, config: Path, speed: float) -> Any:
    cmd = [sys.executable, "-m", "carslam", "replay", str(drive), "--out", str(out)]
    cmd += ["--serve", endpoint, "--speed", str(speed), "--config", str(config), "--no-progress"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def yaw_of(q: Any) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def compose(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float]:
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_bridge_serves_a_live_daemon_and_follows_a_restart(sim_drive: Path, tmp_path: Path) -> None:
    from carslam.foxglove.bridge import Bridge

    port = free_port_pair()
    endpoint = f"tcp://127.0.0.1:{port}"
    cfg = small_config(tmp_path)
    bridge = Bridge(endpoint, listen="127.0.0.1:0")  # before the daemon: it waits for it
    stop = threading.Event()
    runner = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
    runner.start()
    procs: list[Any] = []
    try:
        with FoxgloveClient(f"ws://127.0.0.1:{bridge.port}") as fox:
            fox.pump(0.5)
            assert fox.server_infos, "no serverInfo"
            first_session = fox.session
            # --- daemon 1: late join, then killed
            watcher = Watcher(endpoint)
            procs.append(start_replay(sim_drive, tmp_path / "r1", endpoint, cfg, 1.0))
            ok = fox.pump_until(
                lambda: all(
                    len(fox.messages[t]) >= n
                    for t, n in (
                        ("/map", 1),
                        ("/pose", 30),
                        ("/scan", 5),
                        ("/diagnostics", 1),
                        ("/can/ODOMETRY", 30),
                    )
                ),
                timeout_s=90,
            )
            counts = {t: len(v) for t, v in fox.messages.items()}
            assert ok, (counts, sorted(fox.topics()), fox.statuses, dict(bridge.stats))
            procs[0].kill()
            procs[0].wait(10)
            watcher.close()
            before = {t: len(v) for t, v in fox.messages.items()}
            last_t1 = fox.messages["/pose"][-1].log_time_ns
            # --- daemon 2 on the same endpoint: the bridge must pick it up
            watcher = Watcher(endpoint)
            procs.append(start_replay(sim_drive, tmp_path / "r2", endpoint, cfg, 2.0))
            end = time.monotonic() + 120
            while procs[1].poll() is None and time.monotonic() < end:
                fox.pump(0.2)
            assert procs[1].returncode == 0, procs[1].stderr.read().decode()[-2000:]
            fox.pump(2.0)  # the last map and path (rate-limited) reach the client
            published = watcher.close()
            # a Foxglove client joining now (the map no longer changes) gets map and path at once
            with FoxgloveClient(f"ws://127.0.0.1:{bridge.port}") as late:
                got = late.pump_until(
                    lambda: bool(late.messages["/map"] and late.messages["/path"]), 10.0
                )
            assert got, {t: len(v) for t, v in late.messages.items()}
    finally:
        stop.set()
        runner.join(10)
        for p in procs:
            if p.poll() is None:
                p.kill()
        bridge.close()

    # channels and schemas as advertised
    topics = fox.topics()
    for topic, (name, encoding) in EXPECTED_SCHEMAS.items():
        assert (topics[topic]["schemaName"], topics[topic].get("schemaEncoding")) == (
            name,
            encoding,
        ), topic
    # the restart: a new Foxglove session, and data of the second daemon in it
    assert bridge.stats["daemon_restarts"] == 1
    assert fox.session != first_session
    new = {t: [m for m in v if m.session == fox.session] for t, v in fox.messages.items()}
    assert len(new["/pose"]) >= 50 and len(new["/scan"]) >= 10 and new["/map"], before
    assert min(m.log_time_ns for m in new["/pose"]) < last_t1  # the replay started over

    # the map equals the daemon's, cell for cell (also the one the late client got)
    st = published.map.state
    assert st is not None
    assert late.messages["/map"][-1].value.data == new["/map"][-1].value.data
    grid = new["/map"][-1].value
    h, w = st.grid.shape
    cells = np.frombuffer(grid.data, dtype=np.uint8).reshape(h, w, 5)
    assert grid.column_count == w and grid.frame_id == "map"
    assert np.array_equal(cells[:, :, 0].view(np.int8), st.grid)
    assert (grid.pose.position.x, grid.pose.position.y) == pytest.approx(st.origin_xy_m)
    assert grid.cell_size.x == pytest.approx(st.resolution_m)

    # the pose equals the last published pose, at the car's time
    pose = published.pose
    assert pose is not None
    last = new["/pose"][-1]
    p = last.value.pose
    assert last.log_time_ns == round(pose.t_s * 1e9)
    assert (p.position.x, p.position.y) == pytest.approx((pose.x_m, pose.y_m), abs=1e-9)
    assert wrap(yaw_of(p.orientation) - pose.yaw_rad) == pytest.approx(0.0, abs=1e-9)
    odo = new["/odom"][-1].value
    assert (odo.frame_id, odo.body_frame_id) == ("odom", "base_link")
    assert odo.linear_velocity.x == pytest.approx(pose.v_m_s)
    assert odo.angular_velocity.z == pytest.approx(pose.yaw_rate_rad_s)
    # /tf: map -> odom -> base_link composes to that pose; base_link -> laser is the mount
    tf = {(x.parent_frame_id, x.child_frame_id): x for x in new["/tf"][-1].value.transforms}
    as_se2 = {k: (v.translation.x, v.translation.y, yaw_of(v.rotation)) for k, v in tf.items()}
    m = compose(as_se2[("map", "odom")], as_se2[("odom", "base_link")])
    assert m[:2] == pytest.approx((pose.x_m, pose.y_m), abs=1e-6)
    # odom -> base_link is the daemon's own odometry pose (schema 1.1's pose keys)
    assert pose.odom is not None
    assert as_se2[("odom", "base_link")][:2] == pytest.approx(pose.odom[:2], abs=1e-9)
    assert wrap(as_se2[("odom", "base_link")][2] - pose.odom[2]) == pytest.approx(0, abs=1e-9)
    assert bridge.stats["odom_from_daemon"] > 0 and bridge.stats["odom_integrated"] == 0
    assert as_se2[("base_link", "laser")] == pytest.approx(published.scan.mount, abs=1e-9)

    # the scan: bins in the laser frame, NO_RETURN +inf, MISSING NaN
    scan = published.scan
    got = new["/scan"][-1]
    assert got.log_time_ns == round(scan.t_s * 1e9)
    r = np.array(got.value.ranges)
    hit = scan.status == 0
    assert np.allclose(r[hit], scan.ranges_m[hit].astype(np.float64), equal_nan=True)
    assert np.all(np.isposinf(r[scan.status == 1])) and np.all(np.isnan(r[scan.status == 2]))
    assert got.value.start_angle == pytest.approx(scan.angle_min_rad)
    n = r.shape[0]
    assert got.value.end_angle == pytest.approx(
        scan.angle_min_rad + (n - 1) * scan.angle_increment_rad
    )
    # /path: the scans' SLAM poses; /diagnostics: the daemon's diag and the bridge's counters
    assert len(new["/path"][-1].value.poses) >= 10
    diag = new["/diagnostics"][-1].value
    assert {"slam", "can", "queues", "bridge", "daemon_time_s"} <= set(diag)
    assert diag["bridge"]["daemon_restarts"] == 1

    # /can/<FRAME> from the daemon's can topic (no --can): the drive's frames, signals in DBC
    # units, each at its car time (ODOMETRY: its STM32 tick mapped to the daemon's clock)
    assert bridge.can is None and bridge.stats["can_subscribe"] >= 1
    expected = offline_can_frames(sim_drive)
    seen = 0
    for topic in ("/can/ODOMETRY", "/can/STM32_STATUS"):
        msgs = new[topic]
        assert len(msgs) >= (100 if topic == "/can/ODOMETRY" else 10), topic
        for m in msgs:
            key = (topic[5:], m.log_time_ns)
            assert key in expected, key
            assert m.value == pytest.approx(expected[key]), key
            seen += 1
    assert seen >= 0.9 * sum(1 for k in expected if k[0] in ("ODOMETRY", "STM32_STATUS"))


def offline_can_frames(drive: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """(frame name, car time in ns) -> signals of every frame the daemon's receive path
    decodes from the drive's can.log."""
    from carslam.config import build, section_class
    from carslam.odometry.gateway import Gateway
    from carslam.transport.canstream import signal_table
    from firmware_protocol.recording import Recording

    can_cfg = build(section_class("can"), {}, "can")
    gw = Gateway(can_cfg, build(section_class("odometry"), {}, "odometry"))
    out: dict[tuple[str, int], dict[str, Any]] = {}

    def sink(t_s: float, frame: Any) -> None:
        values = {}
        for name, scale, offset in signal_table(type(frame)):
            raw = int(getattr(frame, name))
            values[name] = raw if (scale, offset) == (1.0, 0.0) else raw * scale + offset
        out[(type(frame).NAME, round(t_s * 1e9))] = values

    gw.frame_sink = sink
    for msg in Recording.open(drive).messages():
        gw.feed(msg, max(gw.newest_frame_s, float(msg.timestamp)))
    return out


def test_bridge_with_curve_keys(tmp_path: Path) -> None:
    """``--server-key`` / ``--client-key``: an allow-listed bridge sees the daemon's streams,
    one without keys sees nothing."""
    import zmq

    from carslam.foxglove.bridge import Bridge
    from carslam.transport import curve
    from carslam.transport.publisher import StreamPublisher
    from tests.transport.conftest import ServerThread, make_config

    curve.generate_keys(tmp_path, ["server", "foxglove"])
    port = free_port_pair()
    config = make_config(
        pub_endpoint=f"tcp://127.0.0.1:{port}",
        router_endpoint=f"tcp://127.0.0.1:{port + 1}",
        curve_server_secret_key_file=str(tmp_path / "server.key_secret"),
        curve_allowed_client_keys=[curve.load_public_key(tmp_path / "foxglove.key").decode()],
    )
    ctx: zmq.Context[Any] = zmq.Context()
    sec = curve.client_security(tmp_path / "server.key", tmp_path / "foxglove.key_secret")
    endpoint = f"tcp://127.0.0.1:{port}"
    with StreamPublisher(ctx, config) as pub:
        srv = ServerThread(ctx, config, pub.map_snapshot)
        grid = np.full((40, 60), -1, np.int8)
        grid[10:20, 5:50] = 100
        pub.publish_map(grid, (-1.0, -2.0), 0.05)
        with (
            Bridge(endpoint, listen="127.0.0.1:0", security=sec) as good,
            Bridge(endpoint, listen="127.0.0.1:0") as plain,
        ):
            end = time.monotonic() + 10
            i = 0
            while time.monotonic() < end and not (
                good.stats["poses"] > 5 and good.stats["maps_sent"]
            ):
                i += 1
                pub.publish_pose(100.0 + 0.02 * i, 0.1 * i, 0.0, 0.0, v_m_s=1.0)
                good.step(0.02)
                plain.step(0.0)
            assert good.stats["poses"] > 5 and good.stats["maps_sent"] >= 1
            # poses without odom keys (what a 1.0 daemon sends): the bridge integrates odom
            assert good.stats["odom_from_daemon"] == 0 and good.stats["odom_integrated"] > 3
            assert good.odom is not None and good.odom[0] > 0.0  # v = 1 m/s along x
            state = good.client.map.state
            assert state is not None and np.array_equal(state.grid, grid)
            assert plain.stats["poses"] == 0 and plain.client.map.state is None
        srv.stop()
    ctx.term()
