"""Round trips of every message type and rejection of bad input, with reasons."""

from __future__ import annotations

import math
import zlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carslam.errors import TransportError
from carslam.transport import schema as s

MAX = 1 << 20
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
seqs = st.integers(min_value=0, max_value=s.MAX_SEQ)


@given(seqs, seqs, finite, finite, finite, finite, finite, finite)
def test_pose_round_trip(stream, seq, t, x, y, yaw, v, w) -> None:
    msg = s.PoseMsg(stream, seq, t, x, y, yaw, v, w)
    frame = s.encode_pub(msg)
    assert frame.startswith(b"pose\x00")
    assert s.decode_pub(frame, max_bytes=MAX) == msg


@settings(max_examples=50)
@given(
    st.integers(0, 400),
    st.integers(min_value=-(1 << 40), max_value=1 << 40),
    st.tuples(finite, finite, finite),
    st.data(),
)
def test_scan_round_trip(n, scan_id, pose, data) -> None:
    ranges = np.array(
        data.draw(st.lists(st.floats(0, 20, width=32), min_size=n, max_size=n)), np.float32
    )
    status = np.array(data.draw(st.lists(st.integers(0, 2), min_size=n, max_size=n)), np.uint8)
    msg = s.ScanMsg(1, 2, 3.5, scan_id, pose, (0.1, 0.0, 0.0), -math.pi, 0.01, 0.15, 12.0,
                    ranges, status)  # fmt: skip
    back = s.decode_pub(s.encode_pub(msg), max_bytes=MAX)
    assert isinstance(back, s.ScanMsg)
    assert back.pose == pose and back.scan_id == scan_id
    np.testing.assert_array_equal(back.ranges_m, ranges)
    np.testing.assert_array_equal(back.status, status)


@settings(max_examples=50)
@given(st.integers(1, 70), st.integers(1, 70), st.integers(1, 16), st.booleans(), st.data())
def test_map_round_trip(h, w, tile, zlib, data) -> None:
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    n_tr, n_tc = -(-h // tile), -(-w // tile)
    all_rc = np.array([(r, c) for r in range(n_tr) for c in range(n_tc)], np.uint32)
    rc = all_rc[rng.random(len(all_rc)) < 0.5]
    size = sum(min(tile, h - r * tile) * min(tile, w - c * tile) for r, c in rc.astype(int))
    cells = rng.integers(-1, 101, size).astype(np.int8)
    msg = s.MapMsg(7, 9, bool(rng.random() < 0.5), (-1.5, 2.25), 0.05, w, h, tile, rc, cells)
    back = s.decode_pub(s.encode_pub(msg, compression="zlib" if zlib else "none"), max_bytes=MAX)
    assert isinstance(back, s.MapMsg)
    assert (back.stream, back.seq, back.key, back.origin_xy_m, back.resolution_m) == (
        7, 9, msg.key, (-1.5, 2.25), 0.05)  # fmt: skip
    assert (back.width, back.height, back.tile_cells) == (w, h, tile)
    np.testing.assert_array_equal(back.tile_rc, rc.reshape(-1, 2))
    np.testing.assert_array_equal(back.cells, cells)


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**62), 2**62) | finite | st.text(max_size=10),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=20,
)


@given(st.dictionaries(st.text(max_size=10), json_like, max_size=6))
def test_diag_round_trip(data) -> None:
    msg = s.DiagMsg(1, 2, 3.0, data)
    assert s.decode_pub(s.encode_pub(msg), max_bytes=MAX) == msg


def test_diag_converts_numpy_and_names_bad_key() -> None:
    msg = s.DiagMsg(1, 2, 3.0, {"slam": {"neff": np.float32(3.5), "hist": np.arange(3)}})
    back = s.decode_pub(s.encode_pub(msg), max_bytes=MAX)
    assert isinstance(back, s.DiagMsg)
    assert back.data == {"slam": {"neff": 3.5, "hist": [0, 1, 2]}}
    with pytest.raises(s.SchemaError, match=r"diag\.slam\.bad"):
        s.encode_pub(s.DiagMsg(1, 2, 3.0, {"slam": {"bad": object()}}))


teleops = st.builds(
    s.TeleopCommand,
    seq=seqs,
    throttle_pct=st.integers(-100, 100),
    steering_pct=st.integers(-100, 100),
    enable=st.booleans(),
    estop=st.booleans(),
    headlights=st.booleans(),
    brake_light=st.booleans(),
    indicator_left=st.booleans(),
    indicator_right=st.booleans(),
    hazard=st.booleans(),
    buzzer=st.integers(0, 2),
)


@given(teleops)
def test_teleop_round_trip(cmd) -> None:
    assert s.decode(s.encode(cmd), max_bytes=MAX) == cmd


@given(seqs, st.booleans(), st.text(max_size=20))
def test_replies_round_trip(seq, flag, text) -> None:
    for msg in (
        s.SnapshotRequest(seq),
        s.PingRequest(seq),
        s.PongReply(seq, flag),
        s.AckReply(seq, flag, text),
        s.ErrorReply("invalid", text),
        s.SnapshotReply(seq, None),
    ):
        assert s.decode(s.encode(msg), max_bytes=MAX) == msg


def _raw(**body) -> bytes:
    return msgpack.packb({"v": [1, 0], **body}, use_bin_type=True)


def _reason(data: bytes) -> str:
    with pytest.raises(s.SchemaError) as info:
        s.decode(data, max_bytes=4096)
    return info.value.reason


def test_rejection_reasons() -> None:
    good = s.encode(s.TeleopCommand(seq=1, throttle_pct=10))
    assert _reason(b"\xc1garbage") == "malformed"
    assert _reason(msgpack.packb([1, 2])) == "malformed"
    assert _reason(msgpack.packb({"type": "teleop"})) == "malformed"  # no version
    assert _reason(_raw(type="fly")) == "unknown_type"
    assert _reason(b"x" * 5000) == "oversized"
    body = msgpack.unpackb(good)
    assert _reason(_raw(**{**body, "v": [1, 0], "throttle_pct": 101})) == "invalid"
    assert _reason(_raw(**{**body, "v": [1, 0], "enable": 1})) == "malformed"
    assert _reason(_raw(**{**body, "v": [1, 0], "buzzer": 3})) == "invalid"
    del body["estop"]
    assert _reason(_raw(**body)) == "malformed"


def test_version_mismatch_is_refused_clearly() -> None:
    data = msgpack.packb({"v": [2, 0], "type": "pose"})
    with pytest.raises(s.VersionMismatchError, match=r"schema 2\.0.*speaks 1\.2") as info:
        s.decode(data, max_bytes=MAX)
    assert info.value.reason == "version" and info.value.peer_version == (2, 0)
    assert isinstance(info.value, TransportError)
    # a newer minor version with extra keys is accepted
    pose = msgpack.unpackb(s.encode(s.PoseMsg(1, 1, 0.0, 1.0, 2.0, 0.5)))
    pose.update(v=[1, 7], covariance=[1, 2, 3])
    assert s.decode(msgpack.packb(pose), max_bytes=MAX) == s.PoseMsg(1, 1, 0.0, 1.0, 2.0, 0.5)


def test_map_rejects_inconsistent_tiles_and_zip_bombs() -> None:
    rc = np.array([[0, 0]], np.uint32)
    msg = s.MapMsg(1, 1, True, (0.0, 0.0), 0.1, 4, 4, 4, rc, np.zeros(16, np.int8))
    body = msgpack.unpackb(s.encode(msg, compression="none"))
    assert _reason(_raw(**{**body, "cells": b"\x00" * 15})) == "malformed"
    assert _reason(_raw(**{**body, "tile_rc": np.array([5, 0], "<u4").tobytes()})) == "invalid"
    assert _reason(_raw(**{**body, "resolution_m": 0.0})) == "invalid"

    bomb = zlib.compress(b"\x00" * 3_000_000, 9)
    assert len(bomb) < 4096
    assert _reason(_raw(**{**body, "compression": "zlib", "cells": bomb})) == "malformed"
    assert _reason(_raw(**{**body, "compression": "zlib", "cells": b"nope"})) == "malformed"


def test_pub_topic_must_match_type() -> None:
    frame = s.encode_pub(s.PoseMsg(1, 1, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(s.SchemaError) as info:
        s.decode_pub(b"diag\x00" + frame[5:], max_bytes=MAX)
    assert info.value.reason == "unknown_type"
    with pytest.raises(s.SchemaError):
        s.decode_pub(b"nonsense", max_bytes=MAX)


def test_encode_refuses_non_finite_pose() -> None:
    with pytest.raises(s.SchemaError, match="x_m"):
        s.encode_pub(s.PoseMsg(1, 1, 0.0, float("nan"), 0.0, 0.0))


@settings(max_examples=200)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash(data) -> None:
    for decoder in (s.decode, s.decode_pub):
        try:
            decoder(data, max_bytes=MAX)
        except s.SchemaError as exc:
            assert exc.reason in s.REJECT_REASONS


# ---------------------------------------------------------------- schema 1.1: pose odom, can


@given(seqs, finite, st.tuples(finite, finite, finite))
def test_pose_odom_keys_round_trip(seq, t, odom) -> None:
    msg = s.PoseMsg(1, seq, t, 1.0, 2.0, 0.5, 0.3, 0.1, odom)
    body = msgpack.unpackb(s.encode(msg))
    assert body["v"] == list(s.SCHEMA_VERSION) and s.SCHEMA_VERSION[0] == 1
    assert (body["odom_x_m"], body["odom_y_m"], body["odom_yaw_rad"]) == odom
    assert s.decode_pub(s.encode_pub(msg), max_bytes=MAX) == msg


def test_pose_of_a_1_0_daemon_has_no_odom_and_partial_odom_is_refused() -> None:
    body = msgpack.unpackb(s.encode(s.PoseMsg(1, 1, 0.0, 1.0, 2.0, 0.5, odom=(1.0, 2.0, 0.5))))
    old = {k: v for k, v in body.items() if not k.startswith("odom_")}
    old["v"] = [1, 0]
    got = s.decode(msgpack.packb(old), max_bytes=MAX)
    assert isinstance(got, s.PoseMsg) and got.odom is None
    del body["odom_yaw_rad"]
    assert _reason(msgpack.packb(body)) == "malformed"
    body["odom_yaw_rad"] = float("inf")
    assert _reason(msgpack.packb(body)) == "invalid"


def _can_msg(n: int = 3) -> s.CanMsg:
    odo = s.CanSeries(
        [10.0 + 0.01 * i for i in range(n)],
        {"gyro_z": [0.5 * i for i in range(n)], "wheel_speed": list(range(n))},
    )
    status = s.CanSeries([10.05], {"state": [2], "battery_mv": [7400]})
    return s.CanMsg(7, 4, 10.0 + 0.01 * (n - 1), {"ODOMETRY": odo, "STM32_STATUS": status}, 2)


def test_can_batch_round_trip() -> None:
    msg = _can_msg()
    frame = s.encode_pub(msg)
    assert frame.startswith(b"can\x00") and "can" in s.TOPICS
    got = s.decode_pub(frame, max_bytes=MAX)
    assert got == msg and len(got) == 4 and got.dropped == 2
    # integers stay integers (the Foxglove JSON matches the export's)
    assert isinstance(got.frames["ODOMETRY"].signals["wheel_speed"][1], int)
    assert s.topic_prefix("can") == b"can\x00"


def test_can_batch_is_validated() -> None:
    body = msgpack.unpackb(s.encode(_can_msg()))
    frames = body["frames"]
    short = {**frames, "ODOMETRY": {**frames["ODOMETRY"], "t_s": [1.0]}}
    assert _reason(_raw(**{**body, "frames": short})) == "malformed"
    bad = {"ODOMETRY": {"t_s": [1.0], "signals": {"gyro_z": ["x"]}}}
    assert _reason(_raw(**{**body, "frames": bad})) == "invalid"
    bad = {"ODOMETRY": {"t_s": [float("nan")], "signals": {}}}
    assert _reason(_raw(**{**body, "frames": bad})) == "invalid"
    huge = {"ODOMETRY": {"t_s": [1.0] * (s.MAX_CAN_FRAMES + 1), "signals": {}}}
    with pytest.raises(s.SchemaError) as info:
        s.decode(_raw(**{**body, "frames": huge}), max_bytes=MAX)
    assert info.value.reason == "invalid"
    assert _reason(_raw(**{**body, "frames": [1, 2]})) == "malformed"
    with pytest.raises(s.SchemaError):  # the sender refuses an oversized batch too
        s.encode(s.CanMsg(1, 1, 0.0, {"X": s.CanSeries([0.0] * (s.MAX_CAN_FRAMES + 1), {})}))


# ---------------------------------------------------------------- schema 1.2: explore


@given(seqs, st.sampled_from(s.EXPLORE_ACTIONS))
def test_explore_request_round_trip(seq, action) -> None:
    msg = s.ExploreRequest(seq, action)
    assert s.decode(s.encode(msg), max_bytes=MAX, allowed=("explore",)) == msg


def test_explore_reply_round_trip_and_bad_explore_requests_are_refused() -> None:
    reply = s.ExploreReply(3, False, "estop_latched", "paused", {"commands": 7, "goal": None})
    assert s.decode(s.encode(reply), max_bytes=MAX) == reply
    with pytest.raises(s.SchemaError) as info:
        s.encode(s.ExploreRequest(1, "fly"))
    assert info.value.reason == "invalid"
    for body, reason in (
        ({"seq": 1, "action": "fly"}, "invalid"),
        ({"seq": 1, "action": 3}, "malformed"),
        ({"seq": 1}, "malformed"),
        ({"seq": -1, "action": "start"}, "invalid"),
    ):
        raw = msgpack.packb({"v": [1, 2], "type": "explore", **body})
        with pytest.raises(s.SchemaError) as info:
            s.decode(raw, max_bytes=MAX)
        assert info.value.reason == reason, body
    too_many = {f"k{i}": i for i in range(s.MAX_EXPLORE_COUNTERS + 1)}
    raw = msgpack.packb(
        {"v": [1, 2], "type": "explore_status", "seq": 1, "accepted": True, "state": "idle",
         "counters": too_many}
    )  # fmt: skip
    with pytest.raises(s.SchemaError):
        s.decode(raw, max_bytes=MAX)


_junk = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                 max_size=4),
    max_leaves=10,
)  # fmt: skip


@given(
    st.sampled_from(["explore", "explore_status"]),
    st.dictionaries(
        st.sampled_from(["seq", "action", "accepted", "reason", "state", "counters", "x"]), _junk
    ),
)
def test_junk_explore_messages_are_refused_never_crash(kind, body) -> None:  # fmt: skip
    raw = msgpack.packb({"v": [1, 2], "type": kind, **body}, use_bin_type=True)
    try:
        msg = s.decode(raw, max_bytes=MAX)
    except s.SchemaError as exc:
        assert exc.reason in s.REJECT_REASONS
    else:
        assert isinstance(msg, s.ExploreRequest | s.ExploreReply)
        if isinstance(msg, s.ExploreRequest):
            assert msg.action in s.EXPLORE_ACTIONS
