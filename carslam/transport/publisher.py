"""The daemon's PUB side: ``pose``, ``scan``, ``map``, ``diag`` and ``can`` on one socket.

Every message is one frame ``topic\\0msgpack`` (carslam.transport.schema), so subscribers can
filter by prefix and conflate.  The socket is an XPUB with ``ZMQ_XPUB_NODROP``: when a
subscriber's queue is at the high-water mark (``transport.send_hwm``) a send fails at once with
EAGAIN instead of blocking or dropping silently, and the publisher counts the drop per topic
(``dropped_<topic>``) — a slow viewer never stalls the SLAM loop.  (Trade-off: while one
subscriber's queue is full, the message is dropped for every subscriber of that topic.)

**Subscriptions are whitelisted** (``ZMQ_XPUB_MANUAL``): libzmq keeps no subscription itself;
:meth:`StreamPublisher.poll_subscriptions` reads each one and applies it only when it is a
prefix of a known ``topic\0`` (:data:`ALLOWED_SUBSCRIPTIONS`, ``b""`` included); any other is
refused and counted (``subscriptions_refused``), and a subscription longer than
:data:`MAX_SUBSCRIPTION_BYTES` makes libzmq drop the peer before it is stored.  What the network
can make the publisher hold is therefore bounded (a flood of distinct 4 KB subscriptions once
cost +193 MiB, never returned).  ZMTP heartbeats (:data:`ZMTP_HEARTBEAT_OPTIONS`) notice a
subscriber whose link died.

Maps go through :class:`carslam.transport.mapstream.MapTiler`: a keyframe every
``map_keyframe_period_s``, dirty tiles in between, consecutive sequence numbers.  A delta that
could not be sent at all is rolled back (its changes ride with the next one); one sent only in
part forces a keyframe next.  :meth:`StreamPublisher.map_snapshot` is the state a late joiner's
snapshot request is answered with (give it to :class:`~carslam.transport.server.CommandServer`).

Works with a plain or a ``zmq.asyncio`` context: sends are non-blocking, so the calls are
ordinary (non-async) methods.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import secrets
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import zmq

from carslam.errors import TransportError
from carslam.sensor.types import LaserScan
from carslam.transport import schema
from carslam.transport.client import sync_context
from carslam.transport.config import TransportConfig
from carslam.transport.curve import AUTHENTICATORS, ServerSecurity, check_security
from carslam.transport.mapstream import MapState, MapTiler

log = logging.getLogger(__name__)

#: every subscription the PUB socket applies: each prefix of each ``topic\0`` (b"" = all)
ALLOWED_SUBSCRIPTIONS: frozenset[bytes] = frozenset(
    (t.encode("ascii") + schema.TOPIC_SEP)[:n]
    for t in schema.TOPICS
    for n in range(len(t) + len(schema.TOPIC_SEP) + 1)
)
#: a subscription message (1 flag byte + the prefix) longer than this drops the peer (libzmq).
#: libzmq applies the same limit to the ZMTP handshake's commands, and CURVE's INITIATE (with
#: its metadata) is a few hundred bytes: a smaller limit refuses every CURVE subscriber.
MAX_SUBSCRIPTION_BYTES = 1024
#: subscriptions are read at most this often (and at most 64 at a time) from the sends: a
#: subscription flood costs the loop a bounded share
SUBSCRIPTION_POLL_S = 0.02
#: ... and for at most this long per poll (libzmq's XPUB recv slows to milliseconds per
#: message under a subscription flood with connection churn)
SUBSCRIPTION_POLL_BUDGET_S = 0.002
#: ZMTP heartbeats on every socket: a peer silent for 3 intervals (a lost Wi-Fi link) is dropped
ZMTP_HEARTBEAT_OPTIONS: tuple[tuple[int, int], ...] = (
    (zmq.HEARTBEAT_IVL, 1000),
    (zmq.HEARTBEAT_TIMEOUT, 3000),
    (zmq.HEARTBEAT_TTL, 3000),
)


def bind(sock: zmq.Socket[Any], endpoint: str, what: str) -> None:
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        raise TransportError(f"transport.{what} = {endpoint!r}: cannot bind: {exc}") from None


_SocketT = TypeVar("_SocketT", bound="zmq.Socket[Any]")


def open_bound(
    ctx: zmq.Context[_SocketT],
    kind: int,
    options: Sequence[tuple[int, int]],
    security: ServerSecurity | None,
    endpoint: str,
    what: str,
) -> _SocketT:
    """A ``kind`` socket with ``options`` set, CURVE applied (when ``security``), bound.

    Takes a reference on the context's authenticator first (:func:`close_bound` gives it back);
    if anything after that fails, the socket is closed and the reference released before the
    error propagates.
    """
    if security is not None:
        AUTHENTICATORS.acquire(ctx, security)
    sock = ctx.socket(kind)
    try:
        for option, value in options:
            sock.setsockopt(option, value)
        if security is not None:
            security.apply(sock)
        bind(sock, endpoint, what)
    except BaseException:
        close_bound(ctx, sock, security)
        raise
    return sock


def close_bound(
    ctx: zmq.Context[Any], sock: zmq.Socket[Any], security: ServerSecurity | None
) -> None:
    """Close a socket of :func:`open_bound` (no linger) and release its authenticator reference."""
    sock.close(0)
    if security is not None:
        AUTHENTICATORS.release(ctx)


class StreamPublisher:
    """``StreamPublisher(ctx, config)``: bind the PUB endpoint and publish the four topics.

    ``threaded=True`` (the daemon): the XPUB socket is served by a thread of its own; the
    ``publish_*`` calls encode the message and queue the frame (at most ``send_hwm`` frames;
    beyond that the oldest is dropped and counted, ``dropped_<topic>``), the thread sends them and
    applies the subscriptions.  Every libzmq call on the socket is then off the caller's thread:
    under a subscription flood with connection churn those calls slow to milliseconds, and
    the daemon's event loop, which used to make them, stalled for seconds
    (``python -m bench faults``, "subscription flood").  ``sent_<topic>`` counts what the socket
    took; a frame it refused (a full subscriber, ``XPUB_NODROP``) is ``dropped_<topic>``.
    """

    def __init__(
        self,
        ctx: zmq.Context[Any],
        config: TransportConfig,
        *,
        stream_id: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        threaded: bool = False,
    ) -> None:
        self.config = config
        self.stream_id = secrets.randbits(32) if stream_id is None else int(stream_id)
        self.stats: Counter[str] = Counter()
        self.clock = clock
        self.wall_clock = wall_clock
        self._seq: Counter[str] = Counter()
        self._last_pose_t_s = -math.inf
        self._pose_interval_s = 1.0 / config.pose_rate_hz
        self.tiler = MapTiler(
            stream=self.stream_id,
            tile_cells=config.map_tile_cells,
            keyframe_period_s=config.map_keyframe_period_s,
            max_message_bytes=config.max_message_bytes,
            clock=clock,
        )
        self._ctx: zmq.Context[Any] = sync_context(ctx)
        self._security = check_security(config)
        sock = open_bound(
            self._ctx,
            zmq.XPUB,
            [
                (zmq.SNDHWM, config.send_hwm),
                (zmq.XPUB_NODROP, 1),
                (zmq.XPUB_MANUAL, 1),  # subscriptions applied by poll_subscriptions only
                (zmq.LINGER, 0),
                (zmq.MAXMSGSIZE, MAX_SUBSCRIPTION_BYTES),  # subscriptions only
                *ZMTP_HEARTBEAT_OPTIONS,
            ],
            self._security,
            config.pub_endpoint,
            "pub_endpoint",
        )
        self._sock = sock
        #: the bound endpoint (a ``tcp://host:*`` wildcard resolved to its port)
        self.endpoint: str = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.subscriptions: Counter[str] = Counter()
        self._last_poll_s = -math.inf
        self.closed = False
        self._stats_lock = threading.Lock()
        #: frames waiting for the socket's thread (threaded mode), oldest first
        self._out: deque[tuple[str, bytes]] = deque()
        self._out_max = max(16, int(config.send_hwm))
        self._wake = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._pump, name="carslam-pub", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ topics

    def publish_pose(
        self,
        t_s: float,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        *,
        v_m_s: float = 0.0,
        yaw_rate_rad_s: float = 0.0,
        odom: tuple[float, float, float] | None = None,
    ) -> bool:
        """Publish the pose unless less than 1/pose_rate_hz after the last one (by ``t_s``).
        ``odom``: the odometry pose it was computed from (schema 1.1's optional odom keys)."""
        if self._last_pose_t_s <= t_s < self._last_pose_t_s + self._pose_interval_s * 0.999:
            self._count("pose_rate_limited")
            return False
        msg = schema.PoseMsg(
            self.stream_id, self._seq["pose"] + 1, t_s, x_m, y_m, yaw_rad, v_m_s, yaw_rate_rad_s
        )
        if odom is not None:  # schema 1.1
            msg = dataclasses.replace(msg, odom=odom)  # checked when encoded
        if self._send(msg):
            self._last_pose_t_s = t_s
            return True
        return False

    def publish_scan(
        self, scan: LaserScan, pose: tuple[float, float, float] | npt.NDArray[np.float64]
    ) -> bool:
        """Publish ``scan`` with the map-frame base pose (x_m, y_m, yaw_rad) it was taken at."""
        try:
            x, y, yaw = (float(v) for v in pose)
            mount = (float(scan.mount[0]), float(scan.mount[1]), float(scan.mount[2]))
        except (TypeError, ValueError):
            self._reject("scan", f"pose {pose!r:.60} / mount is not 3 numbers")
            return False
        msg = schema.ScanMsg(
            stream=self.stream_id,
            seq=self._seq["scan"] + 1,
            t_s=scan.t_s,
            scan_id=scan.scan_id,
            pose=(x, y, yaw),
            mount=mount,
            angle_min_rad=scan.angle_min_rad,
            angle_increment_rad=scan.angle_increment_rad,
            range_min_m=scan.range_min_m,
            range_max_m=scan.range_max_m,
            ranges_m=np.asarray(scan.ranges_m, dtype=np.float32),
            status=np.asarray(scan.status, dtype=np.uint8),
        )
        return self._send(msg)

    def publish_map(
        self, grid_int8: npt.NDArray[np.int8], origin_xy_m: tuple[float, float], resolution_m: float
    ) -> int:
        """Publish the map (keyframe or dirty tiles); returns the number of messages sent."""
        try:
            msgs = self.tiler.prepare(grid_int8, origin_xy_m, resolution_m)
        except TransportError as exc:
            self._reject("map", str(exc))
            return 0
        if not msgs:
            return 0
        sent = 0
        for msg in msgs:
            if not self._send(msg):
                break
            sent += 1
        if sent == 0:
            self.tiler.rollback()
        else:
            self.tiler.commit(complete=sent == len(msgs))
            self._seq["map"] = self.tiler.seq
        return sent

    def publish_diag(self, data: Mapping[str, Any], t_s: float | None = None) -> bool:
        """Publish diagnostics; the publisher adds its own counters under ``transport``."""
        if not isinstance(data, Mapping):
            self._reject("diag", f"expected a mapping, got {type(data).__name__}")
            return False
        payload = dict(data)
        payload.setdefault("transport", {})
        if isinstance(payload["transport"], Mapping):
            payload["transport"] = {**payload["transport"], "pub": self.diag()}
        t = self.wall_clock() if t_s is None else t_s
        return self._send(schema.DiagMsg(self.stream_id, self._seq["diag"] + 1, t, payload))

    # ------------------------------------------------------------------ can (schema 1.1)

    def subscribed(self, topic: str) -> bool:
        """Some subscriber is subscribed to ``topic`` (its own prefix ``topic\\0``)."""
        self.poll_subscriptions()  # threaded: the socket's thread does it every 20 ms
        return self.subscriptions[topic] > 0

    def publish_can(
        self, t_s: float, frames: dict[str, schema.CanSeries], dropped: int = 0
    ) -> bool:
        """Publish a batch of decoded CAN frames (see carslam.transport.canstream)."""
        msg = schema.CanMsg(self.stream_id, self._seq["can"] + 1, t_s, frames, dropped)
        return self._send(msg)

    # ------------------------------------------------------------------ state

    def map_snapshot(self) -> MapState | None:
        """The last published map and its sequence number (the snapshot provider)."""
        return self.tiler.snapshot()

    def diag(self) -> dict[str, int]:
        """Counters: sent_<topic>, dropped_<topic>, invalid_<topic>, map keyframes/deltas..."""
        with self._stats_lock:
            out = dict(self.stats)
        out.update({f"map_{k}": v for k, v in self.tiler.stats.items()})
        out["map_seq"] = self.tiler.seq
        return out

    # ------------------------------------------------------------------ plumbing

    def poll_subscriptions(self, max_events: int = 64) -> None:
        """Apply pending (un)subscriptions of known topics (:data:`ALLOWED_SUBSCRIPTIONS`) and
        count them in :attr:`subscriptions` (topic -> net count); refuse and count the others.

        With ``XPUB_MANUAL`` a subscription takes effect only here, for the peer that sent it
        (libzmq's "last pipe"), so this is called before every send.  Threaded, only the
        socket's own thread does it (a call from elsewhere returns at once)."""
        if self._thread is not None and threading.current_thread() is not self._thread:
            return
        t_end = time.monotonic() + SUBSCRIPTION_POLL_BUDGET_S
        for _ in range(max_events):
            if time.monotonic() > t_end:  # a flood: the rest waits for the next poll
                self._count("subscription_polls_cut")
                return
            try:
                event = self._sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            prefix = event[1:]
            if not event or event[0] not in (0, 1) or prefix not in ALLOWED_SUBSCRIPTIONS:
                n = self._count("subscriptions_refused")
                if n & (n - 1) == 0:
                    log.warning(
                        "transport: refused a subscription to %r (%d so far): not a topic",
                        prefix[:24],
                        n,
                    )
                continue
            subscribe = event[0] == 1
            try:
                self._sock.setsockopt(zmq.SUBSCRIBE if subscribe else zmq.UNSUBSCRIBE, prefix)
            except zmq.ZMQError as exc:  # pragma: no cover - the peer went meanwhile
                log.debug("transport: subscription not applied: %s", exc)
                continue
            topic = prefix.partition(schema.TOPIC_SEP)[0].decode("ascii")
            self.subscriptions[topic] += 1 if subscribe else -1
            if self.subscriptions[topic] <= 0:
                del self.subscriptions[topic]

    def _send(self, msg: schema.PubMessage) -> bool:
        topic = msg.TYPE
        if self.closed:
            raise TransportError("publisher is closed")
        try:
            frame = schema.encode_pub(msg, compression=self.config.map_compression)
        except schema.SchemaError as exc:
            self._reject(topic, str(exc))
            return False
        if len(frame) > self.config.max_message_bytes:
            self._reject(topic, f"{len(frame)} bytes exceed max_message_bytes", reason="oversized")
            return False
        if self._thread is not None:
            if len(self._out) >= self._out_max:  # the socket's thread is behind: drop oldest
                try:
                    old_topic, _ = self._out.popleft()
                except IndexError:  # the thread took it meanwhile
                    pass
                else:
                    self._count(f"dropped_{old_topic}")
            self._out.append((topic, frame))
            self._seq[topic] += 1 if topic != "map" else 0  # the message carries its seq
            self._wake.set()
            return True
        if self._transmit(topic, frame):
            self._seq[topic] += 1 if topic != "map" else 0
            return True
        return False

    def _count(self, key: str, n: int = 1) -> int:
        with self._stats_lock:
            self.stats[key] += n
            return self.stats[key]

    def _poll_subscriptions_if_due(self) -> None:
        """:meth:`poll_subscriptions`, at most every ``SUBSCRIPTION_POLL_S``."""
        now = time.monotonic()
        if now - self._last_poll_s >= SUBSCRIPTION_POLL_S:
            self._last_poll_s = now
            self.poll_subscriptions()

    def _transmit(self, topic: str, frame: bytes) -> bool:
        """One frame onto the socket (the subscriptions applied first when due)."""
        self._poll_subscriptions_if_due()
        try:
            self._sock.send(frame, zmq.NOBLOCK)
        except zmq.Again:
            self._count(f"dropped_{topic}")
            return False
        except zmq.ZMQError as exc:
            self._reject(topic, f"send failed: {exc}", reason="send_error")
            return False
        self._count(f"sent_{topic}")
        self._count("sent_bytes", len(frame))
        return True

    def _pump(self) -> None:
        """Threaded mode: the socket's own thread (sends, subscriptions every 20 ms)."""
        while not self._stopping:
            self._wake.wait(SUBSCRIPTION_POLL_S)
            self._wake.clear()
            if self._stopping:
                break
            try:
                self._poll_subscriptions_if_due()
                while self._out and not self._stopping:
                    topic, frame = self._out.popleft()
                    self._transmit(topic, frame)
            except zmq.ZMQError as exc:  # pragma: no cover - the context went away
                log.error("transport: the PUB socket's thread stops: %s", exc)
                return

    def _reject(self, topic: str, detail: str, *, reason: str = "invalid") -> None:
        n = self._count(f"{reason}_{topic}")
        if n & (n - 1) == 0:  # 1st, 2nd, 4th, 8th... occurrence
            log.warning(
                "transport: not publishing %s (%s, %d so far): %s", topic, reason, n, detail
            )

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self._thread is not None:
            self._stopping = True
            self._wake.set()
            self._thread.join(timeout=5.0)
        close_bound(self._ctx, self._sock, self._security)

    def __enter__(self) -> StreamPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
