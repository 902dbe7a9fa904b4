"""The daemon's ``can`` topic (schema 1.1) on a replayed recording: the decoded frames reach a
subscriber with the recording's signals at the car's times; without a subscriber nothing is
batched or serialised.  Also the pose's odometry keys."""

from __future__ import annotations

import asyncio
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import make_config
from recorded import make_recording

from carslam.transport import schema
from carslam.transport.canstream import signal_table
from carslam.transport.client import StreamClient
from carslam.transport.config import free_port_pair

pytestmark = pytest.mark.slow

SECONDS = 6.0


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("can-topic") / "drive"
    make_recording(folder, SECONDS)
    return folder


def offline_frames(drive: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """Every frame the gateway decodes from the recording: (name, time in ns) -> signals."""
    from carslam.config import build, section_class
    from carslam.odometry.gateway import Gateway
    from firmware_protocol.recording import Recording

    gw = Gateway(
        build(section_class("can"), {}, "can"), build(section_class("odometry"), {}, "odometry")
    )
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


def replay(drive: Path, out: Path, *, can: bool) -> tuple[dict[str, Any], StreamClient, list[Any]]:
    """``carslam replay --serve`` of ``drive`` (speed 3) with a client beside it, subscribed
    to ``can`` or not; returns stats.json's content, the client, and the batches it got."""
    from carslam.commands.replay import replay_drive

    port = free_port_pair()
    pub, router = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}"
    client = StreamClient(pub, router)
    if can:
        client.subscribe_can(True)
    batches: list[schema.CanMsg] = []
    poses: list[schema.PoseMsg] = []
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            client.poll(0.01)
            while client.can:
                batches.append(client.can.popleft())
            if client.pose is not None and (not poses or poses[-1] is not client.pose):
                poses.append(client.pose)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        doc = asyncio.run(
            replay_drive(drive, out, make_config(), speed=3.0, serve=pub, progress=False)
        )
    finally:
        stop.set()
        thread.join(10)
        client.close()
    return doc, client, [batches, poses]


def test_can_topic_carries_the_recordings_frames_to_a_subscriber(
    drive: Path, tmp_path: Path
) -> None:
    doc, client, (batches, poses) = replay(drive, tmp_path / "out", can=True)
    expected = offline_frames(drive)
    pub = doc["transport"]["pub"]
    assert batches and pub["sent_can"] >= len(batches) and pub.get("can_overflow", 0) == 0
    got: dict[str, int] = {}
    first_ns: dict[str, int] = {}
    last_ns: dict[str, int] = {}
    for b in batches:
        assert 0 < len(b) <= 512 and b.dropped == 0
        for name, series in b.frames.items():
            for i, t_s in enumerate(series.t_s):
                key = (name, round(t_s * 1e9))
                assert key in expected, key  # the car's time of that very frame
                assert {k: v[i] for k, v in series.signals.items()} == pytest.approx(
                    expected[key]
                ), key
                got[name] = got.get(name, 0) + 1
                first_ns[name] = min(first_ns.get(name, key[1]), key[1])
                last_ns[name] = max(last_ns.get(name, key[1]), key[1])
    n_expected = {n: sum(1 for k in expected if k[0] == n) for n, _ in expected}
    assert n_expected["ODOMETRY"] >= 0.9 * 100 * SECONDS
    # the client subscribed before the replay started, but its SUB socket connects only once
    # the replay has bound (ZeroMQ's slow joiner: a loaded machine loses the first few tenths
    # of a second); from its first frame of a kind to its last (the replay's end may cut the
    # last batch), it got every one of that kind
    for name in ("ODOMETRY", "STM32_STATUS", "DRIVE_CMD"):  # DRIVE_CMD: the recording's host
        assert got.get(name, 0) >= 0.75 * n_expected[name], (name, got, n_expected)
        span = sum(1 for n, t in expected if n == name and first_ns[name] <= t <= last_ns[name])
        assert got[name] == span, (name, got[name], span)
    assert "LIDAR_SEGMENT" not in got and client.stats["missed_can"] == 0
    # batched: about every 100 ms, not a message per frame
    assert len(batches) < sum(got.values()) / 5
    # the pose carries the odometry pose it was made from
    assert poses and all(p.odom is not None for p in poses)


def test_no_can_subscriber_nothing_is_batched_or_serialised(drive: Path, tmp_path: Path) -> None:
    doc, client, (batches, poses) = replay(drive, tmp_path / "out", can=False)
    pub = doc["transport"]["pub"]
    assert doc["daemon"]["frames_received"] > 1000 and pub["sent_pose"] > 100 and poses
    assert pub.get("can_frames", 0) == pub.get("can_batches", 0) == pub.get("sent_can", 0) == 0
    assert not batches and client.stats["received_can"] == 0
