"""The command socket and the PUB socket under attack: sessions, e-stop first, subscriptions.

Socket-free where the behaviour is the handler's (sessions, e-stop before every other check,
the release rule's input), real sockets where it is libzmq's (subscriptions, message size).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import psutil
import zmq

from carslam.transport import schema
from carslam.transport.publisher import StreamPublisher
from carslam.transport.server import CommandHandler
from tests.transport.conftest import make_config


def _send(h: CommandHandler, client: str, session: str, **kw):
    reply, cmd = h.handle(schema.encode(schema.TeleopCommand(**kw)), client, session=session)
    return schema.decode(reply, max_bytes=1 << 20), cmd


def test_restarted_client_new_session_estop_and_commands_accepted() -> None:
    h = CommandHandler(make_config(teleop_enabled=True))
    for seq in range(1, 50):
        assert _send(h, "key", "conn-1", seq=seq, throttle_pct=10, enable=True)[0].accepted
    # the client restarts: same CURVE key, new ZMTP connection, its seq starts at 1 again
    ack, cmd = _send(h, "key", "conn-2", seq=1, estop=True)
    assert ack.accepted and cmd is not None and cmd.estop and cmd.session == "conn-2"
    ack, cmd = _send(h, "key", "conn-2", seq=2, enable=False)
    assert ack.accepted and cmd is not None
    # within one session the sequence check still holds
    assert _send(h, "key", "conn-2", seq=2, enable=False)[0].reason == "stale_seq"


def test_estop_accepted_before_every_other_check() -> None:
    h = CommandHandler(make_config(teleop_enabled=True))
    assert _send(h, "a", "a1", seq=10, throttle_pct=30, enable=True)[0].accepted
    # a stale sequence number, another client holding the lease: an e-stop still goes through
    ack, cmd = _send(h, "a", "a1", seq=3, estop=True)
    assert ack.accepted and cmd is not None and cmd.estop
    ack, cmd = _send(h, "b", "b1", seq=0, estop=True)
    assert ack.accepted and cmd is not None and cmd.estop
    # and with teleop disabled (stopping is always allowed)
    off = CommandHandler(make_config(teleop_enabled=False))
    ack, cmd = _send(off, "c", "c1", seq=1, estop=True)
    assert ack.accepted and cmd is not None and cmd.estop
    assert _send(off, "c", "c1", seq=2, enable=True)[0].reason == "teleop_disabled"


def test_sessions_are_bounded() -> None:
    h = CommandHandler(make_config(teleop_enabled=True, teleop_lease_s=0.05))
    for i in range(5000):
        _send(h, "k", f"conn-{i}", seq=1, estop=True)
    assert len(h._last_seq) <= 64


def _rss() -> int:
    return int(psutil.Process(os.getpid()).memory_info().rss)


ATTACKER = """
import os, sys, time, zmq
ctx = zmq.Context()
s = ctx.socket(zmq.XSUB)
s.setsockopt(zmq.LINGER, 0)
s.connect(sys.argv[1])
time.sleep(0.2)
for i in range(int(sys.argv[2])):
    s.send(b"\\x01" + b"%06d" % i + os.urandom(4000))
time.sleep(0.5)
print("done", flush=True)
"""


def test_xpub_keeps_only_known_topic_subscriptions() -> None:
    """1,500 distinct 4 KB subscriptions (from another process) once cost +193 MiB here."""
    ctx = zmq.Context()
    pub = StreamPublisher(ctx, make_config())
    good = ctx.socket(zmq.SUB)
    good.setsockopt(zmq.LINGER, 0)
    good.setsockopt(zmq.SUBSCRIBE, b"diag\x00")
    good.connect(pub.endpoint)
    try:
        time.sleep(0.2)
        pub.poll_subscriptions()
        rss0 = _rss()
        attacker = subprocess.Popen(
            [sys.executable, "-c", ATTACKER, pub.endpoint, "1500"], stdout=subprocess.PIPE
        )
        while attacker.poll() is None:
            pub.publish_diag({"t": time.monotonic()})
            time.sleep(0.005)
        for _ in range(50):
            pub.publish_diag({"end": True})
            time.sleep(0.005)
        grew_mib = (_rss() - rss0) / 2**20
        assert grew_mib < 30, f"RSS grew {grew_mib:.0f} MiB"
        assert set(pub.subscriptions) <= {"diag", ""}, list(pub.subscriptions)[:5]
        # the honest subscriber still gets its topic
        assert good.poll(2000)
        assert good.recv().startswith(b"diag\x00")
    finally:
        good.close(0)
        pub.close()
        ctx.term()


def test_junk_subscriptions_refused_and_counted() -> None:
    ctx = zmq.Context()
    pub = StreamPublisher(ctx, make_config())
    sub = ctx.socket(zmq.XSUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(pub.endpoint)
    try:
        time.sleep(0.2)
        for i in range(200):
            sub.send(b"\x01junk" + str(i).encode())
        sub.send(b"\x01pose\x00")
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and pub.stats["subscriptions_refused"] < 200:
            pub.poll_subscriptions()
            time.sleep(0.01)
        assert pub.stats["subscriptions_refused"] == 200
        assert pub.subscriptions["pose"] == 1 and len(pub.subscriptions) == 1
    finally:
        sub.close(0)
        pub.close()
        ctx.term()
