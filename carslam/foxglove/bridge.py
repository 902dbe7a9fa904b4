"""The live bridge: a daemon's ZeroMQ streams served over the Foxglove WebSocket protocol.

:class:`Bridge` subscribes to the daemon exactly like ``carslam viewer`` does
(:class:`carslam.transport.client.StreamClient`: pose conflated, scan/map/diag in order, map
by the clone pattern -- snapshot at start, deltas by sequence number, a new snapshot after a gap
or a daemon restart) and republishes each message on a ``foxglove-sdk`` WebSocket server
(subprotocol ``foxglove.websocket.v1``) through the shared converters of
:mod:`carslam.foxglove.convert`:

=================  =====================  ==================================================
topic              schema                 from
=================  =====================  ==================================================
``/pose``          foxglove.PoseInFrame   every ``pose`` message (map frame)
``/tf``            foxglove.FrameTransforms  with each pose: map->odom, odom->base_link,
                                          base_link->laser (the mount of the last scan)
``/odom``          foxglove.Odometry      the odometry pose (odom frame), speed, yaw rate
``/scan``          foxglove.LaserScan     every ``scan`` message (laser frame)
``/path``          foxglove.PosesInFrame  the SLAM poses of the scans (at most 1 Hz)
``/map``           foxglove.Grid          the assembled map, when it changed (at most 2 Hz)
``/diagnostics``   JSON + JSON schema     every ``diag`` message, plus the bridge's counters
``/can/<FRAME>``   JSON + JSON schema     every frame of the daemon's ``can`` batches
=================  =====================  ==================================================

Times are the car's: ``t_s`` of the pose / scan (the STM32 tick mapped to the daemon clock);
the map and the diagnostics, which carry no such time, get the newest car time seen.

A daemon of schema 1.1 puts its fused odometry pose on each ``pose`` message (``odom``): that
is ``odom -> base_link``, and ``map -> odom`` the SLAM correction against it, exactly the
daemon's.  With a 1.0 daemon the bridge integrates ``v_m_s`` / ``yaw_rate_rad_s`` of the pose
stream (the fused speed and yaw rate the daemon's odometry integrates) into ``odom`` instead
(counted: ``odom_integrated`` against ``odom_from_daemon``).

``/can/<FRAME>`` comes from the daemon's ``can`` topic (schema 1.1: its decoded frames in
batches, at the car's times), to which the bridge subscribes only while a Foxglove client
subscribes to a ``/can/...`` channel -- the daemon serialises nothing for it otherwise.  With
``can_bus`` (``--can``) it comes from a bus this machine sees itself instead (a USB-CAN adapter
on the car's bus, or ``vcan0`` when the daemon runs here), decoded by the daemon's receive path
and stamped on this machine's clock.

A daemon restart (another ``stream`` id on the pose stream) clears the path and the odometry
and starts a new Foxglove session (clients drop their buffers); the map follows by snapshot.
A Foxglove client subscribing to ``/map`` or ``/path`` gets the current one at once.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import can

from carslam.config import build, section_class
from carslam.errors import TransportError
from carslam.foxglove import require_sdk
from carslam.foxglove.canframes import CanFrames
from carslam.foxglove.convert import CAN_PREFIX, SE2, T_DIAG, T_MAP, T_PATH, TopicWriter, pose
from carslam.transport import schema
from carslam.transport.client import StreamClient, derive_endpoints
from carslam.transport.curve import ClientSecurity

log = logging.getLogger(__name__)

#: the longest pose-to-pose gap integrated into the odometry (longer: the odometry restarts)
MAX_ODOM_GAP_S = 0.5
PATH_POSES = 20_000
#: CAN messages read per step at most (the bus carries about 900 a second)
MAX_CAN_PER_STEP = 5000
#: the largest map sent (a 200 m x 200 m map at 5 cm; a Grid takes 5 bytes a cell)
MAX_GRID_CELLS = 4096 * 4096


def parse_listen(listen: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) -> (host, port)."""
    host, sep, port = listen.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
        raise TransportError(f"--listen {listen!r}: expected HOST:PORT, e.g. 127.0.0.1:8765")
    host = host.strip("[]") or "127.0.0.1"
    return host, int(port)


class _Listener:
    """foxglove ServerListener: remembers which latched topics a new subscriber needs."""

    def __init__(self) -> None:
        self.resend: set[str] = set()
        self.subscriptions: Counter[str] = Counter()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.subscriptions[channel.topic] += 1
        self.resend.add(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.subscriptions[channel.topic] -= 1


class Bridge:
    """``Bridge(connect, listen=...)``: call :meth:`step` in a loop (or :meth:`run`)."""

    def __init__(
        self,
        connect: str,
        *,
        listen: str = "127.0.0.1:8765",
        security: ClientSecurity | None = None,
        map_period_s: float = 0.5,
        path_period_s: float = 1.0,
        can_bus: Any | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``can_bus``: a python-can bus this machine sees (the bridge owns it from now on and
        shuts it down; it only reads): its decoded frames go to ``/can/<FRAME>`` instead of
        the daemon's ``can`` topic."""
        fg = require_sdk()
        host, port = parse_listen(listen)
        pub, router = derive_endpoints(connect)
        self.connect = connect
        self.clock = clock
        self.map_period_s = map_period_s
        self.path_period_s = path_period_s
        self.stats: Counter[str] = Counter()
        self.client = StreamClient(pub, router, security=security)
        self.context = fg.Context()
        self.topics = TopicWriter(self.context, live=True)
        self.can_bus = can_bus
        self.can: CanFrames | None = None
        if can_bus is not None:
            self.can = CanFrames(
                self.topics,
                build(section_class("can"), {}, "can"),
                build(section_class("odometry"), {}, "odometry"),
            )
        self.topics.can_channels()
        self.listener = _Listener()
        try:
            self.server = fg.start_server(
                name=f"carslam {connect}",
                host=host,
                port=port,
                context=self.context,
                server_listener=self.listener,
            )
        except Exception as exc:  # the SDK raises its own error types for a busy port
            self.client.close()
            if can_bus is not None:
                can_bus.shutdown()
            raise TransportError(
                f"--listen {listen}: cannot start the WebSocket server: {exc}"
            ) from None
        self.port = int(self.server.port)
        self.stream: int | None = None
        self._old_streams: set[int] = set()
        self.car_t_s: float | None = None
        self.odom: SE2 | None = None
        self.mount: SE2 | None = None
        self.path: deque[Any] = deque(maxlen=PATH_POSES)  #: foxglove Pose of each scan
        self._last_pose_t: float | None = None
        self._seen: tuple[Any, Any, Any, int] = (None, None, None, -1)
        self._map_dirty = False
        self._map_sent_at = -math.inf
        self._path_dirty = False
        self._path_sent_at = -math.inf
        self._diag_on_wall_clock = False
        self.closed = False

    # ------------------------------------------------------------------ the loop

    def step(self, timeout_s: float = 0.05, max_messages: int = 500) -> int:
        """Handle what the daemon sent (waiting up to ``timeout_s`` for the first message)."""
        c = self.client
        n = 0
        wait = timeout_s
        while n < max_messages:
            got = c.poll(wait, max_messages=1)  # one at a time: each is converted
            if not got:
                break
            n += got
            wait = 0.0
            self._dispatch()
        if self.can is not None:
            n += self._read_can()
        else:
            self._follow_can_subscriptions()
        self._flush()
        return n

    def _follow_can_subscriptions(self) -> None:
        """Subscribe to the daemon's ``can`` topic while a client watches a /can channel."""
        subs = self.listener.subscriptions
        want = any(v > 0 for t, v in list(subs.items()) if t.startswith(CAN_PREFIX))
        if want != self.client.can_subscribed:
            self.client.subscribe_can(want)
            self.stats["can_subscribe" if want else "can_unsubscribe"] += 1

    def _read_can(self) -> int:
        """The frames waiting on the CAN bus (at most MAX_CAN_PER_STEP), never blocking."""
        assert self.can_bus is not None and self.can is not None
        n = 0
        while n < MAX_CAN_PER_STEP:
            try:
                msg = self.can_bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self.stats["can_receive_errors"] += 1
                log.warning("--can: receive failed: %s", exc)
                break
            if msg is None:
                break
            n += 1
            self.can.feed(msg)
        self.stats["can_messages"] += n
        return n

    def run(self, stop: threading.Event, *, timeout_s: float = 0.05) -> None:
        while not stop.is_set():
            self.step(timeout_s)

    def _dispatch(self) -> None:
        c = self.client
        pose, scan, diag, version = c.pose, c.scan, c.diag, c.map.version
        seen_pose, seen_scan, seen_diag, seen_version = self._seen
        self._seen = (pose, scan, diag, version)
        if pose is not None and pose is not seen_pose:
            self._on_pose(pose)
        if scan is not None and scan is not seen_scan:
            self._on_scan(scan)
        if diag is not None and diag is not seen_diag:
            self._on_diag(diag)
        while c.can:
            self._on_can(c.can.popleft())
        if version != seen_version and c.map.state is not None:
            self._map_dirty = True

    def _stale(self, stream: int) -> bool:
        """A message of a daemon that has been replaced (late in a socket queue): dropped."""
        if stream in self._old_streams:
            self.stats["stale_stream_messages"] += 1
            return True
        if stream != self.stream:
            self._new_stream(stream)
        return False

    def _new_stream(self, stream: int) -> None:
        if self.stream is not None:
            self.stats["daemon_restarts"] += 1
            log.warning("the daemon restarted (stream %08x): new Foxglove session", stream)
            self._old_streams.add(self.stream)
            self.server.clear_session()
            self.topics.reset_times()
            self.car_t_s = None  # the new daemon's time line (a replay's starts over)
        self.stream = stream
        self.odom = None
        self._last_pose_t = None
        self.path.clear()
        self._path_dirty = True

    def _on_pose(self, p: schema.PoseMsg) -> None:
        if self._stale(p.stream):
            return
        self.stats["poses"] += 1
        self.car_t_s = p.t_s if self.car_t_s is None else max(self.car_t_s, p.t_s)
        map_pose = (p.x_m, p.y_m, p.yaw_rad)
        last = self._last_pose_t
        dt = None if last is None else p.t_s - last
        if p.odom is not None:  # a 1.1 daemon: its own odometry pose
            self.stats["odom_from_daemon"] += 1
            self.odom = p.odom
        elif self.odom is None or dt is None or not 0.0 <= dt <= MAX_ODOM_GAP_S:
            if self.odom is not None:
                self.stats["odometry_restarts"] += 1
            self.odom = map_pose  # start odom where the map pose is (map -> odom = identity)
        else:
            self.stats["odom_integrated"] += 1
            x, y, yaw = self.odom
            mid = yaw + 0.5 * p.yaw_rate_rad_s * dt
            self.odom = (
                x + p.v_m_s * dt * math.cos(mid),
                y + p.v_m_s * dt * math.sin(mid),
                yaw + p.yaw_rate_rad_s * dt,
            )
        self._last_pose_t = p.t_s
        self.topics.pose(p.t_s, map_pose)
        self.topics.tf(p.t_s, map_pose, self.odom, self.mount)
        self.topics.odom(p.t_s, self.odom, p.v_m_s, p.yaw_rate_rad_s)

    def _on_scan(self, s: schema.ScanMsg) -> None:
        if self._stale(s.stream):
            return
        self.stats["scans"] += 1
        self.car_t_s = s.t_s if self.car_t_s is None else max(self.car_t_s, s.t_s)
        self.mount = s.mount
        self.topics.scan(s)
        self.path.append(pose(s.pose))
        self._path_dirty = True

    def _on_can(self, m: schema.CanMsg) -> None:
        """A ``can`` batch: each frame on /can/<FRAME> at its car time."""
        if self._stale(m.stream):
            return
        self.stats["can_batches"] += 1
        self.stats["can_frames"] += len(m)
        self.stats["can_dropped_by_daemon"] += m.dropped
        for name, series in m.frames.items():
            sigs = list(series.signals.items())
            for i, t_s in enumerate(series.t_s):
                self.topics.can_values(t_s, name, {k: v[i] for k, v in sigs})

    def _on_diag(self, d: schema.DiagMsg) -> None:
        if self._stale(d.stream):
            return
        self.stats["diags"] += 1
        if self.car_t_s is None:  # no pose or scan yet (the car is off?): the daemon's clock
            t = d.t_s
            self._diag_on_wall_clock = True
        else:
            t = self.car_t_s
            if self._diag_on_wall_clock:  # from now on the car's time line, maybe earlier
                self._diag_on_wall_clock = False
                self.topics.reset_times(T_DIAG)
        payload = dict(d.data)
        payload["daemon_time_s"] = d.t_s
        payload["bridge"] = self.diag()
        self.topics.diagnostics(t, payload)

    def _flush(self) -> None:
        """Send the map / the path if they changed (rate-limited) or a client just subscribed."""
        now = self.clock()
        resend, self.listener.resend = self.listener.resend, set()
        if resend:
            if T_MAP in resend:
                self._map_dirty = self.client.map.state is not None
                self._map_sent_at = -math.inf
            if T_PATH in resend:
                self._path_dirty = True
                self._path_sent_at = -math.inf
        st = self.client.map.state
        if self._map_dirty and st is not None and now - self._map_sent_at >= self.map_period_s:
            self._map_dirty = False
            self._map_sent_at = now
            if st.grid.size > MAX_GRID_CELLS:
                self.stats["maps_too_large"] += 1
            else:
                t = self.car_t_s if self.car_t_s is not None else time.time()
                self.topics.map(t, st.grid, st.origin_xy_m, st.resolution_m)
                self.stats["maps_sent"] += 1
        if (
            self._path_dirty
            and self.car_t_s is not None
            and now - self._path_sent_at >= (self.path_period_s)
        ):
            self.topics.path_of(self.car_t_s, self.path)
            self._path_dirty = False
            self._path_sent_at = now

    # ------------------------------------------------------------------ state

    def diag(self) -> dict[str, Any]:
        """The bridge's counters (also under ``bridge`` in /diagnostics)."""
        st = self.client.map.state
        return {
            **dict(self.stats),
            "client": dict(self.client.stats),
            "map": {**dict(self.client.map.stats), "seq": st.seq if st is not None else -1},
            "subscriptions": {k: v for k, v in self.listener.subscriptions.items() if v},
        }

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.server.stop()
        finally:
            self.topics.close()
            self.client.close()
            if self.can_bus is not None:
                self.can_bus.shutdown()

    def __enter__(self) -> Bridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
