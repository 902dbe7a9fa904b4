"""The explorer in the daemon: :class:`ExploreDriver` drives through the human's command path.

It attaches to the daemon's hooks (``on_pose``: the pose stream; ``on_scan_update``: every
SLAM update) and, while exploring, makes a :class:`carslam.teleop.TeleopCommand` every
``[explore] command_period_s`` (50 Hz) from :class:`carslam.explore.explorer.Explorer` and
gives it to :meth:`Daemon.take_command` -- the very path of a client's teleop command: the
controller's clamping, deadman, e-stop latch and re-arm rules apply unchanged, and the
firmware's 200 ms deadman is beneath it.  The map comes from the SLAM thread (the best
particle's grid, every ``MAP_PERIOD_S``, on the worker's executor under its lock).

Precedence: a human always wins.  Any command that reaches the daemon from another client
pauses the explorer (it stays paused until started again); an e-stop latched in the
controller, or a re-arm required (STM32 restart, firmware deadman), pauses it too; DEGRADED
(SLAM lost, backlog, bus) makes the safety layer stop the car.  ``start`` / ``pause`` /
``stop`` (:meth:`ExploreDriver.control`) are what the ``explore`` request will call.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import numpy as np

from carslam.explore.config import ExploreConfig
from carslam.explore.explorer import Explorer
from carslam.explore.follower import SpeedEstimator
from carslam.explore.safety import scan_points_base
from carslam.sensor.types import BinStatus, LaserScan
from carslam.teleop import TeleopCommand

log = logging.getLogger(__name__)

CLIENT = "explore"  #: the ``client`` of the explorer's commands
MAP_PERIOD_S = 0.5
ACTIONS = ("start", "pause", "stop")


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
    """See the module docstring."""

    def __init__(self, daemon: Any, config: ExploreConfig | None = None) -> None:
        self.daemon = daemon
        self.cfg = config or ExploreConfig()
        self.explorer = Explorer(self.cfg)
        self.speed = SpeedEstimator()
        self.pose: tuple[float, float, float] | None = None
        self.pose_t_s: float | None = None
        self.grid: Any = None
        self.seq = 0
        self.human_overrides = 0
        self.sent = 0
        self._grid_pending = False
        daemon.on_pose.append(self._on_pose)
        daemon.on_scan_update.append(self._on_scan_update)
        # every command that reaches the controller passes here: a human's pauses the explorer
        self._take = daemon.tx.take_command
        daemon.tx.take_command = self._take_command

    # ------------------------------------------------------------------ control
    def control(self, action: str) -> str:
        """``start`` / ``pause`` / ``stop``; returns the explorer's state."""
        if action not in ACTIONS:
            raise ValueError(f"explore action must be one of {', '.join(ACTIONS)}, got {action!r}")
        if action == "start":
            if not self.cfg.enabled:
                log.warning("explore refused: [explore] enabled = false")
                return self.explorer.state
            if self.explorer.state == "paused":
                self.explorer.resume()
            else:
                self.explorer.start()
        elif action == "pause":
            self.explorer.pause()
        else:
            self.explorer.stop()
        log.info("explore %s -> %s", action, self.explorer.state)
        return self.explorer.state

    def status(self) -> dict[str, Any]:
        return {
            "state": self.explorer.state,
            "goal": self.explorer.goal,
            "human_overrides": self.human_overrides,
            "commands": self.sent,
            **self.explorer.stats.as_dict(),
        }

    # ------------------------------------------------------------------ hooks
    def _take_command(self, cmd: TeleopCommand) -> bool:
        if cmd.client != CLIENT and self.explorer.active:
            self.human_overrides += 1
            self.explorer.pause()
            log.warning("a client's command: the explorer pauses (a human always wins)")
        return bool(self._take(cmd))

    def _on_pose(self, t_s: float, pose_map: tuple[float, float, float]) -> None:
        self.pose = pose_map
        self.pose_t_s = t_s
        self.speed.update(t_s, *pose_map)

    def _on_scan_update(self, scan: LaserScan, upd: Any, now_s: float) -> None:
        pose = tuple(float(v) for v in upd.pose)
        hit = scan.status == BinStatus.HIT
        pts = scan_points_base(scan.ranges_m, scan.angles_rad(), hit, scan.mount)
        grid, self.grid = self.grid, None
        self.explorer.on_scan(now_s, (pose[0], pose[1], pose[2]), pts, grid)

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
        """The best particle's map for the explorer, every ``MAP_PERIOD_S`` while active."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(MAP_PERIOD_S)
            if not self.explorer.active:
                continue
            try:
                self.grid = await loop.run_in_executor(self.daemon.slam.executor, self._map)
            except Exception:
                log.exception("explore: map export failed")

    def tick(self, now_s: float) -> TeleopCommand | None:
        """One command period: the explorer's command for now (None when idle)."""
        ctl = self.daemon.teleop
        if self.explorer.active and (ctl.estop_latched or ctl.rearm_required):
            self.explorer.pause()
            log.warning("e-stop or re-arm: the explorer pauses")
        self.explorer.safety.degraded = bool(self.daemon.degraded_reasons)
        if not self.explorer.active or self.pose is None:
            return None
        cmd = self.explorer.command(now_s, self.pose, self.speed.speed())
        self.seq += 1
        out = TeleopCommand(
            seq=self.seq,
            throttle_pct=round(cmd.throttle_pct),
            steering_pct=round(cmd.steering_pct),
            enable=cmd.enable,
            brake_light=cmd.throttle_pct == 0,
            client=CLIENT,
        )
        self.daemon.take_command(out)
        self.sent += 1
        return out

    async def command_loop(self) -> None:
        """:meth:`tick` every ``command_period_s`` on the daemon's clock (until cancelled)."""
        period = self.cfg.command_period_s
        while True:
            start = self.daemon.now()
            try:
                self.tick(start)
            except Exception:
                log.exception("explore: command failed; pausing")
                self.explorer.pause()
            await asyncio.sleep(max(0.0, period - (self.daemon.now() - start)))
