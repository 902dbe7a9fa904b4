"""Exploration in the simulator, offline: SLAM and the explorer in the loop, in simulated time.

:func:`explore_offline` runs :func:`carslam.sim.runner.run_offline` with an
:class:`ExplorerDrive` as the host.  Every frame the fake STM32 sends goes through the daemon's
receive path (:class:`carslam.odometry.gateway.Gateway`); every (scan, odometry) pair through
:class:`carslam.mapping.filter.SlamFilter`; every ``map_every_scans``-th update gives the
explorer the best particle's map.  Each 20 ms host tick asks the explorer for its command with
the SLAM pose of the last scan carried forward by odometry: the explorer never sees the
simulator's truth.  SLAM runs in zero simulated time (offline), so the run is as fast as the
machine; the explorer's own CPU is measured (thread time) and reported per simulated second.

Coverage (against the world's truth, :class:`TruthCoverage`): the reachable free area is every
cell of the world whose centre keeps ``REACH_MARGIN_M`` from every wall and that is connected
to the start through such cells; a cell is covered when the SLAM map, placed in the world by the
start pose, holds it as known free.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from carslam.config import build, section_class
from carslam.explore import kernels
from carslam.explore.config import ExploreConfig
from carslam.explore.explorer import Explorer
from carslam.explore.follower import SpeedEstimator
from carslam.explore.safety import scan_points_base
from carslam.mapping.config import CAR_MOTION_NOISE
from carslam.odometry.gateway import Gateway
from carslam.sensor.types import BinStatus, LaserScan, OdometryPose
from carslam.sim.drives import STANDBY_S, DriveCommand
from carslam.sim.model import CarModel
from carslam.sim.world import World
from carslam.transform import between, compose

FloatArray = npt.NDArray[np.float64]
REACH_MARGIN_M = 0.12  #: truth cells closer to a wall are not counted (the map's edge cells)
TRUTH_RES_M = 0.05
START_EXPLORING_S = 2.0  #: stand enabled until then (the gyro bias is learnt at standstill)
COVERAGE_EVERY_S = 1.0
FINISH_HOLD_S = 1.0


class TruthCoverage:
    """The world's reachable free area and the fraction of it a map holds as free."""

    def __init__(self, world: World, margin_m: float = REACH_MARGIN_M) -> None:
        w, h = world.dimensions_m
        xs_min = min(0.0, float(world.walls[:, [0, 2]].min()))
        ys_min = min(0.0, float(world.walls[:, [1, 3]].min()))
        xs_max = max(w, float(world.walls[:, [0, 2]].max()))
        ys_max = max(h, float(world.walls[:, [1, 3]].max()))
        self.origin = (xs_min, ys_min)
        cols = math.ceil((xs_max - xs_min) / TRUTH_RES_M)
        rows = math.ceil((ys_max - ys_min) / TRUTH_RES_M)
        cx = xs_min + (np.arange(cols) + 0.5) * TRUTH_RES_M
        cy = ys_min + (np.arange(rows) + 0.5) * TRUTH_RES_M
        gx, gy = np.meshgrid(cx, cy)
        p = np.column_stack([gx.ravel(), gy.ravel()])
        dist = np.full(p.shape[0], np.inf)
        for x1, y1, x2, y2 in world.walls.tolist():
            a = np.array([x1, y1])
            ab = np.array([x2 - x1, y2 - y1])
            s = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-18), 0.0, 1.0)
            d = np.hypot(*(a + s[:, None] * ab - p).T)
            np.minimum(dist, d, out=dist)
        passable = np.ascontiguousarray((dist > margin_m).reshape(rows, cols))
        sx, sy, _ = world.start_pose
        r0 = int((sy - ys_min) / TRUTH_RES_M)
        c0 = int((sx - xs_min) / TRUTH_RES_M)
        geo = np.empty((rows, cols))
        kernels.geodesic(passable, r0, c0, 1000, geo)
        self.reachable = np.isfinite(geo)
        rr, cc = np.nonzero(self.reachable)
        self.points = np.column_stack([cx[cc], cy[rr]])
        self.area_m2 = float(self.reachable.sum()) * TRUTH_RES_M**2
        self.start_pose = world.start_pose

    def coverage(self, grid: Any) -> float:
        """Fraction of the reachable free cells that ``grid`` (map frame) holds as free."""
        if self.points.shape[0] == 0:
            return 0.0
        sx, sy, syaw = self.start_pose
        c, s = math.cos(syaw), math.sin(syaw)
        dx, dy = self.points[:, 0] - sx, self.points[:, 1] - sy
        mx, my = c * dx + s * dy, -s * dx + c * dy  # world -> map frame (map = start pose)
        res = grid.resolution_m
        col = np.floor((mx - grid.origin_xy_m[0]) / res).astype(np.int64)
        row = np.floor((my - grid.origin_xy_m[1]) / res).astype(np.int64)
        prob = grid.probability
        ok = (row >= 0) & (row < prob.shape[0]) & (col >= 0) & (col < prob.shape[1])
        v = np.full(self.points.shape[0], np.nan)
        v[ok] = prob[row[ok], col[ok]]
        with np.errstate(invalid="ignore"):
            free = np.isfinite(v) & (v <= grid.occupied_threshold)
        return float(free.mean())


def map_to_world(start_pose: tuple[float, float, float], poses: FloatArray) -> FloatArray:
    return compose(np.asarray(start_pose, dtype=np.float64), np.asarray(poses).reshape(-1, 3))


def ghost_cells(world: World, grid: Any, obstacles: Any, wall_margin_m: float = 0.15) -> int:
    """Cells the final map holds as occupied only because a moving obstacle was there.

    An occupied cell of ``grid`` (placed in the world by the start pose) counts when it is
    farther than ``wall_margin_m`` from every wall, within an obstacle's outline (plus 5 cm)
    at some recorded position, and not at any obstacle's final position (it is still there).
    """
    prob = grid.probability
    with np.errstate(invalid="ignore"):
        rows, cols = np.nonzero(np.isfinite(prob) & (prob > grid.occupied_threshold))
    if rows.size == 0:
        return 0
    res = grid.resolution_m
    mx = grid.origin_xy_m[0] + (cols + 0.5) * res
    my = grid.origin_xy_m[1] + (rows + 0.5) * res
    w = map_to_world(world.start_pose, np.column_stack([mx, my, np.zeros_like(mx)]))
    px, py = w[:, 0], w[:, 1]
    dist = np.full(px.size, np.inf)
    for x1, y1, x2, y2 in world.walls.tolist():
        ab = np.array([x2 - x1, y2 - y1])
        s = np.clip(((px - x1) * ab[0] + (py - y1) * ab[1]) / max(float(ab @ ab), 1e-18), 0, 1)
        np.minimum(dist, np.hypot(x1 + s * ab[0] - px, y1 + s * ab[1] - py), out=dist)
    cand = dist > wall_margin_m
    hist = np.array([(i, x, y) for _, i, x, y in obstacles.history]).reshape(-1, 3)
    touched = np.zeros(px.size, dtype=bool)
    final = np.zeros(px.size, dtype=bool)
    for i, o in enumerate(obstacles.obstacles):
        track = hist[hist[:, 0] == i, 1:3]
        reach = o.reach_m + 0.05
        for x, y in track[:: max(1, len(track) // 2000)]:
            touched |= np.hypot(px - x, py - y) <= reach
        fx, fy = obstacles.positions[i]
        final |= np.hypot(px - fx, py - fy) <= reach + 0.15
    return int(np.sum(cand & touched & ~final))


@dataclass
class ExploreRun:
    """What :func:`explore_offline` measured."""

    world: str
    duration_s: float
    wall_s: float
    coverage: float
    coverage_series: list[tuple[float, float]]
    time_to_95_s: float | None
    path_length_m: float
    collisions: int
    deadman_trips: int
    finished: bool
    explore_cpu_s: float
    slam_cpu_s: float
    explorer: dict[str, Any]
    pose_error_m: float  #: mean SLAM position error against truth over the run
    final_pose_error_m: float
    ghost_cells: int = 0
    obstacle_truth: list[tuple[float, int, float, float]] = field(default_factory=list)
    grid: Any = None
    truth_xy: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    slam_xy: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    slam_map_xy: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  #: map frame
    error_series: list[tuple[float, float]] = field(default_factory=list)  #: (t_s, error_m)

    @property
    def explore_cpu_cores(self) -> float:
        return self.explore_cpu_s / self.duration_s if self.duration_s > 0 else 0.0

    def explore_json(self) -> dict[str, Any]:
        """The contract's explore.json keys, exactly."""
        return {
            "coverage": round(self.coverage, 4),
            "collisions": int(self.collisions),
            "deadman_trips": int(self.deadman_trips),
            "time_to_95_s": None if self.time_to_95_s is None else round(self.time_to_95_s, 2),
            "path_length_m": round(self.path_length_m, 2),
            "finished": bool(self.finished),
            "explore_cpu_cores": round(self.explore_cpu_cores, 4),
        }


class ExplorerDrive:
    """The simulated host driven by the explorer on SLAM (a :class:`~carslam.sim.drives.Drive`).

    It also consumes the bus (``on_message``): the frames feed the gateway, the pairs SLAM, the
    SLAM updates the explorer.  ``command(t, pose)`` ignores the true pose it is given.
    """

    name = "explore"

    def __init__(
        self,
        world: World,
        explore_config: ExploreConfig | None = None,
        slam_config: Any = None,
        *,
        max_duration_s: float = 600.0,
        seed: int = 0,
        map_every_scans: int = 3,
    ) -> None:
        from carslam.mapping.filter import SlamFilter

        self.cfg = explore_config or ExploreConfig()
        self.max_duration_s = float(max_duration_s)
        if slam_config is None:
            slam_config = build(
                section_class("slam"), {"particles": 30, **CAR_MOTION_NOISE}, "slam"
            )
        can_cfg = build(section_class("can"), {}, "can")
        odo_cfg = build(section_class("odometry"), {}, "odometry")
        daemon = build(section_class("daemon"), {}, "daemon")
        self.gateway = Gateway(
            can_cfg,
            odo_cfg,
            scan_queue_size=int(daemon.scan_queue_size),
            odometry_timeout_s=float(daemon.odometry_timeout_s),
        )
        self.slam = SlamFilter(slam_config, seed=seed)
        self.explorer = Explorer(self.cfg)
        self.truth = TruthCoverage(world)
        self.world = world
        self.map_every_scans = map_every_scans
        self.scans = 0
        self.scan_pose: FloatArray | None = None
        self.scan_odom: FloatArray | None = None
        self.odom: OdometryPose | None = None
        self.slam_cpu_s = 0.0
        self.coverage_series: list[tuple[float, float]] = []
        self.last_coverage_t = -math.inf
        self.grid: Any = None
        self.finished_at: float | None = None
        self.slam_poses: list[tuple[float, float, float, float]] = []  #: t, x, y, yaw (map)
        self._started = False
        self.commands = 0
        self.speed = SpeedEstimator()

    # -- Drive protocol ------------------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        from carslam.sim.runner import ROUTE_TIMEOUT_FACTOR

        return self.max_duration_s / ROUTE_TIMEOUT_FACTOR

    def finished(self, t_s: float) -> bool:
        return self.finished_at is not None and t_s >= self.finished_at + FINISH_HOLD_S

    def command(self, t_s: float, pose: tuple[float, float, float]) -> DriveCommand:
        del pose  # the explorer drives on SLAM, not on the truth
        if t_s < STANDBY_S:
            return DriveCommand(0, 0, False)
        if t_s < START_EXPLORING_S or self.scan_pose is None or self.odom is None:
            return DriveCommand(0, 0, True)
        if not self._started:
            self.explorer.start()
            self._started = True
        assert self.scan_odom is not None
        est = compose(self.scan_pose, between(self.scan_odom, self.odom.as_array()))
        v = self.speed.speed()
        cmd = self.explorer.command(t_s, (float(est[0]), float(est[1]), float(est[2])), v)
        self.commands += 1
        if self.explorer.state == "finished" and self.finished_at is None:
            self.finished_at = t_s
        return DriveCommand(round(cmd.throttle_pct), round(cmd.steering_pct), cmd.enable)

    # -- bus -----------------------------------------------------------------------------------
    def on_message(self, msg: can.Message) -> None:
        now_s = max(self.gateway.newest_frame_s, float(msg.timestamp or 0.0))
        poses, pairs = self.gateway.feed(msg, now_s)
        for od in poses:
            self.speed.update(od.t_s, od.x_m, od.y_m, od.yaw_rad)
        if poses:
            self.odom = poses[-1]
        for scan, odom in pairs:
            self._on_pair(scan, odom)

    def _on_pair(self, scan: LaserScan, odom: OdometryPose) -> None:
        c0 = time.thread_time()
        upd = self.slam.process(scan, odom)
        self.slam_cpu_s += time.thread_time() - c0
        pose = np.asarray(upd.pose, dtype=np.float64)
        self.scan_pose = pose
        self.scan_odom = odom.as_array()
        self.slam_poses.append((scan.t_s, float(pose[0]), float(pose[1]), float(pose[2])))
        self.scans += 1
        hit = scan.status == BinStatus.HIT
        pts = scan_points_base(scan.ranges_m, scan.angles_rad(), hit, scan.mount)
        grid = None
        if self.scans % self.map_every_scans == 0 or self.grid is None:
            c1 = time.thread_time()
            grid = self.slam.best_map()
            self.slam_cpu_s += time.thread_time() - c1
            self.grid = grid
            if scan.t_s - self.last_coverage_t >= COVERAGE_EVERY_S:
                self.last_coverage_t = scan.t_s
                self.coverage_series.append((scan.t_s, self.truth.coverage(grid)))
        self.explorer.on_scan(scan.t_s, (float(pose[0]), float(pose[1]), float(pose[2])), pts, grid)


def explore_offline(
    world: World,
    *,
    model: CarModel | None = None,
    duration_s: float = 600.0,
    seed: int = 0,
    explore_config: ExploreConfig | None = None,
    slam_config: Any = None,
    out_dir: str | Path | None = None,
    progress: bool | None = False,
) -> ExploreRun:
    """Explore ``world`` from a standing start until finished or ``duration_s`` (simulated)."""
    from carslam.sim.runner import run_offline

    model = model or CarModel()
    drive = ExplorerDrive(world, explore_config, slam_config, max_duration_s=duration_s, seed=seed)
    wall0 = time.perf_counter()
    host: Any = drive  # a Drive by its protocol (name, duration_s, command, finished)
    res = run_offline(
        world, model, host, seed=seed, out_dir=out_dir, progress=progress,
        on_message=drive.on_message,
    )  # fmt: skip
    wall = time.perf_counter() - wall0
    grid = drive.slam.best_map()
    cov = drive.truth.coverage(grid)
    drive.coverage_series.append((res.duration_s, cov))
    t95 = next((t for t, c in drive.coverage_series if c >= 0.95), None)
    truth = res.truth
    d = np.diff(truth[:, 1:3], axis=0)
    path_len = float(np.hypot(d[:, 0], d[:, 1]).sum())
    # SLAM error against truth (the SLAM poses placed in the world by the start pose)
    sp = np.array(drive.slam_poses).reshape(-1, 4)
    err = final_err = float("nan")
    error_series: list[tuple[float, float]] = []
    slam_xy = np.zeros((0, 2))
    if len(sp) and len(truth):
        w = map_to_world(world.start_pose, sp[:, 1:4])
        slam_xy = w[:, :2]
        tx = np.interp(sp[:, 0], truth[:, 0], truth[:, 1])
        ty = np.interp(sp[:, 0], truth[:, 0], truth[:, 2])
        e = np.hypot(w[:, 0] - tx, w[:, 1] - ty)
        err, final_err = float(e.mean()), float(e[-1])
        step = max(1, len(e) // 50)
        error_series = [(float(t), float(v)) for t, v in zip(sp[::step, 0], e[::step])]
    ghosts = 0
    history: list[tuple[float, int, float, float]] = []
    obstacles = res.source.obstacles
    if obstacles is not None:
        history = obstacles.history
        ghosts = ghost_cells(world, grid, obstacles)
    return ExploreRun(
        world=world.name,
        duration_s=res.duration_s,
        wall_s=wall,
        coverage=cov,
        coverage_series=drive.coverage_series,
        time_to_95_s=t95,
        path_length_m=path_len,
        collisions=len(res.collisions),
        deadman_trips=int(res.emulator.get("deadman_trips", 0)),
        finished=drive.explorer.finished,
        explore_cpu_s=drive.explorer.stats.cpu_s,
        slam_cpu_s=drive.slam_cpu_s,
        explorer=drive.explorer.stats.as_dict(),
        pose_error_m=err,
        final_pose_error_m=final_err,
        ghost_cells=ghosts,
        obstacle_truth=history,
        grid=grid,
        truth_xy=truth[:, 1:3].copy(),
        slam_xy=slam_xy,
        slam_map_xy=sp[:, 1:3].copy(),
        error_series=error_series,
    )
