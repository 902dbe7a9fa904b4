"""``Daemon``: the lifecycle and the wiring of the daemon's parts (see the package docstring).

One graceful-exit path: SIGTERM/SIGINT (when :meth:`Daemon.run` installs handlers) and
:meth:`Daemon.request_stop` set the same event; the tasks of one ``TaskGroup`` end, the map and
trajectory are saved (atomically), and the resources are closed in reverse order of opening,
collecting errors instead of losing them.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import signal
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from carslam.daemon.counters import DaemonCounters
from carslam.daemon.estop import FILE_NAME as ESTOP_FILE
from carslam.daemon.estop import EstopLatchFile
from carslam.daemon.health import Health, watchdog_period_s
from carslam.daemon.persist import (
    RotatingCandumpRecorder,
    Snapshot,
    recording_channel,
    remove_stale_temporaries,
    save_snapshot,
    write_stats,
)
from carslam.daemon.poses import PoseAnchor
from carslam.daemon.receive import (
    CallbackListener,
    NotifierSupervisor,
    discard_queued,
    has_socket,
    open_bus,
)
from carslam.daemon.slam_worker import RecordHistory, SlamWorker
from carslam.daemon.stalls import StallTracer
from carslam.daemon.transmit import Transmitter
from carslam.errors import CarslamError, DaemonError
from carslam.mapping.api import FilterFactory, UpdateLike, default_filter_factory
from carslam.odometry.gateway import Gateway
from carslam.sensor.types import LaserScan, OdometryPose
from carslam.teleop import HeartbeatInfo, TeleopCommand, TeleopController
from carslam.transform import Pose
from firmware_protocol.frames import DriveCmd, HostState

if TYPE_CHECKING:
    from carslam.config import CarslamConfig
    from carslam.daemon.explore import ExploreDriver
    from carslam.transport.canstream import CanBatcher
    from carslam.transport.publisher import StreamPublisher
    from carslam.transport.server import CommandServer

log = logging.getLogger(__name__)

#: a receive stamp this far ahead of the wall clock means the clock was stepped back since
#: (kernel stamps and ``time.time()`` are the same clock: a frame is never stamped later)
STAMP_AHEAD_S = 0.002

Cleanup = list[tuple[str, Callable[[], Any]]]


def _load_notify() -> Callable[..., Any]:
    try:
        from carslam import sdnotify
    except ImportError:  # pragma: no cover - the platform module is optional
        return lambda *a, **k: False
    return sdnotify.notify


class _StopRequestedError(Exception):
    """Raised inside the task group to end it (the graceful-exit path)."""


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
        bus: can.BusABC | None = None,
        clock: Callable[[], float] = time.time,
        data_clock: bool = False,
        serve: bool = True,
        zmq_context: Any = None,
        slam_factory: FilterFactory | None = None,
        notify: Callable[..., Any] | None = None,
        state_dir: Path | None = None,
        read_only: bool = False,
        save_on_exit: bool = True,
    ) -> None:
        self.config = config
        self.dcfg = config.daemon
        self.bus: can.BusABC | None = bus
        self._wall_clock = clock
        self.data_clock = data_clock
        self._data_now_s = -math.inf
        self.serve = serve
        self._zmq_context = zmq_context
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
        self.counters = DaemonCounters()
        self.health = Health(config, self._notify)
        self.teleop = TeleopController(config.teleop, heartbeat=self._heartbeat_info)
        self.estop_file = EstopLatchFile(self.state_dir / ESTOP_FILE)
        self.teleop.on_latch = self._estop_changed
        self.tx = Transmitter(
            config, self.teleop, self.counters, clock=clock, read_only=self.read_only
        )
        self.tx.bus = bus
        self.poses = PoseAnchor()
        self.slam = SlamWorker(
            config,
            self.counters,
            slam_factory or default_filter_factory,
            on_early=self._early_pose,
            on_update=self._on_slam_update,
        )
        self.ready = asyncio.Event()
        self.stopped = asyncio.Event()
        self._stop = asyncio.Event()  # the one exit path (set before run(): exits at once)
        self._io_exec: ThreadPoolExecutor | None = None
        self._rx: NotifierSupervisor | None = None
        self._recorder: RotatingCandumpRecorder | None = None
        self.publisher: StreamPublisher | None = None
        self.server: CommandServer | None = None
        self.can_stream: CanBatcher | None = None  #: the ``can`` topic (when serving)
        #: the explorer (``[explore] enabled`` and not read-only; made in _start)
        self.explore: ExploreDriver | None = None
        self._stm32_resets_seen = 0
        self._rx_lag_max_s = 0.0  #: the most a frame waited to be read, from READY=1 on
        #: the bus stamps frames when they arrive (a socket: SocketCAN), not when handed over
        self._kernel_stamps = False
        self._proc: Any = None  #: psutil.Process of this daemon (made in _start)
        self.errors: list[BaseException] = []
        #: hooks for tests and the replay/bench: called on the loop
        self.on_scan_update: list[Callable[[LaserScan, UpdateLike, float], None]] = []
        self.on_pose: list[Callable[[float, Pose], None]] = []

    # ------------------------------------------------------------------ clocks and state

    def now(self) -> float:
        if self.data_clock:
            return self._data_now_s if self._data_now_s > -math.inf else 0.0
        return self._wall_clock()

    def request_stop(self) -> None:
        """Ask the daemon to exit gracefully (the one exit path; signal handlers call it)."""
        self._stop.set()

    @property
    def host_state(self) -> HostState:
        return self.health.host_state

    @property
    def degraded_reasons(self) -> tuple[str, ...]:
        return self.health.degraded_reasons

    @property
    def last_pose_map(self) -> Pose:
        """The newest pose of the pose stream, map frame."""
        return self.poses.last_pose_map

    @property
    def records(self) -> RecordHistory:
        return self.slam.records

    @property
    def loop_cores(self) -> float | None:
        return self.health.loop_cores

    def slam_backlog(self) -> int:
        """Scans waiting for or inside the SLAM worker, plus scans waiting in collation."""
        return self.slam_pending() + self.gateway.scans_waiting()

    def slam_pending(self) -> int:
        """Scans queued for or inside the SLAM worker."""
        return self.slam.pending()

    def take_command(self, cmd: TeleopCommand) -> bool:
        """A validated client command (the transport's, or one made in-process)."""
        return self.tx.take_command(cmd)

    def _estop_changed(self, latched: bool, by: str) -> None:
        """The latch changed: persist it at once (a SIGKILL right after must not lose it)."""
        try:
            if latched:
                self.estop_file.save(by)
                log.warning("E-STOP latched by %s", by[:16] or "an in-process command")
            else:
                self.estop_file.clear()
                log.warning("e-stop released by %s", by[:16] or "an in-process command")
        except OSError as exc:
            self.counters.estop_persist_errors += 1
            log.error("the e-stop latch could not be saved in %s: %s", self.estop_file.path, exc)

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
        if msg.timestamp and not self.data_clock and self.ready.is_set():
            # how far behind the bus this loop reads (receive timestamps are wall clock)
            lag_s = time.time() - msg.timestamp
            self._rx_lag_max_s = max(self._rx_lag_max_s, lag_s)
            if self._kernel_stamps:
                limit_s = self.config.teleop.max_rx_lag_s
                self.teleop.bus_late = limit_s > 0 and lag_s >= limit_s
        status_frames = self.gateway.status_frames()
        poses, pairs = self.gateway.feed(msg, self.now())
        info = self.gateway.stm32_state()
        if info.resets != self._stm32_resets_seen:
            self._stm32_resets_seen = n = info.resets
            if self.gateway.status_frames() > 1 and n & (n - 1) == 0:  # a reset storm: few lines
                log.warning(
                    "STM32 restarted (%d restarts so far): resynchronised;"
                    " teleop needs enable 0 -> 1",
                    n,
                )
            self.teleop.stm32_restarted()
        tripped = info.state_name == "FAILSAFE" and "cmd_timeout" in info.fault_names
        if tripped and self.teleop.firmware_failsafe():
            self.counters.firmware_deadman_trips += 1
            log.warning(
                "the STM32's deadman tripped (no DRIVE_CMD for 200 ms: the daemon stalled?);"
                " standing until the client re-arms (enable 0 -> 1)"
            )
        if msg.timestamp and not self.data_clock and self.gateway.status_frames() != status_frames:
            # a valid STATUS, after what it revealed: it may confirm a waiting rise of enable
            stamp_s = self._mono_stamp(float(msg.timestamp))
            if stamp_s is not None:
                self.teleop.status_seen(stamp_s, ready=info.state_name != "BOOT")
        for pose in poses:
            self._publish_pose(pose)
        self.slam.put(pairs)

    def _mono_stamp(self, stamp_s: float) -> float | None:
        """A receive timestamp (wall clock) on the drive loop's monotonic clock, through the
        offset between the two now; None for a stamp later than the wall clock now (it was
        stepped back since: the frame would look newer than it is -- the unsafe direction for
        a rise of enable, which it must not confirm; stepped forward, it looks older)."""
        mono_s, wall_s = self.tx.mono_clock(), time.time()
        if stamp_s > wall_s + STAMP_AHEAD_S:
            self.counters.status_stamps_ahead += 1
            return None
        return min(stamp_s - (wall_s - mono_s), mono_s)

    def _publish_pose(self, pose: OdometryPose) -> None:
        x, y, yaw = pose_map = self.poses.to_map(pose)
        for hook in self.on_pose:
            hook(pose.t_s, pose_map)
        if self.publisher is not None:
            try:
                self.publisher.publish_pose(
                    pose.t_s,
                    x,
                    y,
                    yaw,
                    v_m_s=pose.v_m_s,
                    yaw_rate_rad_s=pose.yaw_rate_rad_s,
                    odom=(pose.x_m, pose.y_m, pose.yaw_rad),
                )
            except CarslamError as exc:
                log.debug("pose not published: %s", exc)

    # ------------------------------------------------------------------ SLAM results

    def _early_pose(self, scan: LaserScan, odom: OdometryPose, pose: Pose) -> None:
        """On the loop: the filter's early pose of ``scan`` -- publish the scan with it and
        anchor the pose stream on it until the full update replaces it."""
        self.poses.anchor(pose, odom)
        self._publish_scan(scan, pose)

    def _on_slam_update(
        self, scan: LaserScan, odom: OdometryPose, pose: Pose, upd: UpdateLike, published: bool
    ) -> None:
        self.poses.anchor(pose, odom)
        latest = self.gateway.latest_pose()
        if latest is not None:
            self._publish_pose(latest)
        for hook in self.on_scan_update:
            hook(scan, upd, self.now())
        if not published:
            self._publish_scan(scan, pose)

    def _publish_scan(self, scan: LaserScan, pose: Pose) -> None:
        if self.publisher is None:
            return
        try:
            self.publisher.publish_scan(scan, pose)
        except CarslamError as exc:
            log.debug("scan not published: %s", exc)

    def _heartbeat_info(self) -> HeartbeatInfo:
        return HeartbeatInfo(self.health.host_state, self.health.cpu_pct, self.slam.particles())

    # ------------------------------------------------------------------ health, diag, saving

    def _notifier_dead(self) -> bool:
        return self._rx is not None and self._rx.dead()

    def _status_line(self) -> str:
        st = self.gateway.receiver.stats
        return (
            f"{self.host_state.name.lower()} {' '.join(self.degraded_reasons)}".strip()
            + f"; scans {st.scans_complete}+{st.scans_partial} partial,"
            f" {self.counters.scans_processed} processed;"
            f" STM32 {self.gateway.stm32_state().state_name}"
        )

    def stats(self) -> dict[str, Any]:
        """Everything counted, JSON-ready (diag and stats.json use it)."""
        q = self.slam.queue
        slam = self.slam.filter
        out: dict[str, Any] = {
            "host_state": self.host_state.name,
            "degraded": list(self.degraded_reasons),
            **self.gateway.stats(),
            "daemon": {**self.counters.as_dict(), "rx_lag_max_s": round(self._rx_lag_max_s, 4)},
            "teleop": {
                **self.teleop.counters.as_dict(),
                "estop_latched": self.teleop.estop_latched,
                "estop_by": self.teleop.estop_by,
                "rearm_required": self.teleop.rearm_required,
                "bus_late": self.teleop.bus_late,
                "rise_waiting": self.teleop.rise_waiting,
                "rise_wait_last_s": round(self.teleop.rise_wait_last_s, 4),
                "rise_wait_max_s": round(self.teleop.rise_wait_max_s, 4),
                "loop_longest_gap_s": round(self.tx.longest_gap_s, 4),
            },
            "queues": {
                "slam": q.qsize() if q is not None else 0,
                "slam_dropped": q.dropped if q is not None else 0,
                "collate_scan": self.gateway.scans_waiting(),
            },
            "slam": self.slam.stats(),
            "cpu_pct": self.health.cpu_pct,
            "loop_cores": self.health.loop_cores,
            "slam_budget_cores": slam.cpu_budget_cores if slam is not None else None,
        }
        if self._recorder is not None:
            out["recording"] = self._recorder.stats()
        if self.publisher is not None:
            out["transport"] = {"pub": self.publisher.diag()}
        if self.server is not None:
            out.setdefault("transport", {})["router"] = dict(self.server.stats)
        if self.explore is not None:
            out["explore"] = self.explore.status()
        return out

    def _loop_share_cpu_s(self) -> float:
        """On the loop: CPU so far of what the filter's budget does not measure (this thread's,
        the map exports' and the explorer thread's)."""
        explore = self.explore.thread_cpu_s if self.explore is not None else 0.0
        return time.thread_time() + self.slam.map_cpu_s + explore

    async def _housekeeping_loop(self) -> None:
        """1 Hz-ish: health, CPU, diag, watchdog, notifier supervision."""
        proc = self._proc
        assert proc is not None
        loop_cpu0, loop_wall0 = self._loop_share_cpu_s(), time.monotonic()
        wd_period = watchdog_period_s(self.dcfg.watchdog_period_s)
        next_diag = next_wd = time.monotonic()
        last_ticks = -1
        last_slam_done = -1
        while True:
            await asyncio.sleep(0.05)
            mono = time.monotonic()
            if self.can_stream is not None:
                self._flush_can(mono)
            self.slam.put(self.gateway.poll(self.now()))  # scans whose odometry stalled
            self.health.update(
                self.now(),
                mono,
                self.gateway,
                notifier_dead=self._notifier_dead(),
                send_failures=self.counters.send_failures,
                status_line=self._status_line,
            )
            if self._rx is not None and self._rx.dead():
                self.counters.notifier_restarts += 1
                self._rx.restart()
            if mono >= next_diag:
                next_diag = mono + self.dcfg.diag_period_s
                self.health.cpu_pct = float(proc.cpu_percent(None))
                loop_cpu, wall = self._loop_share_cpu_s(), time.monotonic()
                self.health.share_budget(
                    (loop_cpu - loop_cpu0) / max(wall - loop_wall0, 1e-3), self.slam.filter
                )
                loop_cpu0, loop_wall0 = loop_cpu, wall
                if self.publisher is not None:
                    try:
                        self.publisher.publish_diag(self.stats())
                    except CarslamError as exc:
                        log.debug("diag not published: %s", exc)
            if wd_period and mono >= next_wd:
                next_wd = mono + wd_period
                loop_alive = self.read_only or self.tx.ticks != last_ticks
                if loop_alive and self.slam.ok(mono, last_slam_done):
                    self._notify(WATCHDOG=1)
                last_ticks = self.tx.ticks
                last_slam_done = self.slam.done

    def _flush_can(self, mono: float) -> None:
        """The ``can`` topic's batch (sent only while a client subscribes to it)."""
        assert self.can_stream is not None
        try:
            self.can_stream.flush(mono)
        except CarslamError as exc:
            log.debug("can batch not published: %s", exc)

    async def take_snapshot(self) -> Snapshot:
        """Map + trajectory as they stand, taken on the SLAM thread."""
        return await self.slam.take_snapshot()

    async def save(self) -> list[Path]:
        """Save map + trajectory into the state directory (snapshot on the SLAM thread)."""
        loop = asyncio.get_running_loop()
        try:
            snap = await self.slam.take_snapshot()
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
            if self.slam.records:
                await self.save()

    # ------------------------------------------------------------------ lifecycle

    async def run(self, *, install_signal_handlers: bool = False) -> int:
        """Run until :meth:`request_stop` (or SIGTERM/SIGINT with handlers); return 0."""
        loop = asyncio.get_running_loop()
        cleanup: Cleanup = []
        if install_signal_handlers:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop)
                cleanup.append(
                    (f"signal {sig.name}", functools.partial(loop.remove_signal_handler, sig))
                )
        tracer = StallTracer.from_environment(loop)
        if tracer is not None:
            tracer.start()
            cleanup.append(("stall tracer", tracer.stop))
        try:
            await self._start(cleanup)
            if not self._stop.is_set():
                self._notify(READY=1, STATUS="running")
                self.ready.set()
                await self._serve_until_stopped()
        finally:
            self.health.host_state = HostState.STOPPING
            self._notify(STOPPING=1, STATUS="stopping")
            await self._shutdown(cleanup)
            self.stopped.set()
        if self.errors:
            log.error("shutdown finished with %d error(s)", len(self.errors))
        return 0

    async def _start(self, cleanup: Cleanup) -> None:
        self.health.started_s = self.now()
        self.state_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.state_dir)
        # a daemon always starts standing: re-arm required, the e-stop as the last run left it
        self.teleop.rearm_required = True
        saved = self.estop_file.load()
        if saved is not None:
            self.teleop.restore_latch(str(saved.get("by", "")))
            log.warning(
                "the e-stop is latched (%s): release it explicitly to drive", self.estop_file.path
            )
        # the filter is closed after its thread ended (reverse order)
        cleanup.append(("SLAM filter", self.slam.close_filter))
        self.slam.open()
        cleanup.append(("SLAM worker", self.slam.shutdown_thread))
        self._io_exec = ThreadPoolExecutor(1, thread_name_prefix="carslam-io")
        cleanup.append(("I/O worker", lambda: self._io_exec.shutdown(wait=True)))  # type: ignore[union-attr]
        self._notify(STATUS="loading SLAM kernels")
        await self.slam.build_filter()
        if self.bus is None:
            self.bus = await self._open_bus_retrying()
            if self.bus is None:
                return  # stop requested while waiting for the bus
            cleanup.append(("CAN bus", self.bus.shutdown))
        self.tx.bus = self.bus
        if self.config.explore.enabled and not self.read_only:
            await self._open_explorer(cleanup)
        rec_path = self.config.can.record_file(self.state_dir)
        if rec_path is not None:
            self._recorder = RotatingCandumpRecorder(
                rec_path,
                max_bytes=self.config.can.record_max_bytes,
                channel=recording_channel(self.config.can),
                on_error=self._on_record_error,
                budget_bytes=self.dcfg.record_budget_bytes,
                max_age_s=self.dcfg.record_max_age_s,
                reserve_bytes=self.dcfg.record_reserve_bytes,
            )
            self.tx.recorder = self._recorder
            cleanup.append(("bus recording", self._recorder.stop))
        if self.serve:
            self._open_transport(cleanup)
        # psutil's import and first sample before READY=1, not in the first housekeeping step
        import psutil

        self._proc = psutil.Process()
        self._proc.cpu_percent(None)
        # the last step before READY=1: what queued in the socket meanwhile is stale
        listeners: list[can.Listener] = [CallbackListener(self._on_message, self._on_receive_error)]
        if self._recorder is not None:
            listeners.append(self._recorder)
        self._rx = NotifierSupervisor(self.bus, listeners)
        self.counters.frames_dropped_at_start += discard_queued(self.bus)
        self._kernel_stamps = has_socket(self.bus)
        self._rx.start()
        cleanup.append(("CAN notifier", self._rx.stop))
        self.health.started_s = self.now()
        self.health.host_state = HostState.RUNNING

    async def _open_explorer(self, cleanup: Cleanup) -> None:
        """The explorer (carslam.daemon.explore): its kernels compiled or loaded off the loop;
        closed after the transport (no more requests), before SLAM (its map's source)."""
        from carslam.daemon.explore import ExploreDriver
        from carslam.explore import kernels

        self._notify(STATUS="loading the explorer's kernels")
        await asyncio.get_running_loop().run_in_executor(self._io_exec, kernels.warm_up)
        self.explore = ExploreDriver(self, self.config.explore, threaded=True)
        cleanup.append(("explorer", self.explore.close))

    async def _open_bus_retrying(self) -> can.BusABC | None:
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

    def _open_transport(self, cleanup: Cleanup) -> None:
        import zmq
        import zmq.asyncio

        from carslam.transport.publisher import StreamPublisher

        ctx = self._zmq_context
        if ctx is None:
            ctx = zmq.asyncio.Context()
            cleanup.append(("ZeroMQ context", lambda: ctx.term()))
        tcfg = self.config.transport
        self.publisher = StreamPublisher(ctx, tcfg, threaded=True)
        self.slam.publisher = self.publisher
        cleanup.append(("PUB socket", self.publisher.close))
        self._open_can_stream(self.publisher)
        try:
            from carslam.transport.server import CommandServer
        except ImportError:
            log.warning("carslam.transport.server is not available: no ROUTER socket")
            return
        self.server = CommandServer(ctx, tcfg, self.publisher.map_snapshot)
        if self.explore is not None:
            self.server.handler.explore = self.explore.request
        cleanup.append(("ROUTER socket", self.server.close))

    def _open_can_stream(self, publisher: StreamPublisher) -> None:
        """The ``can`` topic: the gateway's decoded frames, batched, while subscribed."""
        from carslam.transport.canstream import CanBatcher

        self.can_stream = CanBatcher(publisher)
        self.gateway.frame_sink = self.can_stream.add

    async def _serve_until_stopped(self) -> None:

        async def stopper() -> None:
            await self._stop.wait()
            raise _StopRequestedError

        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(stopper(), name="stop")
                tg.create_task(self.slam.run(), name="slam")
                tg.create_task(self._housekeeping_loop(), name="housekeeping")
                tg.create_task(self._save_loop(), name="save")
                if not self.read_only:
                    tg.create_task(self.tx.drive_loop(), name="teleop")
                if self.server is not None:
                    tg.create_task(self.tx.command_loop(self.server), name="commands")
                if self.explore is not None:
                    tg.create_task(self.explore.command_loop(), name="explore")
                    tg.create_task(self.explore.map_loop(), name="explore-map")
        except* _StopRequestedError:
            pass

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Wait until every queued scan went through SLAM (replay end, tests)."""
        self.slam.put(self.gateway.finish())
        deadline = time.monotonic() + timeout_s
        while self.slam_backlog() > 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)

    def _write_stats(self) -> None:
        """``stats.json`` in the state directory: every counter of this run (atomic)."""
        try:
            write_stats(self.state_dir / "stats.json", self.stats())
        except (OSError, TypeError, ValueError) as exc:
            self.errors.append(exc)
            log.error("writing %s failed: %s", self.state_dir / "stats.json", exc)

    async def _shutdown(self, cleanup: Cleanup) -> None:
        # stop commanding the car first: one neutral DRIVE_CMD, a STOPPING heartbeat
        if not self.read_only and self.bus is not None:
            self.tx.send(DriveCmd(throttle=0, steering=0, enable=0, estop=0))
            self.tx.send(self.teleop.heartbeat_frame())
        if self._rx is not None:
            self._rx.stop_quietly(0.5)
        if self.save_on_exit and self.slam.records and self.slam.executor is not None:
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
