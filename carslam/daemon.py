"""The carslam daemon: CAN in, SLAM on a worker thread, ZeroMQ out, teleop back to the car.

One asyncio event loop owns everything but the particle filter::

    bus --can.Notifier(loop)--> FrameReceiver --> CanSource --> OdometryFusion --+--> pose (PUB)
                                 (decode, E2E,     (tick clock,   (100 Hz)        |
                                  reassembly,       resets)                       v
                                  stats)                     OrderedMultiQueue: scan waits for
                                                             odometry up to its time
                                                                     |
                            SLAM worker thread <--DropOldestQueue----+
                            (SlamFilter.process, nogil kernels) --> pose/scan/map (PUB)

    ROUTER (teleop, snapshots) --> TeleopController --> DRIVE_CMD 50 Hz / AUX_CMD / HEARTBEAT

Design (python-can, aiohttp and Cartographer idioms, docs/daemon.md):

- **No reader thread on SocketCAN**: ``can.Notifier(bus, ..., loop=loop)`` uses
  ``loop.add_reader(bus.fileno())``; buses without a file descriptor (``virtual``) get
  python-can's thread, which hands each message to the loop.  A receive error that kills the
  notifier is counted and the notifier re-created.
- **Everything bad is counted, nothing crashes**: receive statistics are
  :class:`firmware_protocol.stats.ReceiveStats`; sends that fail (no ACK, buffer full, bus
  off) are counted in ``send_failures``; error frames by class (``bus_off`` ...).
- **SLAM never blocks the loop**: scans go through a bounded queue that drops the *oldest*
  scan when full (counted) to a single worker thread; kernels are ``nogil``.
- **DRIVE_CMD from the daemon's own loop** every 20 ms (never the kernel's periodic send: a
  stalled daemon must stop commanding the car).  The deadman and the estop latch live in
  :class:`carslam.teleop.TeleopController`.
- **Health**: RUNNING / DEGRADED (lidar, odometry or STATUS stalled, STM32 not heard, bus
  off) / STOPPING go to the STM32 in HOST_HEARTBEAT and to clients in ``diag``.  sd_notify
  ``READY=1`` after the kernels are loaded and the bus is open; ``WATCHDOG=1`` only while the
  loop runs *and* the SLAM worker is not stuck on a scan.
- **One graceful-exit path**: SIGTERM/SIGINT (when :meth:`Daemon.run` installs handlers) and
  :meth:`Daemon.request_stop` set the same event; the tasks of one ``TaskGroup`` end, the map
  and trajectory are saved (atomically: temp file, fsync, rename, fsync dir), and the
  resources are closed in reverse order of opening, collecting errors instead of losing them.

Time is injected: ``clock`` (default ``time.time``, the clock SocketCAN stamps frames with), or
``data_clock=True`` (replay): "now" is the newest received frame's timestamp, so a replay
gives the same result however fast it runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import json
import logging
import math
import os
import shutil
import signal
import tempfile
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import can
import numpy as np
import numpy.typing as npt

from carslam.config import CarslamConfig
from carslam.errors import CarslamError
from carslam.odometry.fusion import wrap_angle
from carslam.odometry.gateway import Gateway
from carslam.sensor.types import LaserScan, OdometryPose
from carslam.teleop import HeartbeatInfo, TeleopCommand, TeleopController
from firmware_protocol import codec
from firmware_protocol.bus import CanBusError
from firmware_protocol.bus import open_bus as protocol_open_bus
from firmware_protocol.frames import (
    DriveCmd,
    HostState,
)

log = logging.getLogger(__name__)

T = TypeVar("T")


class DaemonError(CarslamError):
    """The daemon cannot start or run (the message says what and where)."""


# ---------------------------------------------------------------------------- small parts


class DropOldestQueue(Generic[T]):
    """A bounded asyncio queue for one consumer; a full queue drops its *oldest* item."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError("maxsize must be >= 1")
        self.maxsize = maxsize
        self._items: deque[T] = deque()
        self._event = asyncio.Event()
        self.dropped = 0
        self.put_count = 0

    def put_nowait(self, item: T) -> T | None:
        """Queue ``item``; return the dropped oldest item, if any."""
        dropped = None
        if len(self._items) >= self.maxsize:
            dropped = self._items.popleft()
            self.dropped += 1
        self._items.append(item)
        self.put_count += 1
        self._event.set()
        return dropped

    async def get(self) -> T:
        while not self._items:
            self._event.clear()
            await self._event.wait()
        return self._items.popleft()

    def qsize(self) -> int:
        return len(self._items)

    def drain(self) -> list[T]:
        items = list(self._items)
        self._items.clear()
        return items


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename inside it is durable (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """Create ``path`` atomically: ``write(tmp)`` in the same folder, fsync, rename, fsync dir.

    A crash or SIGTERM at any moment leaves either the old file or the new one, never half.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def remove_stale_temporaries(state_dir: Path) -> list[Path]:
    """Delete what a crash mid-save left behind (temp files of :func:`atomic_write`)."""
    removed = []
    for p in list(state_dir.glob(".*.tmp")) + list(state_dir.glob(".map-*")):
        try:
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except OSError as exc:
            log.warning("cannot remove %s: %s", p, exc)
    return removed


@dataclass
class Snapshot:
    """What a save writes (taken on the SLAM thread, written on an I/O thread)."""

    occupancy: npt.NDArray[np.int8] | None
    resolution_m: float
    origin_xy_m: tuple[float, float]
    t_s: npt.NDArray[np.float64]
    trajectory: npt.NDArray[np.float64]  #: (n, 3)
    online: npt.NDArray[np.float64]  #: (n, 3)
    filter_stats: dict[str, Any] = field(default_factory=dict)


def save_snapshot(state_dir: Path, snap: Snapshot) -> list[Path]:
    """Write map.pgm/map.yaml/map.png, trajectory.csv and online.csv atomically."""
    from carslam.io.mapfiles import write_map, write_map_png
    from carslam.io.trajectory import write_trajectory_csv

    written: list[Path] = []

    def put(name: str, writer: Callable[[Path], Any]) -> None:
        atomic_write(state_dir / name, writer)
        written.append(state_dir / name)

    put("trajectory.csv", lambda p: write_trajectory_csv(p, snap.t_s, snap.trajectory))
    put("online.csv", lambda p: write_trajectory_csv(p, snap.t_s, snap.online))
    if snap.occupancy is not None:
        occ, res, origin = snap.occupancy, snap.resolution_m, snap.origin_xy_m
        with tempfile.TemporaryDirectory(dir=state_dir, prefix=".map-") as tmp:
            files = write_map(Path(tmp), occ, res, origin)
            del files
            # the image first, then the yaml that names it: a reader never sees a yaml
            # pointing at a missing or older image of another size
            for name in ("map.pgm", "map.yaml"):
                data = (Path(tmp) / name).read_bytes()
                put(name, functools.partial(_write_bytes, data=data))
        path_xy = snap.trajectory[:, :2] if len(snap.trajectory) else None
        put("map.png", lambda p: write_map_png(p, occ, res, origin, path_xy))
    return written


def _write_bytes(path: Path, *, data: bytes) -> None:
    path.write_bytes(data)


def compose(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, ...]:
    """a (+) b for 2-D poses (x, y, yaw)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_angle(a[2] + b[2]))


def relative(a: OdometryPose, b: OdometryPose) -> tuple[float, float, float]:
    """a^-1 (+) b: pose b in the frame of pose a."""
    dx, dy = b.x_m - a.x_m, b.y_m - a.y_m
    c, s = math.cos(a.yaw_rad), math.sin(a.yaw_rad)
    return (c * dx + s * dy, -s * dx + c * dy, wrap_angle(b.yaw_rad - a.yaw_rad))


class _Listener(can.Listener):
    """python-can listener handing every message to the daemon (on the event loop)."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon

    def on_message_received(self, msg: can.Message) -> None:
        self.daemon._on_message(msg)

    def on_error(self, exc: Exception) -> None:
        self.daemon._on_receive_error(exc)


class RotatingCandumpRecorder(can.Listener):
    """The daemon's bus recording: candump ``-l`` lines, one channel, rotated by size.

    Each line is :func:`firmware_protocol.recording.format_candump_line` with the recorder's
    own ``channel`` (``keep_msg_channel=False``): one file is one bus, as docs/protocol.md
    ("Recorded data sets") and ``candump -l`` have it -- no `` R``/`` T`` direction suffix,
    error frames as ``CAN_ERR_FLAG | class`` with their 8 data bytes.  (python-can's
    ``SizedRotatingLogger`` writes each message's own channel, a direction suffix, and error
    frames without class or data.)  Lines stay in time order: a message stamped earlier than
    the previous line (a frame sent while a received one was being handled) is written with
    the previous timestamp and counted in ``timestamps_adjusted``.

    When a line would take the file past ``max_bytes`` the file is closed and renamed the way
    python-can names a rollover (``bus_2026-01-31T120000_#001.log`` for ``bus.log``), and a
    fresh ``path`` is started.  A write that fails (disk full) is counted in ``errors``,
    reported to ``on_error`` and never raised into the notifier.  Thread safe.
    """

    def __init__(
        self,
        path: Path,
        *,
        max_bytes: int,
        channel: str = "can0",
        on_error: Callable[[Exception], None] | None = None,
    ) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.path = Path(path)
        self.max_bytes = int(max_bytes)
        self.channel = channel
        self.frames = 0
        self.rollovers = 0
        self.errors = 0
        self.timestamps_adjusted = 0
        self.rotated: list[Path] = []
        self._on_error = on_error
        self._lock = threading.Lock()
        self._last_ts = 0.0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: Any = self.path.open("w", encoding="ascii", newline="\n")
        self._size = 0

    def on_message_received(self, msg: can.Message) -> None:
        from firmware_protocol.recording import format_candump_line, with_timestamp

        with self._lock:
            if self._fh is None:
                return
            ts = float(msg.timestamp or 0.0)
            if ts < self._last_ts:
                self.timestamps_adjusted += 1
                ts = self._last_ts
            try:
                line = format_candump_line(
                    with_timestamp(msg, ts), self.channel, keep_msg_channel=False
                )
                data = line + "\n"
                if self._size and self._size + len(data) > self.max_bytes:
                    self._rollover()
                self._fh.write(data)
            except (OSError, ValueError) as exc:
                self._failed(exc)
                return
            self._last_ts = ts
            self._size += len(data)
            self.frames += 1

    def _failed(self, exc: Exception) -> None:
        self.errors += 1
        if self.errors & (self.errors - 1) == 0:
            log.warning("%s: recording failed (%d so far): %s", self.path, self.errors, exc)
        if self._on_error is not None:
            self._on_error(exc)

    def rollover_name(self) -> Path:
        """python-can's rollover name: ``<stem>_<local time>_#<count>.<suffixes>``."""
        stamp = time.strftime("%Y-%m-%dT%H%M%S")
        suffixes = "".join(self.path.suffixes[-2:])
        stem = self.path.name.split(".")[0]
        return self.path.parent / f"{stem}_{stamp}_#{self.rollovers + 1:03}{suffixes}"

    def _rollover(self) -> None:
        self._fh.close()
        self._fh = None
        dest = self.rollover_name()
        os.replace(self.path, dest)
        self.rollovers += 1
        self.rotated.append(dest)
        self._fh = self.path.open("w", encoding="ascii", newline="\n")
        self._size = 0

    def files(self) -> list[Path]:
        """Every file written, oldest first (the rotated ones, then the current)."""
        return [*self.rotated, self.path]

    def stats(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "channel": self.channel,
            "frames": self.frames,
            "rollovers": self.rollovers,
            "errors": self.errors,
            "timestamps_adjusted": self.timestamps_adjusted,
        }

    def stop(self) -> None:
        with self._lock:
            fh, self._fh = self._fh, None
            if fh is not None:
                fh.flush()
                os.fsync(fh.fileno())
                fh.close()


def recording_channel(can_cfg: Any) -> str:
    """The interface name a bus recording writes: ``can.channel`` on SocketCAN, else can0."""
    return str(can_cfg.channel) if can_cfg.interface == "socketcan" else "can0"


@dataclass
class DaemonCounters:
    """The daemon's own counters (the receiver's are in ReceiveStats)."""

    frames_received: int = 0
    frames_sent: int = 0
    send_failures: int = 0
    receive_errors: int = 0
    bus_open_failures: int = 0
    notifier_restarts: int = 0
    scans_to_slam: int = 0
    scans_dropped_queue: int = 0  #: the SLAM queue was full: oldest scan dropped
    scans_processed: int = 0  #: SLAM updates with processed = True
    scans_degraded_skipped: int = 0
    slam_errors: int = 0
    saves: int = 0
    record_errors: int = 0
    save_errors: int = 0
    teleop_commands: int = 0
    firmware_deadman_trips: int = 0  #: the STM32 reported cmd_timeout while we drove

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class ScanRecord:
    """One scan the SLAM filter saw (for trajectory.csv / online.csv / stats.json)."""

    index: int
    t_s: float
    odom: tuple[float, float, float]
    online: tuple[float, float, float]
    processed: bool
    n_particles: int = 0
    neff: float = 0.0
    resampled: bool = False
    cpu_s: float = 0.0


SlamFactory = Callable[[Any, int], Any]


def default_slam_factory(config: Any, seed: int) -> Any:
    from carslam.mapping.filter import SlamFilter

    return SlamFilter(config, seed=seed)


def _load_notify() -> Callable[..., Any]:
    try:
        from carslam import sdnotify
    except ImportError:  # pragma: no cover - the platform module is optional
        return lambda *a, **k: False
    return sdnotify.notify


def open_bus(can_cfg: Any, *, channel: str | None = None, interface: str | None = None) -> Any:
    """Open the configured bus with :func:`firmware_protocol.bus.open_bus`, set SO_RCVBUF.

    ``ignore_config=True``, the hints for a missing SocketCAN or channel, and the warning that
    names ``net.core.rmem_max`` when the kernel capped ``can.receive_buffer_bytes`` come from
    there; its :class:`~firmware_protocol.bus.CanBusError` becomes a :class:`DaemonError`
    naming the config keys.  ``bitrate`` is passed only to adapters (SocketCAN's is set by
    ``ip link``); the receive buffer only to interfaces that have a socket (not ``virtual``).
    """
    iface = interface or can_cfg.interface
    chan = channel or can_cfg.channel
    nbytes = int(can_cfg.receive_buffer_bytes)
    try:
        return protocol_open_bus(
            iface,
            chan,
            bitrate=None if iface in ("socketcan", "virtual") else int(can_cfg.bitrate),
            receive_buffer_bytes=nbytes if nbytes > 0 and iface != "virtual" else None,
        )
    except CanBusError as exc:
        raise DaemonError(
            f"can.interface = {iface!r}, can.channel = {chan!r}: cannot open the bus: {exc}"
        ) from exc


# ---------------------------------------------------------------------------------- daemon


class Daemon:
    """``carslam run`` as an object: embed it in tests with a virtual bus and a fake clock.

    ``bus``: an open python-can bus (the daemon does not shut it down) or None to open the
    configured one.  ``serve``: bind the ZeroMQ PUB/ROUTER sockets.  ``slam_factory(config,
    seed)``: builds the filter (tests may pass a small one).  ``notify``: the sd_notify
    function (default :func:`carslam.sdnotify.notify`).  ``read_only``: never transmit
    (replay; also ``can.listen_only``).  ``data_clock``: "now" = newest frame timestamp.
    """

    def __init__(
        self,
        config: CarslamConfig,
        *,
        bus: Any = None,
        clock: Callable[[], float] = time.time,
        data_clock: bool = False,
        serve: bool = True,
        zmq_context: Any = None,
        slam_factory: SlamFactory | None = None,
        notify: Callable[..., Any] | None = None,
        state_dir: Path | None = None,
        read_only: bool = False,
        save_on_exit: bool = True,
    ) -> None:
        self.config = config
        self.dcfg = config.daemon
        self._external_bus = bus
        self.bus: Any = bus
        self._wall_clock = clock
        self.data_clock = data_clock
        self._data_now_s = -math.inf
        self.serve = serve
        self._zmq_context = zmq_context
        self._slam_factory = slam_factory or default_slam_factory
        self._notify = notify if notify is not None else _load_notify()
        self.state_dir = state_dir if state_dir is not None else self.dcfg.resolve_state_dir()
        self.read_only = read_only or bool(config.can.listen_only)
        self.save_on_exit = save_on_exit

        self.gateway = Gateway(
            config.can,
            config.odometry,
            scan_queue_size=self.dcfg.scan_queue_size,
            odometry_timeout_s=self.dcfg.odometry_timeout_s,
        )
        self.receiver = self.gateway.receiver
        self.source = self.gateway.source
        self.fusion = self.gateway.fusion
        self.teleop = TeleopController(config.teleop, heartbeat=self._heartbeat_info)
        self.counters = DaemonCounters()
        self.host_state = HostState.STARTING
        self.degraded_reasons: tuple[str, ...] = ()
        self.ready = asyncio.Event()
        self.stopped = asyncio.Event()
        self._stop = asyncio.Event()  # the one exit path (set before run(): exits at once)
        self._slam_q: DropOldestQueue[tuple[LaserScan, OdometryPose]] | None = None
        self._slam: Any = None
        self._slam_exec: ThreadPoolExecutor | None = None
        self._io_exec: ThreadPoolExecutor | None = None
        self._slam_busy_since: float | None = None  # monotonic
        self._slam_lock = threading.Lock()
        self._notifier: can.Notifier | None = None
        self._recorder: RotatingCandumpRecorder | None = None
        self.publisher: Any = None
        self.server: Any = None
        self._tx_counter: Counter[int] = Counter()
        self._stm32_resets_seen = 0
        self._counter_marks: dict[str, tuple[int, float]] = {}
        self._records: list[ScanRecord] = []
        self._last_update: Any = None
        self._anchor_map: tuple[float, float, float] | None = None
        self._anchor_odom: OdometryPose | None = None
        self.last_pose_map: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._started_s = 0.0
        self._last_map_pub = -math.inf
        self._cpu_pct = 0.0
        #: CPU of the event loop thread and of the map exports on the SLAM thread, cores (EMA)
        self.loop_cores: float | None = None
        self._map_cpu_s = 0.0  #: thread CPU of the map exports so far (not the filter's own)
        self._loop_ticks = 0
        self._slam_done = 0
        self.errors: list[BaseException] = []
        #: hooks for tests and the replay/bench: called on the loop
        self.on_scan_update: list[Callable[[LaserScan, Any, float], None]] = []
        self.on_pose: list[Callable[[float, tuple[float, float, float]], None]] = []

    # ------------------------------------------------------------------ clocks and state

    def now(self) -> float:
        if self.data_clock:
            return self._data_now_s if self._data_now_s > -math.inf else 0.0
        return self._wall_clock()

    def request_stop(self) -> None:
        """Ask the daemon to exit gracefully (the one exit path; signal handlers call it)."""
        self._stop.set()

    def slam_backlog(self) -> int:
        """Scans waiting for or inside the SLAM worker, plus scans waiting in collation."""
        return self.slam_pending() + self.gateway.scans_waiting()

    def slam_pending(self) -> int:
        """Scans queued for or inside the SLAM worker."""
        q = self._slam_q.qsize() if self._slam_q is not None else 0
        return q + (1 if self._slam_busy_since is not None else 0)

    # ------------------------------------------------------------------ receive path

    def _on_receive_error(self, exc: Exception) -> None:
        self.counters.receive_errors += 1
        log.error("CAN receive failed: %s", exc)

    def _on_record_error(self, exc: Exception) -> None:
        self.counters.record_errors += 1

    def _on_message(self, msg: can.Message) -> None:
        """Every CAN frame, on the event loop."""
        self.counters.frames_received += 1
        if msg.timestamp and msg.timestamp > self._data_now_s:
            self._data_now_s = float(msg.timestamp)
        poses, pairs = self.gateway.feed(msg, self.now())
        resets = self.source.stm32.resets
        if resets != self._stm32_resets_seen:
            self._stm32_resets_seen = resets
            if self.source.counters.status_frames > 1:
                log.warning("STM32 restarted: resynchronised; teleop needs enable 0 -> 1")
            self.teleop.stm32_restarted()
        info = self.source.stm32
        tripped = info.state_name == "FAILSAFE" and "cmd_timeout" in info.fault_names
        if tripped and self.teleop.firmware_failsafe():
            self.counters.firmware_deadman_trips += 1
            log.warning(
                "the STM32's deadman tripped (no DRIVE_CMD for 200 ms: the daemon stalled?);"
                " standing until the client re-arms (enable 0 -> 1)"
            )
        for pose in poses:
            self._publish_pose(pose)
        self._to_slam(pairs)

    def _to_slam(self, pairs: list[tuple[LaserScan, OdometryPose]]) -> None:
        q = self._slam_q
        if q is None:
            return
        for pair in pairs:
            self.counters.scans_to_slam += 1
            if q.put_nowait(pair) is not None:
                self.counters.scans_dropped_queue += 1

    def _publish_pose(self, pose: OdometryPose) -> None:
        if self._anchor_map is not None and self._anchor_odom is not None:
            p = compose(self._anchor_map, relative(self._anchor_odom, pose))
            self.last_pose_map = (p[0], p[1], p[2])
        else:
            self.last_pose_map = (pose.x_m, pose.y_m, pose.yaw_rad)
        x, y, yaw = self.last_pose_map
        for hook in self.on_pose:
            hook(pose.t_s, self.last_pose_map)
        if self.publisher is not None:
            try:
                self.publisher.publish_pose(
                    pose.t_s, x, y, yaw, v_m_s=pose.v_m_s, yaw_rate_rad_s=pose.yaw_rate_rad_s
                )
            except CarslamError as exc:
                log.debug("pose not published: %s", exc)

    # ------------------------------------------------------------------ SLAM worker

    def _slam_step(
        self, scan: LaserScan, odom: OdometryPose, on_pose: Callable[[Any], None] | None = None
    ) -> Any:
        """On the SLAM thread: one filter update (``on_pose``: the filter's early pose)."""
        with self._slam_lock:
            return self._slam.process(scan, odom, on_pose)

    def _map_step(self) -> tuple[npt.NDArray[np.int8], tuple[float, float], float]:
        """On the SLAM thread: the best particle's map as published (int8 occupancy).

        Its CPU is counted with the event loop's (:meth:`_share_budget`): the filter's budget
        measures only its own updates."""
        cpu0 = time.thread_time()
        try:
            with self._slam_lock:
                g = self._slam.best_map()
                origin = (float(g.origin_xy_m[0]), float(g.origin_xy_m[1]))
                return g.to_occupancy_int8(), origin, float(g.resolution_m)
        finally:
            self._map_cpu_s += time.thread_time() - cpu0

    def _map_due(self) -> bool:
        """A map is due; it waits while scans are queued (their poses are more urgent),
        but not beyond three periods."""
        if self.publisher is None:
            return False
        age = time.monotonic() - self._last_map_pub
        period = self.dcfg.map_publish_period_s
        queued = self._slam_q is not None and self._slam_q.qsize() > 0
        return age >= period and (not queued or age >= 3 * period)

    async def _slam_loop(self) -> None:
        loop = asyncio.get_running_loop()
        assert self._slam_q is not None
        while True:
            scan, odom = await self._slam_q.get()
            self._slam_busy_since = time.monotonic()
            # the scan goes out with its pose as soon as the filter knows it (the lead
            # particle's, matched first; SlamFilter.process), and the 50 Hz pose stream is
            # re-anchored on it: that is the scan-to-pose latency (bench/daemon.py)
            early: list[tuple[float, float, float]] = []

            def on_pose(
                pose: Any,
                scan: LaserScan = scan,
                odom: OdometryPose = odom,
                early: list[Any] = early,
            ) -> None:
                xyz = (float(pose[0]), float(pose[1]), float(pose[2]))
                early.append(xyz)
                loop.call_soon_threadsafe(self._early_pose, scan, odom, xyz)

            try:
                upd = await loop.run_in_executor(
                    self._slam_exec, self._slam_step, scan, odom, on_pose
                )
            except Exception:
                self.counters.slam_errors += 1
                log.exception("SLAM update failed on scan %d", scan.source_index)
                continue
            finally:
                self._slam_busy_since = None
            self._slam_done += 1
            self._on_slam_update(scan, odom, upd, published=bool(early))
            if self._map_due():
                self._last_map_pub = time.monotonic()
                try:
                    occ, origin, res = await loop.run_in_executor(self._slam_exec, self._map_step)
                    self.publisher.publish_map(occ, origin, res)
                except CarslamError as exc:
                    log.debug("map not published: %s", exc)
                except Exception:
                    self.counters.slam_errors += 1
                    log.exception("map export failed")

    def _early_pose(
        self, scan: LaserScan, odom: OdometryPose, pose: tuple[float, float, float]
    ) -> None:
        """On the loop: the filter's early pose of ``scan`` -- publish the scan with it and
        anchor the pose stream on it until the full update replaces it."""
        self._anchor_map = pose
        self._anchor_odom = odom
        self._publish_scan(scan, pose)

    def _on_slam_update(
        self, scan: LaserScan, odom: OdometryPose, upd: Any, *, published: bool = False
    ) -> None:
        pose = tuple(float(v) for v in upd.pose)
        self._last_update = upd
        if upd.processed:
            self.counters.scans_processed += 1
        self._anchor_map = (pose[0], pose[1], pose[2])
        self._anchor_odom = odom
        self._records.append(
            ScanRecord(
                scan.source_index,
                scan.t_s,
                (odom.x_m, odom.y_m, odom.yaw_rad),
                (pose[0], pose[1], pose[2]),
                bool(upd.processed),
                int(getattr(upd, "n_particles", 0)),
                float(getattr(upd, "neff", 0.0)),
                bool(getattr(upd, "resampled", False)),
                float(getattr(upd, "cpu_s", 0.0)),
            )
        )
        latest = self.fusion.latest
        if latest is not None:
            self._publish_pose(latest)
        for hook in self.on_scan_update:
            hook(scan, upd, self.now())
        if not published:
            self._publish_scan(scan, (pose[0], pose[1], pose[2]))

    def _publish_scan(self, scan: LaserScan, pose: tuple[float, float, float]) -> None:
        if self.publisher is None:
            return
        try:
            self.publisher.publish_scan(scan, pose)
        except CarslamError as exc:
            log.debug("scan not published: %s", exc)

    # ------------------------------------------------------------------ transmit path

    def _send(self, frame: Any) -> bool:
        if self.read_only or self.bus is None:
            return False
        fid = type(frame).FRAME_ID
        numbered = dataclasses.replace(frame, counter=self._tx_counter[fid] % 16)
        try:
            msg = codec.encode(numbered, timestamp=self._wall_clock())
            self.bus.send(msg, timeout=self.config.can.send_timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self.counters.send_failures += 1
            n = self.counters.send_failures
            if n & (n - 1) == 0:
                log.warning("CAN send of %s failed (%d so far): %s", type(frame).__name__, n, exc)
            return False
        self._tx_counter[fid] += 1
        self.counters.frames_sent += 1
        if self._recorder is not None:  # the recording holds both directions of the bus
            self._recorder.on_message_received(msg)
        return True

    async def _teleop_loop(self) -> None:
        while True:
            self._loop_ticks += 1
            now = self._wall_clock()
            for frame in self.teleop.due(now):
                self._send(frame)
            delay = self.teleop.next_due_s() - self._wall_clock()
            await asyncio.sleep(min(max(delay, 0.001), self.config.teleop.drive_period_s))

    def take_command(self, cmd: Any) -> bool:
        """A validated client command (transport TeleopCommand or carslam.teleop's)."""
        self.counters.teleop_commands += 1
        own = TeleopCommand(
            seq=int(cmd.seq),
            throttle_pct=float(cmd.throttle_pct),
            steering_pct=float(cmd.steering_pct),
            enable=bool(cmd.enable),
            estop=bool(cmd.estop),
            headlights=bool(cmd.headlights),
            brake_light=bool(cmd.brake_light),
            indicator_left=bool(cmd.indicator_left),
            indicator_right=bool(cmd.indicator_right),
            hazard=bool(cmd.hazard),
            buzzer=int(cmd.buzzer),
            client=str(getattr(cmd, "client", "")),
        )
        return self.teleop.command(own, self._wall_clock())

    async def _command_loop(self) -> None:
        server = self.server
        while True:
            cmd = await server.recv()
            if cmd is None:
                continue
            self.take_command(cmd)

    def _heartbeat_info(self) -> HeartbeatInfo:
        upd = self._last_update
        particles = int(getattr(upd, "n_particles", 0)) if upd is not None else 0
        return HeartbeatInfo(self.host_state, self._cpu_pct, particles)

    # ------------------------------------------------------------------ health, diag, saving

    def _update_health(self) -> None:
        if self.host_state in (HostState.STARTING, HostState.STOPPING):
            return
        now = self.now()
        since = now - self._started_s
        reasons = []
        d = self.dcfg

        def stale(last: float | None, limit: float) -> bool:
            return (now - last > limit) if last is not None else since > limit

        gw = self.gateway
        if stale(gw.last_scan_s, d.lidar_stall_s):
            reasons.append("lidar_stalled")
        if stale(gw.last_odometry_s, d.odometry_stall_s):
            reasons.append("odometry_stalled")
        if stale(gw.last_status_s, d.status_stall_s):
            reasons.append("stm32_silent")
        if self._notifier_dead():
            reasons.append("can_receive_failed")
        mono = time.monotonic()
        if self._recent("bus_off", gw.counters.error_classes.get("bus_off", 0), mono, 2.0):
            reasons.append("can_bus_off")
        if self._recent("send_failures", self.counters.send_failures, mono, 1.0):
            reasons.append("can_send_failing")
        self.degraded_reasons = tuple(reasons)
        new = HostState.DEGRADED if reasons else HostState.RUNNING
        if new != self.host_state:
            log.warning("host state %s -> %s %s", self.host_state.name, new.name, reasons or "")
            self.host_state = new
            self._notify(STATUS=self._status_line())

    def _recent(self, name: str, count: int, mono: float, window_s: float) -> bool:
        """``count`` (a counter) increased within the last ``window_s`` seconds."""
        last_count, last_change = self._counter_marks.get(name, (0, -math.inf))
        if count != last_count:
            self._counter_marks[name] = (count, mono)
            return True
        return mono - last_change < window_s

    def _notifier_dead(self) -> bool:
        n = self._notifier
        return n is not None and getattr(n, "exception", None) is not None

    def _status_line(self) -> str:
        st = self.receiver.stats
        return (
            f"{self.host_state.name.lower()} {' '.join(self.degraded_reasons)}".strip()
            + f"; scans {st.scans_complete}+{st.scans_partial} partial,"
            f" {self.counters.scans_processed} processed; STM32 {self.source.stm32.state_name}"
        )

    def stats(self) -> dict[str, Any]:
        """Everything counted, JSON-ready (diag and stats.json use it)."""
        upd = self._last_update
        out: dict[str, Any] = {
            "host_state": self.host_state.name,
            "degraded": list(self.degraded_reasons),
            **self.gateway.stats(),
            "daemon": self.counters.as_dict(),
            "teleop": {
                **self.teleop.counters.as_dict(),
                "estop_latched": self.teleop.estop_latched,
                "rearm_required": self.teleop.rearm_required,
            },
            "queues": {
                "slam": self._slam_q.qsize() if self._slam_q is not None else 0,
                "slam_dropped": self._slam_q.dropped if self._slam_q is not None else 0,
                "collate_scan": self.gateway.scans_waiting(),
            },
            "slam": {
                "particles": int(getattr(upd, "n_particles", 0)) if upd is not None else 0,
                "neff": float(getattr(upd, "neff", 0.0)) if upd is not None else 0.0,
                "scans": len(self._records),
                "processed": self.counters.scans_processed,
            },
            "cpu_pct": self._cpu_pct,
            "loop_cores": self.loop_cores,
            "slam_budget_cores": getattr(getattr(self._slam, "budget", None), "cores", None),
        }
        if self._recorder is not None:
            out["recording"] = self._recorder.stats()
        if self.publisher is not None:
            out["transport"] = {"pub": self.publisher.diag()}
        if self.server is not None:
            out.setdefault("transport", {})["router"] = dict(self.server.stats)
        return out

    async def _housekeeping_loop(self) -> None:
        """1 Hz-ish: health, CPU, diag, watchdog, notifier supervision."""
        import psutil

        proc = psutil.Process()
        proc.cpu_percent(None)
        loop_cpu0, loop_wall0 = self._loop_share_cpu_s(), time.monotonic()
        wd_period = self._watchdog_period()
        next_diag = next_wd = time.monotonic()
        last_ticks = -1
        last_slam_done = -1
        while True:
            await asyncio.sleep(0.05)
            mono = time.monotonic()
            self._to_slam(self.gateway.poll(self.now()))  # scans whose odometry stalled
            self._update_health()
            if self._notifier_dead():
                self._restart_notifier()
            if mono >= next_diag:
                next_diag = mono + self.dcfg.diag_period_s
                self._cpu_pct = float(proc.cpu_percent(None))
                loop_cpu, wall = self._loop_share_cpu_s(), time.monotonic()
                self._share_budget((loop_cpu - loop_cpu0) / max(wall - loop_wall0, 1e-3))
                loop_cpu0, loop_wall0 = loop_cpu, wall
                if self.publisher is not None:
                    try:
                        self.publisher.publish_diag(self.stats())
                    except CarslamError as exc:
                        log.debug("diag not published: %s", exc)
            if wd_period and mono >= next_wd:
                next_wd = mono + wd_period
                loop_alive = self.read_only or self._loop_ticks != last_ticks
                slam_ok = self._slam_ok(mono, last_slam_done)
                if loop_alive and slam_ok:
                    self._notify(WATCHDOG=1)
                last_ticks = self._loop_ticks
                last_slam_done = self._slam_done

    def _loop_share_cpu_s(self) -> float:
        """On the loop: CPU so far of what the filter's budget does not measure (this thread's
        and the map exports')."""
        return time.thread_time() + self._map_cpu_s

    def _share_budget(self, loop_cores: float) -> None:
        """Give the filter what the event loop leaves of ``[slam] cpu_budget_cores``.

        The loop (CAN decoding, odometry, collation, ZeroMQ, teleop) and the map exports for
        the ``map`` stream (on the SLAM thread, outside the filter's own measure) cost about a
        tenth of a core at the car's 840 frames/s; with ``daemon.budget_covers_daemon`` the
        whole daemon, not just the filter, stays within the budget.  Smoothed; the filter
        keeps >= 1/4.
        """
        self.loop_cores = (
            loop_cores if self.loop_cores is None else (0.7 * self.loop_cores + 0.3 * loop_cores)
        )
        total = float(getattr(self.config.slam, "cpu_budget_cores", 0.0))
        budget = getattr(self._slam, "budget", None)
        if not self.dcfg.budget_covers_daemon or total <= 0 or budget is None:
            return
        if hasattr(budget, "cores"):
            budget.cores = max(0.25 * total, total - self.loop_cores)

    def _slam_ok(self, mono: float, last_done: int) -> bool:
        busy = self._slam_busy_since
        if busy is None:
            return True
        return mono - busy < self.dcfg.slam_stuck_s or self._slam_done != last_done

    def _watchdog_period(self) -> float:
        if self.dcfg.watchdog_period_s > 0:
            return self.dcfg.watchdog_period_s
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec or (pid and pid.isdigit() and int(pid) != os.getpid()):
            return 0.0
        try:
            return max(0.05, int(usec) / 2e6)
        except ValueError:
            return 0.0

    def _restart_notifier(self) -> None:
        old = self._notifier
        if old is None:
            return
        self.counters.notifier_restarts += 1
        with contextlib.suppress(Exception):
            old.stop(timeout=0.1)
        self._notifier = None
        try:
            self._notifier = self._make_notifier()
        except Exception as exc:
            log.error("cannot restart the CAN notifier: %s", exc)

    def _stop_notifier(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(0.5)

    def _make_notifier(self) -> can.Notifier:
        listeners: list[Any] = [_Listener(self)]
        if self._recorder is not None:
            listeners.append(self._recorder)
        return can.Notifier(self.bus, listeners, timeout=0.1, loop=asyncio.get_running_loop())

    def snapshot(self) -> Snapshot:
        """Map + trajectory as they stand (call on the SLAM thread or with it idle)."""
        from carslam.commands.map import fill_trajectory

        with self._slam_lock:
            recs = list(self._records)
            best = list(self._slam.best_trajectory()) if self._slam is not None and recs else []
            grid = self._slam.best_map() if self._slam is not None and recs else None
            occ = grid.to_occupancy_int8() if grid is not None else None
            origin = tuple(float(v) for v in grid.origin_xy_m) if grid is not None else (0.0, 0.0)
            res = float(grid.resolution_m) if grid is not None else 0.05
            fstats = dict(self._slam.stats()) if self._slam is not None else {}
        n = len(recs)
        t_s = np.array([r.t_s for r in recs], dtype=np.float64)
        online = np.array([r.online for r in recs], dtype=np.float64).reshape(n, 3)
        if n:
            index_of = {r.index: i for i, r in enumerate(recs)}
            best_rows = [(index_of[int(k)], p) for k, p in best if int(k) in index_of]
            odom = np.array([r.odom for r in recs], dtype=np.float64)
            traj, _ = fill_trajectory(odom, best_rows, n)
        else:
            traj = np.zeros((0, 3))
        return Snapshot(occ, res, (float(origin[0]), float(origin[1])), t_s, traj, online, fstats)

    async def take_snapshot(self) -> Snapshot:
        """:meth:`snapshot` on the SLAM thread (never concurrently with an update)."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._slam_exec, self.snapshot)

    @property
    def records(self) -> list[ScanRecord]:
        return self._records

    async def save(self) -> list[Path]:
        """Save map + trajectory into the state directory (snapshot on the SLAM thread)."""
        loop = asyncio.get_running_loop()
        try:
            snap = await loop.run_in_executor(self._slam_exec, self.snapshot)
            written = await loop.run_in_executor(self._io_exec, save_snapshot, self.state_dir, snap)
        except Exception as exc:
            self.counters.save_errors += 1
            log.error("saving into %s failed: %s", self.state_dir, exc)
            return []
        self.counters.saves += 1
        return written

    async def _save_loop(self) -> None:
        period = self.dcfg.save_period_s
        if period <= 0:
            await asyncio.Event().wait()
        while True:
            await asyncio.sleep(period)
            if self._records:
                await self.save()

    # ------------------------------------------------------------------ lifecycle

    async def run(self, *, install_signal_handlers: bool = False) -> int:
        """Run until :meth:`request_stop` (or SIGTERM/SIGINT with handlers); return 0."""
        loop = asyncio.get_running_loop()
        cleanup: list[tuple[str, Callable[[], Any]]] = []
        if install_signal_handlers:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop)
                cleanup.append(
                    (f"signal {sig.name}", functools.partial(loop.remove_signal_handler, sig))
                )
        try:
            await self._start(cleanup)
            if not self._stop.is_set():
                self._notify(READY=1, STATUS="running")
                self.ready.set()
                await self._serve_until_stopped()
        finally:
            self.host_state = HostState.STOPPING
            self._notify(STOPPING=1, STATUS="stopping")
            await self._shutdown(cleanup)
            self.stopped.set()
        if self.errors:
            log.error("shutdown finished with %d error(s)", len(self.errors))
        return 0

    async def _start(self, cleanup: list[tuple[str, Callable[[], Any]]]) -> None:
        self._started_s = self.now()
        self.state_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.state_dir)
        self._slam_exec = ThreadPoolExecutor(1, thread_name_prefix="carslam-slam")
        cleanup.append(("SLAM worker", lambda: self._slam_exec.shutdown(wait=True)))  # type: ignore[union-attr]
        self._io_exec = ThreadPoolExecutor(1, thread_name_prefix="carslam-io")
        cleanup.append(("I/O worker", lambda: self._io_exec.shutdown(wait=True)))  # type: ignore[union-attr]
        self._slam_q = DropOldestQueue(self.dcfg.slam_queue_size)
        loop = asyncio.get_running_loop()
        self._notify(STATUS="loading SLAM kernels")
        self._slam = await loop.run_in_executor(self._slam_exec, self._build_filter)
        if self.bus is None:
            self.bus = await self._open_bus_retrying()
            if self.bus is None:
                return  # stop requested while waiting for the bus
            cleanup.append(("CAN bus", self.bus.shutdown))
        rec_path = self.config.can.record_file(self.state_dir)
        if rec_path is not None:
            self._recorder = RotatingCandumpRecorder(
                rec_path,
                max_bytes=self.config.can.record_max_bytes,
                channel=recording_channel(self.config.can),
                on_error=self._on_record_error,
            )
            cleanup.append(("bus recording", self._recorder.stop))
        if self.serve:
            self._open_transport(cleanup)
        self._notifier = self._make_notifier()
        cleanup.append(("CAN notifier", self._stop_notifier))
        self._started_s = self.now()
        self.host_state = HostState.RUNNING

    async def _open_bus_retrying(self) -> Any:
        """Open the configured bus; while it cannot be opened, say why and retry every 2 s."""
        loop = asyncio.get_running_loop()
        attempt = 0
        while not self._stop.is_set():
            try:
                return await loop.run_in_executor(self._io_exec, open_bus, self.config.can)
            except DaemonError as exc:
                attempt += 1
                self.counters.bus_open_failures += 1
                if attempt == 1 or attempt % 30 == 0:
                    log.error("%s (retrying every 2 s)", exc)
                self._notify(STATUS=f"waiting for the CAN bus: {exc}")
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), 2.0)
        return None

    def _build_filter(self) -> Any:
        slam = self._slam_factory(self.config.slam, self.dcfg.seed)
        if self.dcfg.warm_up_kernels:
            warm = self._slam_factory(self.config.slam, self.dcfg.seed)
            n = 360
            ang = np.arange(n) * 2 * math.pi / n
            ranges = np.full(n, 3.0)
            scan = LaserScan(
                t_s=0.0,
                ranges_m=ranges,
                status=np.zeros(n, dtype=np.uint8),
                angle_min_rad=0.0,
                angle_increment_rad=2 * math.pi / n,
                mount=self.config.can.lidar_mount,
            )
            del ang
            warm.process(scan, OdometryPose(0.0, 0.0, 0.0, 0.0))
            warm.process(dataclasses.replace(scan, t_s=1.0), OdometryPose(1.0, 0.3, 0.0, 0.2))
            warm.best_map().to_occupancy_int8()
        return slam

    def _open_transport(self, cleanup: list[tuple[str, Callable[[], Any]]]) -> None:
        import zmq
        import zmq.asyncio

        from carslam.transport.publisher import StreamPublisher

        ctx = self._zmq_context
        if ctx is None:
            ctx = zmq.asyncio.Context()
            cleanup.append(("ZeroMQ context", lambda: ctx.term()))
        tcfg = self.config.transport
        self.publisher = StreamPublisher(ctx, tcfg)
        cleanup.append(("PUB socket", self.publisher.close))
        try:
            from carslam.transport.server import CommandServer
        except ImportError:
            log.warning("carslam.transport.server is not available: no ROUTER socket")
            return
        self.server = CommandServer(ctx, tcfg, self.publisher.map_snapshot)
        cleanup.append(("ROUTER socket", self.server.close))

    async def _serve_until_stopped(self) -> None:

        async def stopper() -> None:
            await self._stop.wait()
            raise _StopRequestedError

        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(stopper(), name="stop")
                tg.create_task(self._slam_loop(), name="slam")
                tg.create_task(self._housekeeping_loop(), name="housekeeping")
                tg.create_task(self._save_loop(), name="save")
                if not self.read_only:
                    tg.create_task(self._teleop_loop(), name="teleop")
                if self.server is not None:
                    tg.create_task(self._command_loop(), name="commands")
        except* _StopRequestedError:
            pass

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Wait until every queued scan went through SLAM (replay end, tests)."""
        self._to_slam(self.gateway.finish())
        deadline = time.monotonic() + timeout_s
        while self.slam_backlog() > 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)

    def _write_stats(self) -> None:
        """``stats.json`` in the state directory: every counter of this run (atomic)."""
        try:
            text = json.dumps(self.stats(), indent=2, default=str) + "\n"
            atomic_write(self.state_dir / "stats.json", lambda p: p.write_text(text, "utf-8"))
        except (OSError, TypeError, ValueError) as exc:
            self.errors.append(exc)
            log.error("writing %s failed: %s", self.state_dir / "stats.json", exc)

    async def _shutdown(self, cleanup: list[tuple[str, Callable[[], Any]]]) -> None:
        # stop commanding the car first: one neutral DRIVE_CMD, a STOPPING heartbeat
        if not self.read_only and self.bus is not None:
            self._send(DriveCmd(throttle=0, steering=0, enable=0, estop=0))
            self._send(self.teleop.heartbeat_frame())
        if self._notifier is not None:
            with contextlib.suppress(Exception):
                self._notifier.stop(0.5)
        if self.save_on_exit and self._records and self._slam_exec is not None:
            try:
                await asyncio.wait_for(self.save(), self.dcfg.shutdown_timeout_s)
            except TimeoutError as exc:
                self.errors.append(exc)
                log.error("final save did not finish in %.1f s", self.dcfg.shutdown_timeout_s)
        if self.save_on_exit:
            self._write_stats()
        for what, close in reversed(cleanup):
            try:
                res = close()
                if asyncio.iscoroutine(res):
                    await res
            except Exception as exc:
                self.errors.append(exc)
                log.error("closing %s failed: %s", what, exc)


class _StopRequestedError(Exception):
    """Raised inside the task group to end it (the graceful-exit path)."""
