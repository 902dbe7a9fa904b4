"""The client side of carslam's streams: what the viewer (or any tool) connects with.

:class:`StreamClient` opens three sockets to the daemon:

- a SUB for ``pose`` alone with ``ZMQ_CONFLATE`` (only the newest pose is kept: a slow viewer
  draws the current pose, never a backlog; pose is one frame, so conflation is allowed),
- a SUB for ``scan``, ``map`` and ``diag`` (in order, per-topic sequence numbers: gaps are
  counted as ``missed_<topic>``) -- and ``can`` while :meth:`StreamClient.subscribe_can` is
  on (the daemon batches its CAN frames only while someone subscribes: off by default; the
  batches wait in :attr:`StreamClient.can`, bounded, oldest dropped and counted),
- a DEALER to the ROUTER for snapshot requests, teleop commands and explore requests.

The map is rebuilt with :class:`~carslam.transport.mapstream.MapAssembler` (the clone
pattern): whenever it needs a snapshot — at start, after a gap, after a daemon restart — one is
requested (again after ``snapshot_retry_s`` if no answer came).  Malformed messages are counted
in :attr:`StreamClient.stats` (``rejected_<reason>``) and skipped; a daemon speaking another
major schema version raises :class:`~carslam.transport.schema.VersionMismatchError`.

Endpoint convention (``carslam viewer --connect``): for ``tcp://HOST:PORT`` the PUB socket is
PORT and the ROUTER PORT + 1; for ``ipc://PATH`` and ``inproc://NAME`` they are ``PATH.pub``
and ``PATH.router``.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, TypeVar

import zmq

from carslam.errors import TransportError
from carslam.transport import schema
from carslam.transport.config import router_endpoint_for
from carslam.transport.curve import ClientSecurity
from carslam.transport.mapstream import MapAssembler

_MsgT = TypeVar("_MsgT")

#: largest message a client accepts by default (a snapshot of a big map is a few MB)
CLIENT_MAX_MESSAGE_BYTES = 64 << 20
TRAJECTORY_POSES = 20_000
#: ``can`` batches kept until the caller takes them (10 s of the daemon's 10 Hz batches)
CAN_BATCHES = 100


def sync_context(ctx: zmq.Context[Any]) -> zmq.Context[Any]:
    """``ctx`` itself if it is a plain context, else a plain shadow of the same libzmq context
    (sockets of a shadow are not closed by ``ctx.destroy()``: close them yourself)."""
    if type(ctx) is zmq.Context:
        return ctx
    return zmq.Context.shadow(ctx.underlying)


def derive_endpoints(base: str) -> tuple[str, str]:
    """(pub, router) endpoints of a base endpoint (see the module docstring)."""
    scheme, sep, rest = base.partition("://")
    if not sep or not rest:
        raise TransportError(f"--connect {base!r}: expected tcp://HOST:PORT or ipc://PATH")
    if scheme == "tcp":
        try:
            return base, router_endpoint_for(base)
        except ValueError as exc:
            raise TransportError(f"--connect {base!r}: {exc}") from None
    if scheme in ("ipc", "inproc"):
        return f"{base}.pub", f"{base}.router"
    raise TransportError(f"--connect {base!r}: unsupported transport {scheme!r}")


class StreamClient:
    """Subscribe to a daemon's streams and talk to its ROUTER (synchronous; call :meth:`poll`)."""

    def __init__(
        self,
        pub_endpoint: str,
        router_endpoint: str,
        *,
        ctx: zmq.Context[Any] | None = None,
        security: ClientSecurity | None = None,
        max_message_bytes: int = CLIENT_MAX_MESSAGE_BYTES,
        snapshot_retry_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_message_bytes = max_message_bytes
        self.snapshot_retry_s = snapshot_retry_s
        self.clock = clock
        self._own_ctx = ctx is None
        self.ctx: zmq.Context[Any] = zmq.Context() if ctx is None else sync_context(ctx)
        self.stats: Counter[str] = Counter()
        self.map = MapAssembler()
        self.pose: schema.PoseMsg | None = None
        #: (x_m, y_m) of the poses received, oldest first (bounded)
        self.trajectory: deque[tuple[float, float]] = deque(maxlen=TRAJECTORY_POSES)
        self.scan: schema.ScanMsg | None = None
        self.diag: schema.DiagMsg | None = None
        #: ``can`` batches received and not yet taken (while subscribed), oldest first
        self.can: deque[schema.CanMsg] = deque()
        self.can_subscribed = False
        self.last_ack: schema.AckReply | None = None
        self.pong: schema.PongReply | None = None
        self.last_error: schema.ErrorReply | None = None
        #: the newest answer to :meth:`explore` (schema 1.2)
        self.explore_status: schema.ExploreReply | None = None
        self._last_seq: dict[str, tuple[int, int]] = {}
        self._req_seq = 0
        self._cmd_seq = 0
        self._snapshot_pending: tuple[int, float] | None = None
        self._sockets: list[zmq.Socket[Any]] = []
        try:
            self.pose_sock = self._socket(zmq.SUB, security, conflate=True)
            self.pose_sock.setsockopt(zmq.SUBSCRIBE, schema.topic_prefix("pose"))
            self.data_sock = self._socket(zmq.SUB, security)
            for topic in ("scan", "map", "diag"):
                self.data_sock.setsockopt(zmq.SUBSCRIBE, schema.topic_prefix(topic))
            self.dealer = self._socket(zmq.DEALER, security)
            self.dealer.setsockopt(zmq.SNDHWM, 10)
            self._connect(self.pose_sock, pub_endpoint)
            self._connect(self.data_sock, pub_endpoint)
            self._connect(self.dealer, router_endpoint)
        except BaseException:
            self.close()
            raise
        self.poller = zmq.Poller()
        for sock in (self.pose_sock, self.data_sock, self.dealer):
            self.poller.register(sock, zmq.POLLIN)
        self.pub_endpoint, self.router_endpoint = pub_endpoint, router_endpoint

    def _socket(
        self, kind: int, security: ClientSecurity | None, *, conflate: bool = False
    ) -> zmq.Socket[Any]:
        sock = self.ctx.socket(kind)
        self._sockets.append(sock)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        if conflate:
            sock.setsockopt(zmq.CONFLATE, 1)
        if security is not None:
            security.apply(sock)
        return sock

    @staticmethod
    def _connect(sock: zmq.Socket[Any], endpoint: str) -> None:
        try:
            sock.connect(endpoint)
        except zmq.ZMQError as exc:
            raise TransportError(f"cannot connect to {endpoint!r}: {exc}") from None

    # ------------------------------------------------------------------ receiving

    def poll(self, timeout_s: float = 0.0, max_messages: int = 2000) -> int:
        """Handle the messages waiting (up to ``max_messages``, so a flood cannot starve the
        caller), waiting up to ``timeout_s`` for the first one; returns how many."""
        self._maybe_request_snapshot()
        n = 0
        events = dict(self.poller.poll(int(timeout_s * 1000)))
        while events and n < max_messages:
            for sock in events:
                while n < max_messages:
                    try:
                        data = sock.recv(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    n += 1
                    if sock is self.dealer:
                        self._on_reply(data)
                    else:
                        self._on_pub(data)
            self._maybe_request_snapshot()
            events = dict(self.poller.poll(0))
        return n

    def _counted(self, decode: Callable[[], _MsgT]) -> _MsgT | None:
        """``decode()``; a bad message is counted (``rejected_<reason>``) and gives ``None``, a
        schema major-version mismatch is counted (``rejected_version``) and raised."""
        try:
            return decode()
        except schema.VersionMismatchError:
            self.stats["rejected_version"] += 1
            raise
        except schema.SchemaError as exc:
            self.stats[f"rejected_{exc.reason}"] += 1
            return None

    def _on_pub(self, data: bytes) -> None:
        msg = self._counted(
            lambda: schema.decode_pub(data, max_bytes=self.max_message_bytes, where="daemon stream")
        )
        if msg is None:
            return
        topic = msg.TYPE
        self.stats[f"received_{topic}"] += 1
        if isinstance(msg, schema.PoseMsg):
            self.pose = msg
            self.trajectory.append((msg.x_m, msg.y_m))
            return
        if isinstance(msg, schema.MapMsg):
            self.map.on_message(msg)
            return
        last = self._last_seq.get(topic)
        if last is not None and last[0] == msg.stream and msg.seq > last[1] + 1:
            self.stats[f"missed_{topic}"] += msg.seq - last[1] - 1
        self._last_seq[topic] = (msg.stream, msg.seq)
        if isinstance(msg, schema.ScanMsg):
            self.scan = msg
        elif isinstance(msg, schema.DiagMsg):
            self.diag = msg
        elif isinstance(msg, schema.CanMsg):
            if len(self.can) >= CAN_BATCHES:
                self.can.popleft()
                self.stats["can_batches_dropped"] += 1
            self.can.append(msg)

    def subscribe_can(self, on: bool = True) -> None:
        """Subscribe to (or leave) the daemon's ``can`` topic (schema 1.1; an older daemon
        never sends it).  The daemon sends it only while some client is subscribed."""
        if on == self.can_subscribed:
            return
        option = zmq.SUBSCRIBE if on else zmq.UNSUBSCRIBE
        self.data_sock.setsockopt(option, schema.topic_prefix("can"))
        self.can_subscribed = on
        self._last_seq.pop("can", None)  # the batches in between were not for us
        if not on:
            self.can.clear()

    def _on_reply(self, data: bytes) -> None:
        msg = self._counted(
            lambda: schema.decode(
                data,
                max_bytes=self.max_message_bytes,
                where="daemon reply",
                allowed=("snapshot", "pong", "ack", "explore_status", "error"),
            )
        )
        if msg is None:
            return
        if isinstance(msg, schema.SnapshotReply):
            # any answer to one of our requests will do while we still need one: under load a
            # reply can take longer than snapshot_retry_s, and insisting on the newest request's
            # answer would then refuse every reply
            if self._snapshot_pending is not None and self.map.need_snapshot:
                self._snapshot_pending = None
                self.map.on_snapshot(msg.map)
            else:
                self.stats["stale_snapshots"] += 1
        elif isinstance(msg, schema.AckReply):
            self.last_ack = msg
            self.stats["acks" if msg.accepted else f"nacks_{msg.reason}"] += 1
        elif isinstance(msg, schema.ExploreReply):
            self.explore_status = msg
            self.stats["explore_replies" if msg.accepted else f"explore_nacks_{msg.reason}"] += 1
        elif isinstance(msg, schema.PongReply):
            self.pong = msg
        elif isinstance(msg, schema.ErrorReply):
            self.last_error = msg
            self.stats[f"errors_{msg.reason}"] += 1
            if msg.reason == "version":
                raise TransportError(f"the daemon refused this client: {msg.detail}")

    # ------------------------------------------------------------------ sending

    def _send(self, msg: schema.Request) -> bool:
        try:
            self.dealer.send(schema.encode(msg), zmq.NOBLOCK)
        except zmq.Again:
            self.stats["send_dropped"] += 1
            return False
        return True

    def _next_req(self) -> int:
        self._req_seq += 1
        return self._req_seq

    def request_snapshot(self) -> None:
        seq = self._next_req()
        if self._send(schema.SnapshotRequest(seq)):
            self._snapshot_pending = (seq, self.clock())
            self.stats["snapshot_requests"] += 1

    def _maybe_request_snapshot(self) -> None:
        if not self.map.need_snapshot:
            return
        pending = self._snapshot_pending
        if pending is None or self.clock() - pending[1] > self.snapshot_retry_s:
            self.request_snapshot()

    def ping(self) -> None:
        self._send(schema.PingRequest(self._next_req()))

    def send_command(self, **fields: Any) -> schema.TeleopCommand:
        """Send a teleop command (fields of TeleopCommand but ``seq``); returns what was sent."""
        self._cmd_seq += 1
        cmd = schema.TeleopCommand(seq=self._cmd_seq, **fields)
        if self._send(cmd):
            self.stats["commands_sent"] += 1
        return cmd

    def explore(self, action: str) -> schema.ExploreRequest:
        """Ask the daemon's explorer to ``start`` / ``pause`` / ``stop``, or for its ``status``;
        the answer arrives in :attr:`explore_status` (its ``seq`` is the request's).  Shares the
        sequence numbers of :meth:`send_command` (the daemon checks them per session)."""
        self._cmd_seq += 1
        req = schema.ExploreRequest(self._cmd_seq, action)
        schema.encode(req)  # an unknown action raises SchemaError here, before anything is sent
        if self._send(req):
            self.stats["explore_requests"] += 1
        return req

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        for sock in self._sockets:
            sock.close(0)
        self._sockets.clear()
        if self._own_ctx:
            self.ctx.term()

    def __enter__(self) -> StreamClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def explore_request(
    router_endpoint: str,
    action: str,
    *,
    security: ClientSecurity | None = None,
    timeout_s: float = 3.0,
    ctx: zmq.Context[Any] | None = None,
) -> schema.ExploreReply:
    """One ``explore`` request on a fresh DEALER connection (``carslam explore``): the reply.

    A new connection is a new session, so its ``seq`` starts at 1.  Raises
    :class:`TransportError` when no answer comes within ``timeout_s`` (daemon not running,
    wrong endpoint, or CURVE keys it does not accept: then it never answers) or the daemon
    answered with an ``error``."""
    req = schema.ExploreRequest(1, action)
    body = schema.encode(req)  # an unknown action raises SchemaError before anything is sent
    own = ctx is None
    context: zmq.Context[Any] = zmq.Context() if ctx is None else sync_context(ctx)
    sock = context.socket(zmq.DEALER)
    try:
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, 1 << 20)
        if security is not None:
            security.apply(sock)
        StreamClient._connect(sock, router_endpoint)
        sock.send(body)
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sock.poll(int(left * 1000) + 1, zmq.POLLIN):
                raise TransportError(
                    f"no answer from {router_endpoint} within {timeout_s:g} s (is the daemon "
                    "running there? with CURVE: are the keys right?)"
                )
            msg = schema.decode(
                sock.recv(),
                max_bytes=1 << 20,
                where="daemon reply",
                allowed=("explore_status", "error"),
            )
            if isinstance(msg, schema.ErrorReply):
                raise TransportError(f"the daemon refused the request: {msg.reason}: {msg.detail}")
            if isinstance(msg, schema.ExploreReply) and msg.seq == req.seq:
                return msg
    finally:
        sock.close(0)
        if own:
            context.term()
