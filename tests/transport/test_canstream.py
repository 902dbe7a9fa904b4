"""The ``can`` topic's batcher on a real XPUB: batches only while subscribed, bounded."""

from __future__ import annotations

from typing import Any

import pytest
import zmq

from carslam.transport import schema
from carslam.transport.canstream import CanBatcher
from carslam.transport.client import StreamClient
from carslam.transport.publisher import StreamPublisher
from firmware_protocol.frames import Odometry, Stm32Status

from .conftest import make_config, wait_for


def _odometry(i: int) -> Odometry:
    return Odometry(
        gyro_z=131 * (i - 5), wheel_speed=40 + i, tick_ms=(10 * i) % 2048, counter=i % 16
    )


def _flush_until(batcher: CanBatcher, client: StreamClient, cond: Any, t0: float) -> float:
    """Flush (advancing the batcher's clock) and poll until ``cond()``; returns the clock."""
    t = t0

    def step() -> None:
        nonlocal t
        t += batcher.period_s
        batcher.flush(t)
        client.poll(0.01)

    assert wait_for(cond, 5.0, step)
    return t


def test_batches_only_while_subscribed_and_bounded() -> None:
    ctx: zmq.Context[Any] = zmq.Context()
    cfg = make_config()
    with StreamPublisher(ctx, cfg) as pub:
        router = "tcp://127.0.0.1:1"  # never asked: no map here
        client = StreamClient(pub.endpoint, router, ctx=ctx)
        batcher = CanBatcher(pub, max_frames=20)
        try:
            # nobody subscribed to can (the client takes pose/scan/map/diag): nothing is kept
            client.poll(0.2)
            batcher.flush(0.0)
            for i in range(10):
                batcher.add(100.0 + 0.01 * i, _odometry(i))
            batcher.flush(1.0)
            assert not batcher.active
            assert pub.stats["can_frames"] == pub.stats["can_batches"] == 0
            assert pub.stats["sent_can"] == 0
            # subscribed: the next flush sees it, then frames go out in one batch
            client.subscribe_can(True)
            t = _flush_until(batcher, client, lambda: batcher.active, 1.0)
            for i in range(10):
                batcher.add(200.0 + 0.01 * i, _odometry(i))
            batcher.add(200.05, Stm32Status(state=2, battery_mv=7400, counter=3))
            t = _flush_until(batcher, client, lambda: bool(client.can), t)
            msg = client.can.popleft()
            assert isinstance(msg, schema.CanMsg) and len(msg) == 11 and msg.dropped == 0
            odo = msg.frames["ODOMETRY"]
            assert odo.t_s == pytest.approx([200.0 + 0.01 * i for i in range(10)])
            assert odo.signals["wheel_speed"] == [40 + i for i in range(10)]
            assert odo.signals["gyro_z"][0] == pytest.approx(-5.0, rel=1e-3)  # deg/s (DBC)
            assert odo.signals["counter"] == list(range(10))
            assert msg.frames["STM32_STATUS"].signals["battery_mv"] == [7400]
            assert msg.t_s == pytest.approx(200.09)
            # overflow: at most max_frames per batch, the rest counted
            for i in range(25):
                batcher.add(300.0 + 0.01 * i, _odometry(i % 16))
            t = _flush_until(batcher, client, lambda: bool(client.can), t)
            msg = client.can.popleft()
            assert len(msg) == 20 and msg.dropped == 5 and pub.stats["can_overflow"] == 5
            # unsubscribed: the daemon stops batching at its next flush
            client.subscribe_can(False)
            t = _flush_until(batcher, client, lambda: not batcher.active, t)
            sent = pub.stats["sent_can"]
            for i in range(10):
                batcher.add(400.0 + 0.01 * i, _odometry(i))
            batcher.flush(t + 1.0)
            assert pub.stats["sent_can"] == sent == 2 and pub.stats["can_frames"] == 31
            assert pub.diag()["can_batches"] == 2
        finally:
            client.close()
    ctx.term()
