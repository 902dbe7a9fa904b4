"""``carslam foxglove --can``: /can/<FRAME> live from a CAN bus this machine sees."""

from __future__ import annotations

import itertools
import os
import time

import pytest

from .conftest import require_extra

require_extra()

from .wsclient import FoxgloveClient  # noqa: E402

_unique = itertools.count()


def test_bridge_reads_a_can_bus_into_can_topics() -> None:
    import can

    from carslam.foxglove.bridge import Bridge
    from firmware_protocol.codec import encode
    from firmware_protocol.frames import Odometry, Stm32Status

    channel = f"fox-can-{os.getpid()}-{next(_unique)}"
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    tx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    bridge = Bridge("tcp://127.0.0.1:1", listen="127.0.0.1:0", can_bus=rx)
    try:
        with FoxgloveClient(f"ws://127.0.0.1:{bridge.port}") as fox:
            fox.pump(0.3)
            topics = fox.topics()
            # every frame's channel is there before any frame (no lazily made channels)
            assert {"/can/ODOMETRY", "/can/STM32_STATUS", "/can/DRIVE_CMD"} <= set(topics)
            assert "/can/LIDAR_SEGMENT" not in topics
            assert topics["/can/ODOMETRY"]["encoding"] == "json"
            n = 40
            for i in range(n):
                tick = (1000 + 10 * i) % 2048
                tx.send(
                    encode(Odometry(gyro_z=131 * 2, wheel_speed=55, tick_ms=tick, counter=i % 16))
                )
                if i % 10 == 0:
                    tx.send(encode(Stm32Status(state=2, battery_mv=7400, counter=i // 10)))
                time.sleep(0.01)
                bridge.step(0.0)
                fox.pump(0.005)
            fox.pump_until(lambda: len(fox.messages["/can/ODOMETRY"]) >= n, 5.0)
    finally:
        bridge.close()
        tx.shutdown()
    odo = fox.messages["/can/ODOMETRY"]
    assert len(odo) == n and bridge.stats["can_messages"] == n + 4
    assert odo[-1].value["gyro_z"] == pytest.approx(2.0, rel=1e-3)  # deg/s, DBC scale
    assert odo[-1].value["wheel_speed"] == 55 and odo[-1].value["counter"] == (n - 1) % 16
    times = [m.log_time_ns for m in odo]
    assert times == sorted(times) and times[-1] - times[0] > 0.2e9  # the bus's time line
    status = fox.messages["/can/STM32_STATUS"]
    assert len(status) == 4 and status[0].value["battery_mv"] == 7400


def test_bridge_takes_can_from_the_daemon_only_while_a_client_watches() -> None:
    """Without --can, /can/<FRAME> is the daemon's can topic, subscribed to only while a
    Foxglove client subscribes to a /can channel: no client, no batches on the car."""
    import zmq

    from carslam.foxglove.bridge import Bridge
    from carslam.transport.canstream import CanBatcher
    from carslam.transport.config import free_port_pair
    from carslam.transport.publisher import StreamPublisher
    from firmware_protocol.frames import Odometry
    from tests.transport.conftest import make_config

    port = free_port_pair()
    endpoint = f"tcp://127.0.0.1:{port}"
    ctx: zmq.Context[object] = zmq.Context()
    cfg = make_config(pub_endpoint=endpoint, router_endpoint=f"tcp://127.0.0.1:{port + 1}")
    with StreamPublisher(ctx, cfg) as pub, Bridge(endpoint, listen="127.0.0.1:0") as bridge:
        batcher = CanBatcher(pub)
        t = [0.0]

        def tick(n: int = 1) -> None:
            for _ in range(n):
                t[0] += 0.1
                i = round(t[0] * 100)
                pub.publish_pose(t[0], 0.0, 0.0, 0.0)
                batcher.add(t[0], Odometry(gyro_z=131, wheel_speed=i % 100, counter=i % 16))
                batcher.flush(t[0])
                bridge.step(0.01)

        tick(10)
        assert not bridge.client.can_subscribed and not batcher.active
        assert pub.stats["can_batches"] == 0
        with FoxgloveClient(f"ws://127.0.0.1:{bridge.port}") as fox:
            end = time.monotonic() + 10
            while time.monotonic() < end and len(fox.messages["/can/ODOMETRY"]) < 5:
                tick()
                fox.pump(0.02)
            odo = fox.messages["/can/ODOMETRY"]
            assert len(odo) >= 5 and bridge.client.can_subscribed and batcher.active
            assert odo[-1].value["gyro_z"] == pytest.approx(1.0, rel=1e-3)
            # stamped with the car's time of the frame, not the arrival time
            assert 0 < odo[-1].log_time_ns <= round(t[0] * 1e9)  # the car's clock: t
        end = time.monotonic() + 10
        while time.monotonic() < end and batcher.active:
            tick()
        assert not bridge.client.can_subscribed and not batcher.active
        sent = pub.stats["can_batches"]
        tick(5)
        assert pub.stats["can_batches"] == sent and bridge.stats["can_unsubscribe"] == 1
    ctx.term()
