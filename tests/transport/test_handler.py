"""Teleop arbitration and request handling without sockets (CommandHandler)."""

from __future__ import annotations

import numpy as np

from carslam.transport import schema
from carslam.transport.mapstream import MapState
from carslam.transport.server import CommandHandler
from tests.transport.conftest import make_config


class Clock:
    t = 0.0

    def __call__(self) -> float:
        return self.t


def _send(h: CommandHandler, client: str, **kw):
    reply, cmd = h.handle(schema.encode(schema.TeleopCommand(**kw)), client)
    return schema.decode(reply, max_bytes=1 << 20), cmd


def test_lease_one_driver_estop_from_anyone() -> None:
    clock = Clock()
    h = CommandHandler(make_config(teleop_enabled=True, teleop_lease_s=0.5), clock=clock)
    ack, cmd = _send(h, "a", seq=1, throttle_pct=30, enable=True)
    assert ack == schema.AckReply(1, True) and cmd is not None and cmd.client == "a"
    ack, cmd = _send(h, "b", seq=1, throttle_pct=-30, enable=True)
    assert ack == schema.AckReply(1, False, "not_in_control") and cmd is None
    ack, cmd = _send(h, "b", seq=2, estop=True)
    assert ack.accepted and cmd is not None and cmd.estop
    assert h.controller == "a"
    clock.t = 0.4
    assert _send(h, "a", seq=2)[0].accepted
    clock.t = 1.0  # a silent for 0.6 s > lease
    ack, cmd = _send(h, "b", seq=3, throttle_pct=10)
    assert ack.accepted and h.controller == "b"
    assert h.stats["rejected_not_in_control"] == 1 and h.stats["accepted"] == 4


def test_snapshot_reply_is_cached_and_tagged_with_request_seq() -> None:
    grid = np.full((40, 40), -1, np.int8)
    grid[3, 3] = 100
    state = MapState(stream=9, seq=12, grid=grid, origin_xy_m=(1.0, 2.0), resolution_m=0.05)
    h = CommandHandler(make_config(), lambda: state)
    for req_seq in (1, 2):
        reply, cmd = h.handle(schema.encode(schema.SnapshotRequest(req_seq)), "c")
        msg = schema.decode(reply, max_bytes=1 << 20)
        assert isinstance(msg, schema.SnapshotReply) and msg.seq == req_seq and cmd is None
        assert msg.map is not None and msg.map.seq == 12 and msg.map.key
        assert msg.map.tile_rc.tolist() == [[0, 0]]
    empty = CommandHandler(make_config(), lambda: None)
    reply, _ = empty.handle(schema.encode(schema.SnapshotRequest(4)), "c")
    assert schema.decode(reply, max_bytes=1 << 20) == schema.SnapshotReply(4, None)


class _Explorer:
    """The daemon's side of ``explore``: records the actions it was given."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []
        self.state = "idle"
        self.latched = False

    def __call__(self, action: str, client: str):
        self.calls.append((action, client))
        if action == "start" and self.latched:
            return False, "estop_latched", self.state, {"n": len(self.calls)}
        if action != "status":
            self.state = {"start": "exploring", "pause": "paused", "stop": "stopped"}[action]
        return True, "", self.state, {"n": len(self.calls)}


def _explore(h: CommandHandler, client: str, seq: int, action: str) -> schema.ExploreReply:
    reply, cmd = h.handle(schema.encode(schema.ExploreRequest(seq, action)), client)
    assert cmd is None  # nothing of it goes to the teleop controller
    msg = schema.decode(reply, max_bytes=1 << 20)
    assert isinstance(msg, schema.ExploreReply) and msg.seq == seq
    return msg


def test_explore_is_authorised_like_teleop_and_stopping_is_always_allowed() -> None:
    clock = Clock()
    off = CommandHandler(make_config(teleop_enabled=False), clock=clock)
    assert _explore(off, "a", 1, "start").reason == "explore_unavailable"  # no explorer
    off.explore = ex = _Explorer()
    r = _explore(off, "a", 2, "start")
    assert not r.accepted and r.reason == "teleop_disabled" and ex.calls == [("status", "a")]
    assert _explore(off, "a", 3, "stop").accepted  # stopping needs no teleop
    assert _explore(off, "b", 1, "status").state == "stopped"

    h = CommandHandler(make_config(teleop_enabled=True, teleop_lease_s=0.5), clock=clock)
    h.explore = ex = _Explorer()
    _send(h, "a", seq=1, throttle_pct=20, enable=True)  # a drives: holds the lease
    r = _explore(h, "b", 1, "start")
    assert not r.accepted and r.reason == "not_in_control" and ex.state == "idle"
    r = _explore(h, "a", 1, "start")  # a's own session: seq 1 is not newer than its teleop's
    assert r.reason == "stale_seq" and ex.state == "idle"
    r = _explore(h, "a", 2, "start")
    assert r.accepted and r.state == "exploring" and ex.calls[-1] == ("start", "a")
    assert h.controller == "a"  # start does not take the lease from anyone ...
    clock.t = 1.0
    assert _explore(h, "b", 5, "pause").state == "paused"  # ... pause from anyone, any seq
    assert _explore(h, "b", 5, "stop").state == "stopped"
    ack, cmd = _send(h, "b", seq=6, throttle_pct=10, enable=True)  # a human can drive at once
    assert ack.accepted and cmd is not None
    ex.latched = True
    clock.t = 2.0
    r = _explore(h, "b", 7, "start")
    assert not r.accepted and r.reason == "estop_latched"
    assert h.stats["rejected_estop_latched"] == 1 and h.stats["rejected_not_in_control"] == 1
    assert h.stats["explore_requests"] == 6
