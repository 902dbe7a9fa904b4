"""The daemon's ROUTER side: map snapshots for late joiners and teleop commands.

Clients (DEALER or REQ sockets) send one msgpack request per message (schema in
docs/transport.md): ``snapshot_req`` is answered here from the snapshot provider (the ZeroMQ
guide's clone pattern: the reply is a keyframe tagged with the map sequence number the
subscriber continues from), ``ping`` with the schema version and whether teleop is on, and
``teleop`` with an ``ack`` — and, if accepted, the :class:`~carslam.transport.schema.TeleopCommand`
is what :meth:`CommandServer.recv` returns to the daemon.

Every message is checked before it is used: size (``max_message_bytes``; libzmq itself drops a
peer sending more than twice that), msgpack, major version, type, field types and ranges,
per-client sequence numbers (a command not newer than the client's last is ``stale_seq``).
Teleop is arbitrated by a lease: the client that drives keeps control while it sends commands
at least every ``teleop_lease_s``; others get ``not_in_control`` — except that an ``estop`` is
accepted from any client.  Every rejection is answered with its reason and counted in
:attr:`CommandServer.stats` as ``rejected_<reason>``; nothing a client sends can crash the
server.  With CURVE (carslam.transport.curve) unknown clients cannot even connect, and the
command's ``client`` is the client's Z85 public key.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import Any

import zmq
import zmq.asyncio

from carslam.transport import schema
from carslam.transport.config import TransportConfig
from carslam.transport.curve import check_security
from carslam.transport.mapstream import MapState, snapshot_message
from carslam.transport.publisher import close_bound, open_bound

log = logging.getLogger(__name__)

SnapshotProvider = Callable[[], MapState | None]
#: how many clients' last sequence numbers are remembered
MAX_CLIENTS = 64
REQUEST_TYPES = ("teleop", "snapshot_req", "ping")
#: replies queued per client at most (further replies are dropped and counted)
ROUTER_SNDHWM = 20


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

    def handle(self, body: bytes, client: str) -> tuple[bytes, schema.TeleopCommand | None]:
        """(reply bytes, accepted command or None) for one request from ``client``."""
        self.stats["received"] += 1
        try:
            req = schema.decode(
                body,
                max_bytes=self.config.max_message_bytes,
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
        assert isinstance(req, schema.TeleopCommand)
        return self._teleop(req, client)

    def _teleop(
        self, cmd: schema.TeleopCommand, client: str
    ) -> tuple[bytes, schema.TeleopCommand | None]:
        if not self.config.teleop_enabled:
            return self._nack(cmd.seq, "teleop_disabled"), None
        last = self._last_seq.get(client)
        if last is not None and cmd.seq <= last:
            return self._nack(cmd.seq, "stale_seq"), None
        now = self.clock()
        free = (
            self.controller is None
            or self.controller == client
            or now - self._controller_t_s > self.config.teleop_lease_s
        )
        if not free and not cmd.estop:
            return self._nack(cmd.seq, "not_in_control"), None
        self._remember(client, cmd.seq)
        if free:
            self.controller, self._controller_t_s = client, now
        self.stats["accepted"] += 1
        accepted = dataclasses.replace(cmd, client=client)
        return schema.encode(schema.AckReply(cmd.seq, True)), accepted

    def _remember(self, client: str, seq: int) -> None:
        self._last_seq[client] = seq
        self._last_seq.move_to_end(client)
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
                (zmq.MAXMSGSIZE, 2 * config.max_message_bytes + 4096),
                # replies may be whole-map snapshots: a small queue bounds the memory they take
                (zmq.SNDHWM, ROUTER_SNDHWM),
                (zmq.RCVHWM, 1000),
            ],
            self._security,
            config.router_endpoint,
            "router_endpoint",
        )
        self._sock = sock
        #: the bound endpoint (a ``tcp://host:*`` wildcard resolved to its port)
        self.endpoint: str = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.closed = False

    @property
    def stats(self) -> Counter[str]:
        """received, accepted, snapshots, pings, rejected_<reason>..."""
        return self.handler.stats

    async def recv(self) -> schema.TeleopCommand:
        """The next accepted teleop command (answers every other request meanwhile)."""
        while True:
            frames = await self._sock.recv_multipart(copy=False)
            cmd = await self._serve(frames)
            if cmd is not None:
                return cmd

    async def _serve(self, frames: list[Any]) -> schema.TeleopCommand | None:
        identity = frames[0].bytes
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
        client = identity.hex()
        if self._security is not None:
            with contextlib.suppress(zmq.ZMQError, AttributeError):
                client = body_frame.get("User-Id")
        reply, cmd = self.handler.handle(body_frame.bytes, client)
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
