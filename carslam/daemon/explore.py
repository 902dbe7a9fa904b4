"""The explorer in the daemon: :class:`ExploreDriver` drives through the human's command path.

It attaches to the daemon's hooks (``on_pose``: the pose stream; ``on_scan_update``: every
SLAM update) and, while exploring, makes a :class:`carslam.teleop.TeleopCommand` every
``[explore] command_period_s`` (50 Hz) from :class:`carslam.explore.explorer.Explorer` and
gives it to :meth:`Daemon.take_command` -- the very path of a client's teleop command: the
controller's clamping, deadman, e-stop latch and re-arm rules apply unchanged, and the
firmware's 200 ms deadman is beneath it.  The map comes from the SLAM thread (the best
particle's grid, every ``MAP_PERIOD_S``, on the worker's executor under its lock).

Off the event loop: the explorer's work on a SLAM update (costmap, frontiers, hybrid A*) runs
on its own thread (``carslam-explore``), one update at a time; while it is busy a newer update
replaces the one waiting (``scans_skipped``), so nothing queues up.  The 50 Hz command is made
on the loop under the same lock, taken without waiting: while a plan holds it the last command
is repeated for at most :data:`HOLD_LAST_S`, then the car is held (throttle 0,
``ticks_held``).

Precedence: a human always wins.  Any command that reaches the daemon from another client
pauses the explorer (it stays paused until started again); an e-stop latched in the
controller, or a re-arm required (STM32 restart, firmware deadman), pauses it too; DEGRADED
(SLAM lost, backlog, bus) makes the safety layer stop the car.  ``start`` / ``pause`` /
``stop`` (:meth:`ExploreDriver.control`; the ROUTER's ``explore`` request calls
:meth:`ExploreDriver.request`): ``start`` is refused while the e-stop is latched (it never
releases it) and re-arms the controller itself (one enable = 0 command) after an STM32 restart
-- an explicit start is a fresh command; ``pause`` and ``stop`` send one neutral command at
once, so the car does not coast on the last command until the deadman.  Which state the
explorer should be in (``mode``) is decided on the loop only; the thread never overrides a
pause.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from carslam.explore.config import ExploreConfig
from carslam.explore.explorer import Explorer
from carslam.explore.follower import SpeedEstimator
from carslam.explore.safety import scan_points_base
from carslam.sensor.types import BinStatus, LaserScan
from carslam.teleop import TeleopCommand
from carslam.transform import between_pose

log = logging.getLogger(__name__)

CLIENT = "explore"  #: the ``client`` of the explorer's commands
MAP_PERIOD_S = 0.5
ACTIONS = ("start", "pause", "stop")
#: while a plan holds the explorer, its last command is repeated at most this long
HOLD_LAST_S = 0.1
#: no pose from the pose stream (odometry) for this long: hold the car
POSE_STALE_S = 0.3

#: (t_s, pose, returns in the car's frame, map or None): one SLAM update for the explorer
_Job = tuple[float, tuple[float, float, float], Any, Any]


class GridFromOccupancy:
    """The published int8 occupancy (-1, 0..100) as the explorer's probability grid.

    The export maps GMapping's wall threshold to 65 (docs/transport.md), so 0.65 is the
    threshold here."""

    occupied_threshold = 0.65

    def __init__(self, occ: Any, origin_xy_m: tuple[float, float], resolution_m: float) -> None:
        occ = np.asarray(occ)
        self.probability = np.where(occ < 0, np.nan, occ.astype(np.float32) / 100.0)
        self.origin_xy_m = origin_xy_m
        self.resolution_m = resolution_m


class ExploreDriver:
    """See the module docstring.  ``threaded=False`` runs the explorer's updates inline (tests
    that drive it step by step)."""

    def __init__(
        self, daemon: Any, config: ExploreConfig | None = None, *, threaded: bool = False
    ) -> None:
        self.daemon = daemon
        self.cfg = config or ExploreConfig(enabled=True)
        self.explorer = Explorer(self.cfg)
        self.speed = SpeedEstimator()
        self.pose: tuple[float, float, float] | None = None
        self.pose_t_s: float | None = None
        self._pose_mono: float | None = None
        self.grid: Any = None
        self.seq = 0
        #: what the explorer should do, decided on the loop: idle / run / paused / stopped
        self.mode = "idle"
        self._start_pending = False
        self.counters: dict[str, int] = {
            "human_overrides": 0,
            "estop_pauses": 0,
            "rearm_pauses": 0,
            "commands": 0,
            "rearms": 0,
            "refused_starts": 0,
            "ticks_held": 0,
            "ticks_repeated": 0,
            "stale_pose_holds": 0,
            "scans_skipped": 0,
            "update_errors": 0,
        }
        self._lock = threading.Lock()  #: held while the explorer is used (thread or loop)
        self._slot_lock = threading.Lock()
        self._next: _Job | None = None
        self._busy = False
        self._last_cmd: tuple[float, TeleopCommand] | None = None
        self._executor = (
            ThreadPoolExecutor(1, thread_name_prefix="carslam-explore") if threaded else None
        )
        #: CPU of the explorer's thread so far (the daemon's budget share counts it)
        self.thread_cpu_s = 0.0
        #: age of the newest SLAM update's scan (its first bin) when it reached the driver
        self.scan_age_s = 0.0
        self.scan_age_max_s = 0.0
        self.closed = False
        daemon.on_pose.append(self._on_pose)
        daemon.on_scan_update.append(self._on_scan_update)
        # every command that reaches the controller passes here: a human's pauses the explorer
        self._take = daemon.tx.take_command
        daemon.tx.take_command = self._take_command

    # ------------------------------------------------------------------ state and control
    @property
    def human_overrides(self) -> int:
        return self.counters["human_overrides"]

    @property
    def sent(self) -> int:
        return self.counters["commands"]

    @property
    def state(self) -> str:
        """idle, exploring, returning, finished, paused or stopped (starting: a start waits
        for the explorer, at most one command period)."""
        if self.mode in ("paused", "stopped"):
            return self.mode
        if self.mode == "run" and self._start_pending:
            return "starting"
        return self.explorer.state

    def control(self, action: str, client: str = "") -> tuple[bool, str]:
        """``start`` / ``pause`` / ``stop``: (accepted, reason of a refusal)."""
        if action not in ACTIONS:
            raise ValueError(f"explore action must be one of {', '.join(ACTIONS)}, got {action!r}")
        ctl = self.daemon.teleop
        who = (client or "an in-process caller")[:16]
        if action == "start":
            reason = ""
            if not self.cfg.enabled:
                reason = "explore_disabled"
            elif ctl.estop_latched:
                reason = "estop_latched"  # an explicit release by a human comes first
            elif self.closed:
                reason = "explore_unavailable"
            if reason:
                self.counters["refused_starts"] += 1
                log.warning("explore start by %s refused: %s", who, reason)
                return False, reason
            if ctl.rearm_required:  # an explicit start is a fresh command: re-arm (enable 0)
                self.counters["rearms"] += 1
                self._send(TeleopCommand(seq=self._next_seq(), client=CLIENT))
            self.mode = "run"
            self._start_pending = True
        else:
            self.mode = "paused" if action == "pause" else "stopped"
            self._start_pending = False
            self._neutral()
        self._try_sync()
        log.warning("explore %s by %s -> %s", action, who, self.state)
        return True, ""

    def request(self, action: str, client: str) -> tuple[bool, str, str, dict[str, Any]]:
        """The ROUTER's ``explore`` request (:data:`carslam.transport.server.ExploreHook`)."""
        if action == "status":
            accepted, reason = True, ""
        else:
            accepted, reason = self.control(action, client)
        return accepted, reason, self.state, self.status()

    def status(self) -> dict[str, Any]:
        """The explorer's state and counters, JSON-ready (diag and the explore reply)."""
        goal = self.explorer.goal
        return {
            "state": self.state,
            "goal": None if goal is None else [round(float(goal[0]), 3), round(float(goal[1]), 3)],
            "finished": bool(self.explorer.finished),
            **self.counters,
            **self.explorer.stats.as_dict(),
            "thread_cpu_s": round(self.thread_cpu_s, 3),
            "scan_age_s": round(self.scan_age_s, 3),
            "scan_age_max_s": round(self.scan_age_max_s, 3),
        }

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def _send(self, cmd: TeleopCommand) -> None:
        self.daemon.take_command(cmd)

    def _neutral(self) -> None:
        """One stop command now (throttle 0, enable 0): the car does not coast on the last."""
        if self._last_cmd is not None:
            self._last_cmd = None
            self._send(TeleopCommand(seq=self._next_seq(), brake_light=True, client=CLIENT))

    def _pause(self, counter: str, why: str) -> None:
        if self.mode == "run":
            self.counters[counter] += 1
            self.mode = "paused"
            self._start_pending = False
            self._last_cmd = None
            self._try_sync()
            log.warning("%s: the explorer pauses", why)

    def _try_sync(self) -> None:
        if self._lock.acquire(blocking=False):
            try:
                self._sync()
            finally:
                self._lock.release()

    def _sync(self) -> None:
        """The explorer follows ``mode`` (called holding the lock)."""
        ex = self.explorer
        if self.mode == "paused" and ex.active:
            ex.pause()
        elif self.mode == "stopped" and ex.state != "stopped":
            ex.stop()
        elif self.mode == "run" and self._start_pending:
            if ex.state == "paused":
                ex.resume()
            else:
                ex.start()
                ex.start_pose = None  # "back to the start": the next scan's, where it began
            self._start_pending = False

    # ------------------------------------------------------------------ hooks
    def _take_command(self, cmd: TeleopCommand) -> bool:
        if cmd.client != CLIENT:
            self._pause("human_overrides", "a client's command (a human always wins)")
        return bool(self._take(cmd))

    def _on_pose(self, t_s: float, pose_map: tuple[float, float, float]) -> None:
        self.pose = pose_map
        self.pose_t_s = t_s
        self._pose_mono = time.monotonic()
        # the speed from the odometry frame: the map-frame pose jumps when SLAM re-anchors it
        gateway = getattr(self.daemon, "gateway", None)
        odom = gateway.latest_pose() if gateway is not None else None
        if odom is not None:
            self.speed.update(odom.t_s, odom.x_m, odom.y_m, odom.yaw_rad)
        else:
            self.speed.update(t_s, *pose_map)

    def _on_scan_update(self, scan: LaserScan, upd: Any, now_s: float) -> None:
        if self.mode != "run":  # idle, paused, stopped: nothing to plan, nothing to keep
            return
        pose = tuple(float(v) for v in upd.pose)
        hit = scan.status == BinStatus.HIT
        pts = scan_points_base(scan.ranges_m, scan.angles_rad(), hit, scan.mount)
        grid, self.grid = self.grid, None
        age = max(0.0, now_s - float(scan.t_s))
        self.scan_age_s = age
        self.scan_age_max_s = max(self.scan_age_max_s, age)
        job: _Job = (now_s, (pose[0], pose[1], pose[2]), pts, grid)
        if self._executor is None:
            with self._lock:
                self.explorer.on_scan(*job)
            return
        with self._slot_lock:
            if self._next is not None:
                self.counters["scans_skipped"] += 1
                if grid is None:  # the newer update carries the older one's map on
                    job = (*job[:3], self._next[3])
            self._next = job
            if self._busy:
                return
            self._busy = True
        self._executor.submit(self._work)

    def _work(self) -> None:
        """On the explorer's thread: the waiting updates, newest only, until none is left."""
        while True:
            with self._slot_lock:
                job, self._next = self._next, None
                if job is None:
                    self._busy = False
                    return
            c0 = time.thread_time()
            try:
                with self._lock:
                    self.explorer.on_scan(*job)
            except Exception:
                self.counters["update_errors"] += 1
                log.exception("explore: the update failed")
            self.thread_cpu_s += time.thread_time() - c0

    # ------------------------------------------------------------------ loops
    def _map(self) -> GridFromOccupancy | None:
        slam = self.daemon.slam
        if getattr(slam, "filter", None) is None:
            return None
        with slam._lock:
            g = slam.filter.best_map()
            occ = g.to_occupancy_int8()
        return GridFromOccupancy(
            occ, (float(g.origin_xy_m[0]), float(g.origin_xy_m[1])), float(g.resolution_m)
        )

    async def map_loop(self) -> None:
        """The best particle's map for the explorer, every ``MAP_PERIOD_S`` while it explores
        or returns (not while idle, paused, stopped or finished)."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(MAP_PERIOD_S)
            if self.mode != "run" or not (self.explorer.active or self._start_pending):
                continue
            try:
                self.grid = await loop.run_in_executor(self.daemon.slam.executor, self._map)
            except Exception:
                log.exception("explore: map export failed")

    def tick(self, now_s: float) -> TeleopCommand | None:
        """One command period: the explorer's command for now (None when idle)."""
        ctl = self.daemon.teleop
        if ctl.estop_latched:
            self._pause("estop_pauses", "e-stop latched")
        elif ctl.rearm_required:
            self._pause("rearm_pauses", "re-arm required (STM32 restart or its deadman)")
        if self.mode != "run":
            if self._lock.acquire(blocking=False):
                try:
                    self._sync()
                finally:
                    self._lock.release()
            return None
        if not self._lock.acquire(blocking=False):  # a plan is running on the thread
            return self._while_busy(now_s)
        try:
            self._sync()
            self.explorer.safety.degraded = bool(self.daemon.degraded_reasons)
            if not self.explorer.active or self.pose is None:
                return None
            if self.explorer.pose is not None:  # the returns moved into the car's frame now
                self.explorer.safety.set_motion(between_pose(self.pose, self.explorer.pose))
            cmd = self.explorer.command(now_s, self.pose, self.speed.speed())
        finally:
            self._lock.release()
        throttle = round(cmd.throttle_pct)
        if self._pose_mono is not None and time.monotonic() - self._pose_mono > POSE_STALE_S:
            self.counters["stale_pose_holds"] += 1
            throttle = 0
        out = TeleopCommand(
            seq=self._next_seq(),
            throttle_pct=throttle,
            steering_pct=round(cmd.steering_pct),
            enable=cmd.enable,
            brake_light=throttle == 0,
            client=CLIENT,
        )
        self._send(out)
        self.counters["commands"] += 1
        self._last_cmd = (now_s, out)
        return out

    def _while_busy(self, now_s: float) -> TeleopCommand | None:
        last = self._last_cmd
        if last is None:
            return None
        t_s, prev = last
        if now_s - t_s <= HOLD_LAST_S:
            self.counters["ticks_repeated"] += 1
            out = TeleopCommand(
                seq=self._next_seq(),
                throttle_pct=prev.throttle_pct,
                steering_pct=prev.steering_pct,
                enable=prev.enable,
                brake_light=prev.brake_light,
                client=CLIENT,
            )
        else:
            self.counters["ticks_held"] += 1
            out = TeleopCommand(
                seq=self._next_seq(),
                steering_pct=prev.steering_pct,
                enable=prev.enable,
                brake_light=True,
                client=CLIENT,
            )
        self._send(out)
        self.counters["commands"] += 1
        return out

    async def command_loop(self) -> None:
        """:meth:`tick` every ``command_period_s`` on a fixed monotonic grid (a late wake-up
        does not delay the next tick; one a whole period behind restarts the grid), with the
        daemon's clock as the command's time (until cancelled)."""
        period = self.cfg.command_period_s
        due = time.monotonic()
        while True:
            try:
                self.tick(self.daemon.now())
            except Exception:
                log.exception("explore: command failed; pausing")
                self._pause("update_errors", "explore: command failed")
            due += period
            now = time.monotonic()
            if due < now - period:
                due = now
            await asyncio.sleep(max(0.0, due - now))

    def close(self) -> None:
        """Detach from the daemon and end the explorer's thread (the daemon's cleanup)."""
        if self.closed:
            return
        self.closed = True
        self.mode = "stopped"
        with self._slot_lock:
            self._next = None
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        for hooks, fn in (
            (self.daemon.on_pose, self._on_pose),
            (self.daemon.on_scan_update, self._on_scan_update),
        ):
            if fn in hooks:
                hooks.remove(fn)
        self.daemon.tx.take_command = self._take
