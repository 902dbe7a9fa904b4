"""The explorer: frontiers on the live map -> a goal -> a drivable path -> 50 Hz commands.

:class:`Explorer` knows no clock, bus or socket: the caller feeds it every SLAM update
(:meth:`Explorer.on_scan`: the map-frame pose, the scan's returns in the car's frame and, when
due, the best particle's map) and asks it for a command every 20 ms
(:meth:`Explorer.command`, with the pose propagated by odometry since the last scan).  The
offline simulator (:mod:`carslam.explore.sim`) and the daemon drive the same object.

States: ``idle`` -> (start) ``exploring`` -> (no reachable frontier left) ``returning`` (to
the start pose; skipped with ``return_to_start = false``) -> ``finished``; ``paused`` (holds,
keeps its goal) and ``stopped`` (drops it) from any state.

Choosing a goal (explore_lite's recipe, with the car's reachability): the grid distance from
the car through cells where its capsule fits (:func:`carslam.explore.kernels.geodesic`) is
computed once per re-plan; a cluster's goal is the reachable safe cell within
``goal_search_m`` of its central frontier cell that is nearest to that cell (the car stands
where it sees past the frontier).  Each frontier cluster scores ``gain_weight * length_m -
distance_weight * path_m``; the best is planned with
:class:`~carslam.explore.planner.HybridAStar`; a goal whose plan fails, that is not reached in
time, or that has been reached is blacklisted (``blacklist_radius_m``).  The
goal and the path are re-checked on every new map: the path is kept while it stays safe and
its goal stays a frontier, and replaced at least every ``replan_period_s``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.explore import kernels
from carslam.explore.config import ExploreConfig
from carslam.explore.costmap import Costmap, build_costmap, find_frontiers
from carslam.explore.follower import PurePursuit, steering_pct
from carslam.explore.planner import HybridAStar, Path
from carslam.explore.safety import SafetyLayer

FloatArray = npt.NDArray[np.float64]
STATES = ("idle", "exploring", "returning", "finished", "paused", "stopped")
EXPLAINED_M = 0.1  #: a return this close to an occupied map cell is a wall's
GOAL_TIMEOUT_S = 40.0  #: a goal not reached in this time is blacklisted
DRIVEN_SPACING_M = 0.05  #: driven poses are kept this far apart (they clear the costmap)
#: the newest driven poses kept (1 km of driving; the oldest matter least: the lidar has seen
#: those cells since), so a long run does not grow the memory without bound
MAX_DRIVEN = 20_000
RETURN_TOLERANCE_M = 0.6  #: the way back may end this far from the start if closer fails
RETURN_ATTEMPTS = 10  #: failed plans back (one per map update) before it stands where it is
PLAN_CANDIDATES = 4  #: goals tried per re-plan, best first
GOAL_TRIES_PER_FRONTIER = 5  #: frontier cells tried per cluster for a safe goal near them


@dataclass(frozen=True)
class ExploreCommand:
    """One command of the explorer (DRIVE_CMD-level)."""

    throttle_pct: float
    steering_pct: float
    enable: bool
    speed_m_s: float
    curvature_1_m: float
    reason: str


@dataclass
class ExploreStats:
    plans: int = 0
    plan_failures: int = 0
    goals_reached: int = 0
    blacklisted: int = 0
    safety_stops: int = 0
    stale_stops: int = 0
    replans_blocked: int = 0
    replans_off_path: int = 0
    cpu_s: float = 0.0  #: thread CPU spent in the explorer (map, frontiers, plans, commands)
    frontiers: int = 0
    expansions: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "extra"}
        d["cpu_s"] = round(self.cpu_s, 3)
        return d


class Explorer:
    """See the module docstring."""

    def __init__(self, cfg: ExploreConfig | None = None) -> None:
        self.cfg = cfg or ExploreConfig()
        kernels.warm_up()
        self.planner = HybridAStar(self.cfg)
        self.follower = PurePursuit(self.cfg)
        self.safety = SafetyLayer(self.cfg)
        self.state = "idle"
        self.stats = ExploreStats()
        self.start_pose: tuple[float, float, float] | None = None
        self.pose: tuple[float, float, float] | None = None
        self.goal: tuple[float, float] | None = None
        self.goal_since_s = 0.0
        self.last_plan_s = -math.inf
        self.blocked_since_s: float | None = None
        self.blacklist: list[tuple[float, float]] = []
        self.costmap: Costmap | None = None
        self._driven: list[tuple[float, float, float]] = []
        self._need_plan = True
        self.finished = False
        self.no_frontier = False  #: the last search found no reachable frontier
        self._return_failures = 0

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        if self.state in ("idle", "paused", "stopped", "finished"):
            if self.state != "paused":
                self.finished = False
                self.goal = None
                self.follower.set_path(None)
            self.state = "exploring"
            self._need_plan = True

    def pause(self) -> None:
        if self.state in ("exploring", "returning"):
            self._resume = self.state
            self.state = "paused"

    def resume(self) -> None:
        if self.state == "paused":
            self.state = getattr(self, "_resume", "exploring")
            self._need_plan = True

    def stop(self) -> None:
        self.state = "stopped"
        self.goal = None
        self.follower.set_path(None)

    @property
    def active(self) -> bool:
        return self.state in ("exploring", "returning")

    # ------------------------------------------------------------------ inputs
    def on_scan(
        self,
        t_s: float,
        pose: tuple[float, float, float],
        points_base: FloatArray,
        grid: Any | None = None,
    ) -> None:
        """A SLAM update: map-frame pose, returns in the car's frame, and (when due) the map.

        ``grid`` is an :class:`~carslam.mapping.grid.OccupancyGrid` (or anything with
        ``probability``, ``origin_xy_m``, ``resolution_m`` and ``occupied_threshold``).
        """
        c0 = time.thread_time()
        try:
            self.safety.on_scan(t_s, points_base, self._unexplained(pose, points_base))
            self.safety.on_pose(t_s)
            self.pose = pose
            if self.start_pose is None:
                self.start_pose = pose
            last = self._driven[-1] if self._driven else None
            if last is None or math.hypot(pose[0] - last[0], pose[1] - last[1]) > DRIVEN_SPACING_M:
                self._driven.append(pose)
                if len(self._driven) > MAX_DRIVEN:
                    del self._driven[: len(self._driven) - MAX_DRIVEN]
            if grid is not None:
                self.costmap = build_costmap(
                    grid.probability,
                    tuple(grid.origin_xy_m),
                    grid.resolution_m,
                    grid.occupied_threshold,
                    driven_poses=np.array(self._driven),
                    body=(self.cfg.body_rear_m, self.cfg.body_front_m, self.cfg.body_half_width_m),
                )
                if self.active:
                    self._update_plan(t_s)
        finally:
            self.stats.cpu_s += time.thread_time() - c0

    def _unexplained(
        self, pose: tuple[float, float, float], points_base: FloatArray
    ) -> npt.NDArray[np.bool_]:
        """Returns with no occupied map cell within ``EXPLAINED_M`` (all, without a map)."""
        pts = np.asarray(points_base, dtype=np.float64).reshape(-1, 2)
        if self.costmap is None or pts.size == 0:
            return np.ones(pts.shape[0], dtype=bool)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        xy = np.column_stack(
            [pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]]
        )
        return self.costmap.wall_distance_at(xy) > EXPLAINED_M

    def replace_driven(self, poses: FloatArray) -> None:
        """The driven poses after a loop closure moved the trajectory (map frame)."""
        self._driven = [
            (float(p[0]), float(p[1]), float(p[2])) for p in np.asarray(poses).reshape(-1, 3)
        ]

    # ------------------------------------------------------------------ planning
    def _required_cells(self, cm: Costmap) -> npt.NDArray[np.bool_]:
        return cm.clearance_m >= self.cfg.body_half_width_m + self.cfg.inflation_m

    def _is_blacklisted(self, x: float, y: float) -> bool:
        r = self.cfg.blacklist_radius_m
        return any(math.hypot(x - bx, y - by) <= r for bx, by in self.blacklist)

    def _ban(self, xy: tuple[float, float]) -> None:
        self.blacklist.append(xy)
        self.stats.blacklisted += 1

    def frontier_goals(
        self, cm: Costmap, pose: tuple[float, float, float]
    ) -> list[tuple[float, tuple[float, float], float]]:
        """Reachable frontier goals, best first: (score, goal_xy, path_estimate_m)."""
        cfg = self.cfg
        passable = np.ascontiguousarray(self._required_cells(cm))
        r0, c0 = cm.cell_of(pose[0], pose[1])
        if not cm.inside(r0, c0):
            return []
        # the car stands where it stands: let the search leave its cell and the capsule's
        k = max(1, math.ceil(0.15 / cm.resolution_m))
        passable[max(0, r0 - k) : r0 + k + 1, max(0, c0 - k) : c0 + k + 1] |= ~cm.occupied[
            max(0, r0 - k) : r0 + k + 1, max(0, c0 - k) : c0 + k + 1
        ]
        geo = np.empty(cm.shape)
        kernels.geodesic(passable, r0, c0, 256, geo)
        geo *= cm.resolution_m
        frontiers = find_frontiers(cm, cfg.frontier_min_size_m)
        self.stats.frontiers = len(frontiers)
        if not frontiers:
            return []
        k = max(1, round(cfg.goal_search_m / cm.resolution_m))
        offs = np.arange(-k, k + 1)
        d_r, d_c = np.meshgrid(offs, offs, indexing="ij")
        disk = (d_r**2 + d_c**2) <= k * k
        d_r, d_c = d_r[disk], d_c[disk]
        h, w = cm.shape
        out = []
        for f in frontiers:
            # frontier cells from the cluster's centre outwards; the first with a safe cell
            # near it gives the goal: that safe cell nearest to it (the car sees past it)
            cr, cc = f.cells.mean(axis=0)
            order = np.argsort(np.hypot(f.cells[:, 0] - cr, f.cells[:, 1] - cc))
            picks = order[:: max(1, len(order) // GOAL_TRIES_PER_FRONTIER)][
                :GOAL_TRIES_PER_FRONTIER
            ]
            goal = None
            for j0 in picks.tolist():
                r, c = (int(v) for v in f.cells[j0])
                rr, ccs = r + d_r, c + d_c
                ok = (rr >= 0) & (rr < h) & (ccs >= 0) & (ccs < w)
                rr, ccs = rr[ok], ccs[ok]
                g = geo[rr, ccs]
                fin = np.isfinite(g)
                if not fin.any():
                    continue
                near = np.hypot(rr - r, ccs - c) + 1e-3 * np.where(fin, g, 0.0) / cm.resolution_m
                near[~fin] = np.inf
                j = int(np.argmin(near))
                gxy = cm.center_of(int(rr[j]), int(ccs[j]))
                if self._is_blacklisted(*gxy):
                    continue
                goal = (gxy, float(g[j]))
                break
            if goal is None:
                continue
            gxy, gdist = goal
            score = cfg.gain_weight * f.size_m - cfg.distance_weight * gdist
            out.append((score, gxy, gdist))
        out.sort(key=lambda t: -t[0])
        return out

    def _plan_to(
        self, cm: Costmap, goal: tuple[float, float], tol: float | None = None
    ) -> Path | None:
        assert self.pose is not None
        self.stats.plans += 1
        path = self.planner.plan(cm, self.pose, goal, tolerance_m=tol)
        if path is None:
            self.stats.plan_failures += 1
        else:
            self.stats.expansions += path.expansions
        return path

    def _path_still_safe(self, cm: Costmap) -> bool:
        pts = self.follower.remaining_points()
        if len(pts) == 0:
            return False
        # the first metre with the inflation, the rest with the bare body (it will be re-planned)
        return self.planner.safe(cm, pts[:, :3], self.cfg.body_half_width_m + 0.01)

    def _goal_still_frontier(self, cm: Costmap) -> bool:
        if self.goal is None:
            return False
        r, c = cm.cell_of(*self.goal)
        k = max(1, round(self.cfg.goal_search_m / cm.resolution_m)) + 1
        win = cm.unknown[max(0, r - k) : r + k + 1, max(0, c - k) : c + k + 1]
        return bool(win.any())

    def _update_plan(self, t_s: float) -> None:
        cm = self.costmap
        if cm is None or self.pose is None:
            return
        following = self.follower.active
        if (
            self.state == "exploring"
            and self.goal is not None
            and t_s - self.goal_since_s > GOAL_TIMEOUT_S
        ):
            self._ban(self.goal)
            self.goal = None
            self.follower.set_path(None)
            following = False
        if following and not self._path_still_safe(cm):
            self._need_plan = True
        if self.state == "exploring" and following and not self._goal_still_frontier(cm):
            self._need_plan = True  # the frontier has been seen: move on
        due = t_s - self.last_plan_s >= self.cfg.replan_period_s
        if not (self._need_plan or not following or due):
            return
        self.last_plan_s = t_s
        self._need_plan = False
        if self.state == "returning":
            assert self.start_pose is not None
            path = self._plan_to(cm, self.start_pose[:2], tol=0.25)
            if path is None:  # near the start the map may be tight: accept a wider arrival
                path = self._plan_to(cm, self.start_pose[:2], tol=RETURN_TOLERANCE_M)
            if path is not None:
                self.follower.set_path(path)
                self.goal = self.start_pose[:2]
                self._return_failures = 0
            elif not following:
                self._return_failures += 1
                if self._return_failures >= RETURN_ATTEMPTS:
                    self.state = "finished"  # cannot get back: stand where it is
                    self.finished = True
            return
        goals = self.frontier_goals(cm, self.pose)
        if not goals:
            if following and self._path_still_safe(cm):
                return
            self.no_frontier = True
            self.goal = None
            self.follower.set_path(None)
            if self.cfg.return_to_start and self.start_pose is not None:
                self.state = "returning"
                self._need_plan = True
                self._update_plan(t_s)
            else:
                self.state = "finished"
                self.finished = True
            return
        self.no_frontier = False
        # hysteresis: keep the current goal while it stays a frontier and among the best
        if following and self.goal is not None and self._path_still_safe(cm):
            top = goals[0]
            for score, gxy, _ in goals:
                if math.hypot(gxy[0] - self.goal[0], gxy[1] - self.goal[1]) < 0.5:
                    if score >= top[0] - 1.0:
                        return
                    break
        for _, gxy, _ in goals[:PLAN_CANDIDATES]:
            path = self._plan_to(cm, gxy)
            if path is not None:
                if (
                    self.goal is None
                    or math.hypot(gxy[0] - self.goal[0], gxy[1] - self.goal[1]) > 0.3
                ):
                    self.goal_since_s = t_s
                self.goal = gxy
                self.follower.set_path(path)
                return
            self._ban(gxy)
        if not following:
            self.goal = None

    # ------------------------------------------------------------------ command
    def command(self, t_s: float, pose: tuple[float, float, float], v_m_s: float) -> ExploreCommand:
        """The command for now (call every ``command_period_s``)."""
        c0 = time.thread_time()
        try:
            return self._command(t_s, pose, v_m_s)
        finally:
            self.stats.cpu_s += time.thread_time() - c0

    def _command(
        self, t_s: float, pose: tuple[float, float, float], v_m_s: float
    ) -> ExploreCommand:
        cfg = self.cfg
        if not self.active:
            return ExploreCommand(0.0, 0.0, self.state == "paused", 0.0, 0.0, self.state)
        fc = self.follower.command(pose, v_m_s)
        if fc.status == "done":
            if self.follower.path is not None:
                self.follower.set_path(None)
                if self.state == "returning":
                    assert self.start_pose is not None
                    sx, sy = self.start_pose[:2]
                    if math.hypot(pose[0] - sx, pose[1] - sy) > RETURN_TOLERANCE_M:
                        self._need_plan = True  # not there yet: plan the rest of the way
                        return ExploreCommand(0.0, 0.0, True, 0.0, 0.0, "waiting_for_plan")
                    self.state = "finished"
                    self.finished = True
                    return ExploreCommand(0.0, 0.0, False, 0.0, 0.0, "finished")
                self.stats.goals_reached += 1
                if self.goal is not None:
                    self._ban(self.goal)  # seen from there: what is left needs another goal
                self.goal = None
                self._need_plan = True
            return ExploreCommand(0.0, 0.0, True, 0.0, 0.0, "waiting_for_plan")
        if fc.status == "off_path":
            self.stats.replans_off_path += 1
            self.follower.set_path(None)
            self._need_plan = True
            return ExploreCommand(0.0, 0.0, True, 0.0, 0.0, "off_path")
        verdict = self.safety.limit(t_s, fc.speed_m_s, fc.curvature_1_m, fc.segment_left_m)
        speed = verdict.speed_m_s
        if verdict.reason in ("stop", "stale_scan", "stale_pose", "degraded"):
            if verdict.reason == "stop":
                self.stats.safety_stops += 1
            else:
                self.stats.stale_stops += 1
            if verdict.reason == "stop" and self.blocked_since_s is None:
                self.blocked_since_s = t_s
            if (
                self.blocked_since_s is not None
                and t_s - self.blocked_since_s > cfg.blocked_replan_s
            ):
                self.stats.replans_blocked += 1
                self.blocked_since_s = None
                self.follower.set_path(None)
                self._need_plan = True
            speed = 0.0
        else:
            self.blocked_since_s = None
        throttle = cfg.speed_to_throttle_pct(speed) if speed != 0.0 else 0.0
        steer = steering_pct(cfg, fc.curvature_1_m)
        return ExploreCommand(throttle, steer, True, speed, fc.curvature_1_m, verdict.reason)
