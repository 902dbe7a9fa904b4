"""The daemon's ROUTER side: map snapshots for late joiners and teleop commands.

Clients (DEALER or REQ sockets) send one msgpack request per message (schema in
docs/transport.md): ``snapshot_req`` is answered here from the snapshot provider (the ZeroMQ
guide's clone pattern: the reply is a keyframe tagged with the map sequence number the
subscriber continues from), ``ping`` with the schema version and whether teleop is on, and
``teleop`` with an ``ack`` — and, if accepted, the :class:`~carslam.transport.schema.TeleopCommand`
is what :meth:`CommandServer.recv` returns to the daemon — and ``explore`` (schema 1.2) with an
``explore_status`` from the daemon's :data:`ExploreHook` (:attr:`CommandHandler.explore`).

Every message is checked before it is used: its size before it is copied
(:data:`MAX_REQUEST_BYTES`; libzmq itself drops a peer sending more, ``ZMQ_MAXMSGSIZE``), the
peer's rate (:data:`PEER_RATE_HZ`, burst :data:`PEER_BURST`; over it a message is dropped
unread and counted in ``dropped_rate_limited`` -- unless it is a small e-stop), msgpack, major
version, type, field types and ranges.  **An ``estop`` is accepted before any other check**
(sequence, lease, even ``teleop_enabled = false``): stopping is always allowed.  Then the
sequence number, per **session** -- one ZMTP connection, i.e. one ROUTER routing id: a
command not newer than the session's last is ``stale_seq``, and a client that restarts (same
CURVE key, new connection) starts a new session with ``seq`` from 1.  Teleop is arbitrated by
a lease on the *client* (the CURVE key, or without CURVE the connection: its routing id tagged
with a random tag of this server's run, as libzmq's routing ids repeat from run to run, so a
connection of an earlier run is never taken for one of this run): the client that
drives keeps control while it sends commands at least every ``teleop_lease_s``; others get
``not_in_control``.  Every rejection is answered with its reason and counted in
:attr:`CommandServer.stats` as ``rejected_<reason>``; nothing a client sends can crash the
server, and a flood cannot hold the event loop: :meth:`CommandServer.recv` yields to it every
:data:`YIELD_EVERY` messages.  With CURVE (carslam.transport.curve) unknown clients cannot
even connect, and the command's ``client`` is the client's Z85 public key.

``explore`` is authorised like teleop: ``status`` is always answered (it changes nothing);
``pause`` and ``stop`` are accepted before any other check, as an e-stop is (stopping is always
allowed); ``start`` needs ``teleop_enabled``, a sequence number newer than the session's last
(teleop and explore share it) and that no other client holds the teleop lease -- it does not
take the lease itself, so any human command afterwards reaches the daemon and pauses the
explorer.  The hook has the last word (an e-stop latched: ``estop_latched``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import Any, cast

import zmq
import zmq.asyncio

from carslam.transport import schema
from carslam.transport.config import TransportConfig
from carslam.transport.curve import check_security
from carslam.transport.mapstream import MapState, snapshot_message
from carslam.transport.publisher import ZMTP_HEARTBEAT_OPTIONS, close_bound, open_bound

log = logging.getLogger(__name__)

SnapshotProvider = Callable[[], MapState | None]
#: the daemon's side of ``explore``: ``hook(action, client)`` -> (accepted, reason, state,
#: counters); ``action`` is one of :data:`~carslam.transport.schema.EXPLORE_ACTIONS`
ExploreHook = Callable[[str, str], tuple[bool, str, str, dict[str, Any]]]
#: how many clients' last sequence numbers are remembered
MAX_CLIENTS = 64
REQUEST_TYPES = ("teleop", "snapshot_req", "ping", "explore")
#: replies queued per client at most (further replies are dropped and counted)
ROUTER_SNDHWM = 20
#: the largest request (teleop, snapshot_req, ping, explore are all < 300 bytes): a bigger one is
#: answered ``oversized`` without being copied; libzmq drops a peer sending more than
#: :data:`MAX_WIRE_BYTES` before storing it (ZMQ_MAXMSGSIZE)
MAX_REQUEST_BYTES = 4096
MAX_WIRE_BYTES = 4 * MAX_REQUEST_BYTES
#: messages queued per peer at most (with MAX_WIRE_BYTES: <= 1.6 MB per peer)
ROUTER_RCVHWM = 100
#: requests per second and burst per peer (connection); a viewer sends 20-50 Hz
PEER_RATE_HZ = 200.0
PEER_BURST = 100.0
#: how many peers' rate buckets are kept (least recently heard forgotten first)
MAX_PEERS = 256
#: :meth:`CommandServer.recv` gives the event loop a turn at least every this many messages
YIELD_EVERY = 4
#: a run of messages handled back to back for this long is followed by a pause of
#: :data:`FLOOD_PAUSE_S` (the loop's other work and the process's threads get the CPU: a
#: flood takes at most ~70 % of the loop, and libzmq's RCVHWM pushes back on the sender)
FLOOD_BURST_S = 0.005
FLOOD_PAUSE_S = 0.002
#: a rate-limited message this small that mentions ``estop`` is still decoded (and obeyed)
ESTOP_PEEK_BYTES = 512


class TokenBuckets:
    """Per-peer token buckets: ``allow(peer, now_s)`` spends one token or says no."""

    def __init__(self, rate_hz: float, burst: float, max_peers: int = MAX_PEERS) -> None:
        self.rate_hz = rate_hz
        self.burst = burst
        self.max_peers = max_peers
        self._buckets: OrderedDict[bytes, tuple[float, float]] = OrderedDict()

    def allow(self, peer: bytes, now_s: float) -> bool:
        tokens, t = self._buckets.get(peer, (self.burst, now_s))
        tokens = min(self.burst, tokens + max(0.0, now_s - t) * self.rate_hz)
        ok = tokens >= 1.0
        self._buckets[peer] = (tokens - 1.0 if ok else tokens, now_s)
        self._buckets.move_to_end(peer)
        while len(self._buckets) > self.max_peers:
            self._buckets.popitem(last=False)
        return ok

    def __len__(self) -> int:
        return len(self._buckets)


class CommandHandler:
    """The socket-free core of :class:`CommandServer` (what the tests drive directly)."""

    def __init__(
        self,
        config: TransportConfig,
        snapshot_provider: SnapshotProvider | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.snapshot_provider = snapshot_provider
        self.clock = clock
        self.stats: Counter[str] = Counter()
        self._last_seq: OrderedDict[str, int] = OrderedDict()
        self.controller: str | None = None
        self._controller_t_s = -1e300
        self._snapshot_cache: tuple[int, int, bytes] | None = None
        #: the daemon's explorer (None: ``explore`` is answered ``explore_unavailable``)
        self.explore: ExploreHook | None = None

    def handle(
        self, body: bytes, client: str, *, session: str | None = None
    ) -> tuple[bytes, schema.TeleopCommand | None]:
        """(reply bytes, accepted command or None) for one request from ``client`` (its
        identity: CURVE key or routing id) over ``session`` (its connection; default
        ``client``)."""
        self.stats["received"] += 1
        try:
            req = schema.decode(
                body,
                max_bytes=min(self.config.max_message_bytes, MAX_REQUEST_BYTES),
                where=f"request from {client[:16]}",
                allowed=REQUEST_TYPES,
            )
        except schema.SchemaError as exc:
            return self._error(exc.reason, str(exc)), None
        if isinstance(req, schema.SnapshotRequest):
            self.stats["snapshots"] += 1
            return self._snapshot_reply(req.seq), None
        if isinstance(req, schema.PingRequest):
            self.stats["pings"] += 1
            return schema.encode(schema.PongReply(req.seq, self.config.teleop_enabled)), None
        if isinstance(req, schema.ExploreRequest):
            return self._explore(req, client, client if session is None else session), None
        assert isinstance(req, schema.TeleopCommand)
        return self._teleop(req, client, client if session is None else session)

    def _lease_free(self, client: str) -> bool:
        return (
            self.controller is None
            or self.controller == client
            or self.clock() - self._controller_t_s > self.config.teleop_lease_s
        )

    def _explore(self, req: schema.ExploreRequest, client: str, session: str) -> bytes:
        self.stats["explore_requests"] += 1
        hook = self.explore
        if hook is None:
            self.stats["rejected_explore_unavailable"] += 1
            return schema.encode(
                schema.ExploreReply(req.seq, False, "explore_unavailable", "unavailable")
            )
        last = self._last_seq.get(session)
        reason = ""
        if req.action in ("pause", "stop"):  # stopping is always allowed
            self._remember(session, max(req.seq, last if last is not None else req.seq))
        elif req.action == "start":
            if not self.config.teleop_enabled:
                reason = "teleop_disabled"
            elif last is not None and req.seq <= last:
                reason = "stale_seq"
            elif not self._lease_free(client):
                reason = "not_in_control"
            else:
                self._remember(session, req.seq)
        if reason:
            self.stats[f"rejected_{reason}"] += 1
            _, _, state, counters = hook("status", client)
            return schema.encode(schema.ExploreReply(req.seq, False, reason, state, counters))
        accepted, reason, state, counters = hook(req.action, client)
        if not accepted:
            self.stats[f"rejected_{reason}"] += 1
        return schema.encode(schema.ExploreReply(req.seq, accepted, reason, state, counters))

    def _teleop(
        self, cmd: schema.TeleopCommand, client: str, session: str
    ) -> tuple[bytes, schema.TeleopCommand | None]:
        accepted = dataclasses.replace(cmd, client=client, session=session)
        last = self._last_seq.get(session)
        if cmd.estop:  # before every other check: stopping is always allowed
            self._remember(session, max(cmd.seq, last if last is not None else cmd.seq))
            self.stats["accepted"] += 1
            self.stats["estops"] += 1
            return schema.encode(schema.AckReply(cmd.seq, True)), accepted
        if not self.config.teleop_enabled:
            return self._nack(cmd.seq, "teleop_disabled"), None
        if last is not None and cmd.seq <= last:
            return self._nack(cmd.seq, "stale_seq"), None
        if not self._lease_free(client):
            return self._nack(cmd.seq, "not_in_control"), None
        self._remember(session, cmd.seq)
        self.controller, self._controller_t_s = client, self.clock()
        self.stats["accepted"] += 1
        return schema.encode(schema.AckReply(cmd.seq, True)), accepted

    def _remember(self, session: str, seq: int) -> None:
        self._last_seq[session] = seq
        self._last_seq.move_to_end(session)
        while len(self._last_seq) > MAX_CLIENTS:
            self._last_seq.popitem(last=False)

    def _snapshot_reply(self, seq: int) -> bytes:
        state = self.snapshot_provider() if self.snapshot_provider is not None else None
        if state is None:
            return schema.encode(schema.SnapshotReply(seq, None))
        cache = self._snapshot_cache
        if cache is None or cache[:2] != (state.stream, state.seq):
            msg = snapshot_message(state, self.config.map_tile_cells)
            packed = schema.pack_map(msg, compression=self.config.map_compression)
            self._snapshot_cache = cache = (state.stream, state.seq, packed)
        return schema.encode_snapshot_reply(seq, cache[2])

    def _nack(self, seq: int, reason: str) -> bytes:
        self.stats[f"rejected_{reason}"] += 1
        return schema.encode(schema.AckReply(seq, False, reason))

    def _error(self, reason: str, detail: str) -> bytes:
        self.stats[f"rejected_{reason}"] += 1
        n = self.stats[f"rejected_{reason}"]
        if n & (n - 1) == 0:
            log.warning("transport: rejected request (%s, %d so far): %s", reason, n, detail)
        return schema.encode(schema.ErrorReply(reason, detail[:200]))


class CommandServer:
    """``CommandServer(ctx, config, snapshot_provider)``: the ROUTER socket of the daemon.

    ``await server.recv()`` (or ``async for cmd in server``) answers snapshot and ping requests
    itself and returns the next accepted :class:`TeleopCommand`.  Refuses to start (raises
    :class:`~carslam.transport.curve.TransportSecurityError`) when teleop would be reachable
    from the network without CURVE.
    """

    def __init__(
        self,
        ctx: zmq.Context[Any],
        config: TransportConfig,
        snapshot_provider: SnapshotProvider | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.handler = CommandHandler(config, snapshot_provider, clock=clock)
        self._security = check_security(config)
        self._ctx = (
            ctx
            if isinstance(ctx, zmq.asyncio.Context)
            else zmq.asyncio.Context.shadow(ctx.underlying)
        )
        sock = open_bound(
            self._ctx,
            zmq.ROUTER,
            [
                (zmq.LINGER, 0),
                (zmq.MAXMSGSIZE, MAX_WIRE_BYTES),
                # replies may be whole-map snapshots: a small queue bounds the memory they take
                (zmq.SNDHWM, ROUTER_SNDHWM),
                (zmq.RCVHWM, ROUTER_RCVHWM),
                *ZMTP_HEARTBEAT_OPTIONS,
            ],
            self._security,
            config.router_endpoint,
            "router_endpoint",
        )
        self._sock = sock
        #: the bound endpoint (a ``tcp://host:*`` wildcard resolved to its port)
        self.endpoint: str = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.closed = False
        self._clock = clock
        self._buckets = TokenBuckets(PEER_RATE_HZ, PEER_BURST)
        #: without CURVE a client is its connection, named by the routing id libzmq gave it;
        #: those ids repeat from run to run (the first peer of every fresh ROUTER gets
        #: 006b8b4567), so each is tagged with this run's random tag: an identity saved by an
        #: earlier run (the e-stop latch's ``by``) never matches a connection of this one
        self.run_tag = os.urandom(4).hex()
        self._since_yield = 0
        self._burst_start: float | None = None

    @property
    def stats(self) -> Counter[str]:
        """received, accepted, snapshots, pings, rejected_<reason>..."""
        return self.handler.stats

    async def recv(self) -> schema.TeleopCommand:
        """The next accepted teleop command (answers every other request meanwhile).

        pyzmq's ``recv_multipart`` completes at once while messages are queued, so a flood
        would never give the loop a turn: this yields every :data:`YIELD_EVERY` messages."""
        while True:
            self._since_yield += 1
            if self._since_yield >= YIELD_EVERY:
                self._since_yield = 0
                await asyncio.sleep(0)
            now = time.perf_counter()
            if self._burst_start is None:
                self._burst_start = now
            elif now - self._burst_start > FLOOD_BURST_S:
                self.handler.stats["flood_pauses"] += 1
                await asyncio.sleep(FLOOD_PAUSE_S)
                self._burst_start = time.perf_counter()
            fut = cast("asyncio.Future[list[Any]]", self._sock.recv_multipart(copy=False))
            if not fut.done():  # the queue is empty: no burst in progress
                self._burst_start = None
            frames = await fut
            cmd = await self._serve(frames)
            if cmd is not None:
                return cmd

    def _limited(self, identity: bytes, body_frame: Any) -> bool:
        """Over the peer's rate: drop (counted) unless it is a small e-stop."""
        if self._buckets.allow(identity, self._clock()):
            return False
        size = len(body_frame.buffer)
        if size <= ESTOP_PEEK_BYTES and b"estop" in body_frame.bytes:
            self.handler.stats["rate_limited_estop_peeked"] += 1
            return False
        self.handler.stats["dropped_rate_limited"] += 1
        n = self.handler.stats["dropped_rate_limited"]
        if n & (n - 1) == 0:
            log.warning(
                "transport: peer %s over %.0f requests/s: dropped (%d so far)",
                identity.hex()[:16],
                PEER_RATE_HZ,
                n,
            )
        return True

    async def _serve(self, frames: list[Any]) -> schema.TeleopCommand | None:
        identity = frames[0].bytes
        if len(frames) in (2, 3) and self._limited(identity, frames[-1]):
            return None
        # DEALER: [id, body]; REQ: [id, b"", body]
        if len(frames) == 2:
            envelope, body_frame = [identity], frames[1]
        elif len(frames) == 3 and len(frames[1].bytes) == 0:
            envelope, body_frame = [identity, b""], frames[2]
        else:
            self.handler.stats["received"] += 1
            reply = self.handler._error("malformed", f"{len(frames)} frames, expected 1 body")
            await self._reply(envelope=[identity], reply=reply)
            return None
        session = client = f"{identity.hex()}.{self.run_tag}"
        if self._security is not None:
            with contextlib.suppress(zmq.ZMQError, AttributeError):
                client = body_frame.get("User-Id")
        size = len(body_frame.buffer)
        limit = min(self.config.max_message_bytes, MAX_REQUEST_BYTES)
        if size > limit:  # checked before the frame is copied
            self.handler.stats["received"] += 1
            reply = self.handler._error("oversized", f"{size} bytes > {limit}")
            await self._reply(envelope=envelope, reply=reply)
            return None
        reply, cmd = self.handler.handle(body_frame.bytes, client, session=session)
        await self._reply(envelope=envelope, reply=reply)
        return cmd

    async def _reply(self, *, envelope: list[bytes], reply: bytes) -> None:
        try:
            await self._sock.send_multipart([*envelope, reply], flags=zmq.NOBLOCK)
        except zmq.ZMQError as exc:  # peer gone or its queue full: it will ask again
            self.handler.stats["reply_dropped"] += 1
            log.debug("transport: reply dropped: %s", exc)

    def __aiter__(self) -> CommandServer:
        return self

    async def __anext__(self) -> schema.TeleopCommand:
        return await self.recv()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        close_bound(self._ctx, self._sock, self._security)
