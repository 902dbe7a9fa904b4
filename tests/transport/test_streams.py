"""Publisher, server and client over real sockets (127.0.0.1 only)."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
import zmq

from carslam.sensor.types import LaserScan
from carslam.transport import schema
from carslam.transport.client import StreamClient, derive_endpoints
from carslam.transport.publisher import StreamPublisher
from tests.transport.conftest import grid_of, make_config, wait_for


def _scan(n: int = 360) -> LaserScan:
    rng = np.random.default_rng(0)
    return LaserScan(
        t_s=1.0,
        ranges_m=rng.uniform(0.2, 5.0, n),
        status=np.zeros(n, np.uint8),
        angle_min_rad=0.0,
        angle_increment_rad=2 * np.pi / n,
        mount=(0.1, 0.0, 0.0),
        scan_id=7,
    )


def _connect(pub: StreamPublisher, server_endpoint: str, ctx) -> StreamClient:
    return StreamClient(pub.endpoint, server_endpoint, ctx=ctx)


def _subscribed(pub: StreamPublisher, client: StreamClient) -> None:
    """Wait out the slow-joiner window of both SUB sockets: publish until pose and diag came."""
    t = [0.0]

    def step() -> None:
        t[0] += 1.0
        pub.publish_pose(t[0], 0.0, 0.0, 0.0)
        pub.publish_diag({"sync": True})
        client.poll(0.01)

    assert wait_for(lambda: client.pose is not None and client.diag is not None, step=step)
    client.diag = None


def test_pose_is_one_frame_and_conflates(ctx) -> None:
    with StreamPublisher(ctx, make_config(pose_rate_hz=1000.0)) as pub:
        client = StreamClient(pub.endpoint, "tcp://127.0.0.1:1", ctx=ctx)
        _subscribed(pub, client)
        before = client.stats["received_pose"]
        t0 = client.pose.t_s  # type: ignore[union-attr]
        last_sent = 0
        for i in range(1, 201):
            if pub.publish_pose(t0 + i, float(i), 2.0, 0.5):
                last_sent = i
            if i % 20 == 0:
                time.sleep(0.01)  # let the I/O thread move them (a burst past the HWM drops)
        time.sleep(0.2)
        client.poll(0.1)
        assert last_sent > 150
        assert client.pose is not None and client.pose.x_m == float(last_sent)
        # conflated: the backlog of 200 poses arrives as (about) one message
        assert client.stats["received_pose"] - before <= 3
        client.close()


def test_pose_rate_limit(ctx) -> None:
    with StreamPublisher(ctx, make_config(pose_rate_hz=50.0)) as pub:
        sent = [pub.publish_pose(i * 0.01, 0.0, 0.0, 0.0) for i in range(100)]  # 100 Hz
        assert sum(sent) == 50 and pub.stats["pose_rate_limited"] == 50


def test_scan_and_diag_arrive_intact(ctx, server_factory) -> None:
    with StreamPublisher(ctx, make_config()) as pub:
        client = _connect(pub, "tcp://127.0.0.1:1", ctx)
        _subscribed(pub, client)
        scan = _scan()
        assert pub.publish_scan(scan, (1.0, 2.0, 0.3))
        assert pub.publish_diag({"slam": {"neff": np.float64(12.5), "particles": 30}})
        assert wait_for(lambda: client.diag is not None, step=lambda: client.poll(0.01))
        assert client.scan is not None and client.scan.scan_id == 7
        np.testing.assert_allclose(client.scan.ranges_m, scan.ranges_m.astype(np.float32))
        pts = client.scan.points_xy_m()
        assert pts.shape == (360, 2)
        # bin 0 looks straight ahead from the laser at (1 + 0.1 cos .3, 2 + 0.1 sin .3)
        lx, ly = 1 + 0.1 * np.cos(0.3), 2 + 0.1 * np.sin(0.3)
        r0 = float(scan.ranges_m[0])
        np.testing.assert_allclose(
            pts[0], [lx + r0 * np.cos(0.3), ly + r0 * np.sin(0.3)], atol=1e-5
        )
        assert client.diag is not None
        assert client.diag.data["slam"] == {"neff": 12.5, "particles": 30}
        assert client.diag.data["transport"]["pub"]["sent_scan"] == 1
        client.close()


def test_slow_subscriber_does_not_stall_publisher(ctx) -> None:
    with StreamPublisher(ctx, make_config(send_hwm=5)) as pub:
        lazy = ctx.socket(zmq.SUB)
        lazy.setsockopt(zmq.RCVHWM, 5)
        lazy.setsockopt(zmq.SUBSCRIBE, b"")
        lazy.connect(pub.endpoint)
        assert wait_for(lambda: pub.subscriptions[""] > 0, step=pub.poll_subscriptions)
        scan = _scan(2000)
        t0 = time.monotonic()
        for _ in range(3000):
            pub.publish_scan(scan, (0.0, 0.0, 0.0))
        elapsed = time.monotonic() - t0
        assert elapsed < 10.0
        assert pub.stats["dropped_scan"] > 2500
        assert pub.diag()["dropped_scan"] == pub.stats["dropped_scan"]
        lazy.close(0)


def test_late_joiner_gets_whole_map_then_follows_deltas(ctx, server_factory) -> None:
    rng = np.random.default_rng(5)
    with StreamPublisher(ctx, make_config()) as pub:
        srv = server_factory(make_config(), pub.map_snapshot)
        grid = np.full((300, 200), -1, np.int8)
        for _ in range(4):
            grid[rng.integers(0, 300, 50), rng.integers(0, 200, 50)] = 100
            pub.publish_map(grid, (-5.0, -7.5), 0.05)
        client = _connect(pub, srv.endpoint, ctx)
        assert wait_for(lambda: client.map.state is not None, step=lambda: client.poll(0.01))
        state = client.map.state
        assert state is not None
        np.testing.assert_array_equal(state.grid, grid)
        assert state.origin_xy_m == (-5.0, -7.5) and state.resolution_m == 0.05
        _subscribed(pub, client)
        # growth to the lower left and new cells: followed by deltas
        grid = np.pad(grid, ((10, 0), (0, 20)), constant_values=-1)
        grid[0, 0] = 0
        pub.publish_map(grid, (-5.0, -8.0), 0.05)
        assert wait_for(lambda: grid_of(client).shape == grid.shape, step=lambda: client.poll(0.01))
        np.testing.assert_array_equal(grid_of(client), grid)
        assert client.map.stats["deltas"] >= 1 and client.stats["snapshot_requests"] == 1
        # a delta lost on the way: the client resyncs through a snapshot
        grid[5, 5] = 50
        pub.tiler.prepare(grid, (-5.0, -8.0), 0.05)
        pub.tiler.commit()
        grid[6, 6] = 60
        pub.publish_map(grid, (-5.0, -8.0), 0.05)
        assert wait_for(
            lambda: client.map.stats["gaps"] == 1 and not client.map.need_snapshot,
            step=lambda: client.poll(0.01),
        )
        np.testing.assert_array_equal(grid_of(client), grid)
        assert client.stats["snapshot_requests"] == 2
        client.close()


def test_snapshot_before_any_map(ctx, server_factory) -> None:
    with StreamPublisher(ctx, make_config()) as pub:
        srv = server_factory(make_config(), pub.map_snapshot)
        client = _connect(pub, srv.endpoint, ctx)
        assert wait_for(lambda: client.map.stats["snapshots"] == 1, step=lambda: client.poll(0.01))
        assert client.map.state is None and not client.map.need_snapshot
        _subscribed(pub, client)
        pub.publish_map(np.zeros((4, 4), np.int8), (0.0, 0.0), 0.1)
        assert wait_for(lambda: client.map.state is not None, step=lambda: client.poll(0.01))
        client.close()


def _dealer(ctx, endpoint: str):
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 3000)
    sock.connect(endpoint)
    return sock


def _ask(sock, body: bytes) -> schema.Message:
    sock.send(body)
    return schema.decode(sock.recv(), max_bytes=1 << 24)


def test_router_rejects_bad_requests_and_keeps_serving(ctx, server_factory) -> None:
    config = make_config(teleop_enabled=True, max_message_bytes=4096)
    srv = server_factory(config)
    sock = _dealer(ctx, srv.endpoint)
    replies = [
        _ask(sock, b"\x93garbage"),
        _ask(sock, b"\x00" * 5000),
        _ask(sock, msgpack.packb({"v": [9, 1], "type": "teleop"})),
        _ask(sock, msgpack.packb({"v": [1, 0], "type": "pose"})),
        _ask(sock, msgpack.packb({"v": [1, 0], "type": "teleop", "seq": 1})),
    ]
    reasons = [r.reason for r in replies if isinstance(r, schema.ErrorReply)]
    assert reasons == ["malformed", "oversized", "version", "unknown_type", "malformed"]
    sock.send_multipart([b"two", b"frames"])
    assert isinstance(schema.decode(sock.recv(), max_bytes=1 << 20), schema.ErrorReply)
    ok = _ask(sock, schema.encode(schema.TeleopCommand(seq=5, throttle_pct=20, enable=True)))
    assert ok == schema.AckReply(5, True)
    stale = _ask(sock, schema.encode(schema.TeleopCommand(seq=5)))
    assert stale == schema.AckReply(5, False, "stale_seq")
    pong = _ask(sock, schema.encode(schema.PingRequest(3)))
    assert pong == schema.PongReply(3, True)
    assert wait_for(lambda: len(srv.commands) == 1)
    assert srv.commands[0].throttle_pct == 20 and srv.commands[0].enable
    stats = srv.server.stats
    assert stats["rejected_malformed"] == 3 and stats["rejected_oversized"] == 1
    assert stats["rejected_version"] == 1 and stats["rejected_unknown_type"] == 1
    assert stats["rejected_stale_seq"] == 1 and stats["accepted"] == 1
    sock.close(0)


def test_teleop_disabled_is_refused(ctx, server_factory) -> None:
    srv = server_factory(make_config())
    sock = _dealer(ctx, srv.endpoint)
    reply = _ask(sock, schema.encode(schema.TeleopCommand(seq=1, enable=True)))
    assert reply == schema.AckReply(1, False, "teleop_disabled")
    sock.close(0)


def test_client_refuses_other_major_version(ctx) -> None:
    pub = ctx.socket(zmq.PUB)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    client = StreamClient(f"tcp://127.0.0.1:{port}", "tcp://127.0.0.1:1", ctx=ctx)
    bad = b"pose\x00" + msgpack.packb({"v": [2, 0], "type": "pose"})
    with pytest.raises(schema.VersionMismatchError, match="major versions differ"):
        wait_for(lambda: False, timeout_s=3.0, step=lambda: (pub.send(bad), client.poll(0.01)))
    # garbage is only counted
    garbage = [b"pose\x00\xc1", b"scan\x00" + msgpack.packb({"v": [1, 0], "type": "scan"})]
    assert wait_for(
        lambda: client.stats["rejected_malformed"] >= 10,
        step=lambda: ([pub.send(g) for g in garbage], client.poll(0.01)),
    )
    client.close()
    pub.close(0)


def test_endpoint_convention() -> None:
    assert derive_endpoints("tcp://car.local:7700") == (
        "tcp://car.local:7700",
        "tcp://car.local:7701",
    )
    assert derive_endpoints("ipc:///run/carslam") == (
        "ipc:///run/carslam.pub",
        "ipc:///run/carslam.router",
    )
    with pytest.raises(Exception, match="HOST:PORT"):
        derive_endpoints("tcp://car.local")


def test_bad_input_to_publisher_is_counted_not_raised(ctx) -> None:
    with StreamPublisher(ctx, make_config()) as pub:
        assert not pub.publish_pose(0.0, float("nan"), 0.0, 0.0)
        assert not pub.publish_pose(0.0, "x", 0.0, 0.0)  # type: ignore[arg-type]
        assert not pub.publish_scan(_scan(), (0.0, 0.0))  # type: ignore[arg-type]
        assert pub.publish_map(np.zeros((4, 4), np.float64), (0.0, 0.0), 0.1) == 0
        assert not pub.publish_diag({"bad": object()})
        assert not pub.publish_diag([1, 2])  # type: ignore[arg-type]
        d = pub.diag()
        assert d["invalid_pose"] == 2 and d["invalid_scan"] == 1
        assert d["invalid_map"] == 1 and d["invalid_diag"] == 2
        assert pub.publish_pose(1.0, 0.0, 0.0, 0.0)  # still works


def test_threaded_publisher_drops_the_oldest_when_its_thread_is_behind(ctx) -> None:
    """The daemon's publisher (``threaded=True``): while the socket's thread is held up, the
    queue keeps the newest ``send_hwm`` frames; the older ones are dropped and counted."""
    import threading

    with StreamPublisher(ctx, make_config(pose_rate_hz=1000.0, send_hwm=16), threaded=True) as pub:
        gate, taken = threading.Event(), threading.Event()
        sent_x: list[float] = []
        transmit = pub._transmit

        def held(topic: str, frame: bytes) -> bool:
            taken.set()
            gate.wait(5.0)
            sent_x.append(schema.decode_pub(frame, max_bytes=1 << 20).x_m)  # type: ignore[union-attr]
            return transmit(topic, frame)

        pub._transmit = held  # type: ignore[method-assign]
        assert pub.publish_pose(1.0, 0.0, 0.0, 0.0)
        assert taken.wait(5.0)  # the thread holds the first frame
        for i in range(1, 41):
            assert pub.publish_pose(1.0 + i, float(i), 0.0, 0.0)
        gate.set()
        assert wait_for(lambda: len(sent_x) == 17, 5.0)
        assert sent_x == [0.0, *map(float, range(25, 41))]  # the first, then the newest 16
        assert pub.diag()["dropped_pose"] == 24 and pub.diag()["sent_pose"] == 17
