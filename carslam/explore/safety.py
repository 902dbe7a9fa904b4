"""The reactive safety layer beneath the planner: whatever the map says, never drive into a return.

On every scan the layer keeps the lidar's returns in the car's frame (:meth:`SafetyLayer.on_scan`).
For each command (:meth:`SafetyLayer.limit`) it sweeps the car's capsule (its axis from
``-body_rear`` to ``body_front``, radius ``half_width + lateral_margin``) along the commanded
arc (curvature ``k``, the gear's direction) in 5 cm steps; the arc length driven before the
capsule first touches a return is the free distance ``d`` (a return beside the car that does
not come closer does not count).  Returns the map does not explain (no occupied cell within
``EXPLAINED_M``: a person, a box moved in) may move towards the car: for them the capsule is
``dynamic_margin_m`` wider and the free distance ``dynamic_margin_m`` shorter.  The
speed allowed is the largest ``v`` whose stopping distance ``v reaction_s + v^2 / (2 decel)``
fits into ``d - stop_margin``; nothing fits: stop.  Inputs that are too old stop the car too:
no scan for ``scan_timeout_s`` (lidar or receive path stalled), no SLAM pose for
``pose_timeout_s`` (SLAM lost, a queue backlog), or the daemon DEGRADED.  A return farther
than the end of the path segment being driven (where the follower stops anyway) plus 5 cm
does not slow the car: a goal in front of a wall is reached.  The layer only ever
lowers the speed, keeps its sign and the steering; it never starts the car.

The returns are in the car's frame *at the scan*.  A caller whose scans arrive late (the
daemon: SLAM's processing time, the explorer's thread) tells the layer where that frame is now
(:meth:`SafetyLayer.set_motion`: the scan's pose in the car's current frame, from odometry), and
the returns are moved into the current frame before every check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.explore.config import ExploreConfig

FloatArray = npt.NDArray[np.float64]
HORIZON_MARGIN_M = 0.05
SWEEP_STEP_M = 0.05


@dataclass(frozen=True)
class SafetyVerdict:
    speed_m_s: float  #: the allowed signed speed (same sign as asked, |v| <= asked)
    free_m: float  #: free distance along the corridor (inf: nothing seen)
    reason: str  #: "clear", "slow", "stop", "stale_scan", "stale_pose", "degraded"


def stopping_distance_m(cfg: ExploreConfig, v_m_s: float) -> float:
    v = abs(v_m_s)
    return v * cfg.reaction_s + v * v / (2.0 * cfg.decel_m_s2)


def max_speed_for(cfg: ExploreConfig, free_m: float) -> float:
    """Largest speed whose stopping distance fits into ``free_m - stop_margin``."""
    room = free_m - cfg.stop_margin_m
    if room <= 0.0:
        return 0.0
    a, t = cfg.decel_m_s2, cfg.reaction_s
    # v^2 / (2a) + v t - room = 0
    return -a * t + math.sqrt((a * t) ** 2 + 2.0 * a * room)


def corridor_free_m(
    points: FloatArray,
    curvature_1_m: float,
    gear: float,
    half_width_m: float,
    front_m: float,
    rear_m: float,
    reach_m: float = 2.0,
) -> float:
    """Arc length the car's capsule can drive on the arc before it comes within
    ``half_width_m`` (the body's plus the margin) of a point, up to ``reach_m`` (inf: free).

    The capsule is the body's axis from ``-rear_m`` to ``front_m`` with that radius, moved in
    5 cm steps along the arc of ``curvature_1_m`` forward (``gear`` +1) or in reverse (-1).
    A point that is already inside the margin and does not come closer (a wall beside the
    car) does not count.
    """
    if points.size == 0:
        return math.inf
    n_steps = max(1, math.ceil(reach_m / SWEEP_STEP_M))
    s = np.arange(1, n_steps + 1) * SWEEP_STEP_M
    ds = gear * s
    k = curvature_1_m
    if abs(k) < 1e-6:
        px, py, pyaw = ds, np.zeros_like(ds), np.zeros_like(ds)
    else:
        pyaw = ds * k
        px = np.sin(pyaw) / k
        py = (1.0 - np.cos(pyaw)) / k
    px = np.concatenate([[0.0], px])
    py = np.concatenate([[0.0], py])
    pyaw = np.concatenate([[0.0], pyaw])
    # distance of every point to the axis segment of every pose: (poses, points)
    c, sn = np.cos(pyaw)[:, None], np.sin(pyaw)[:, None]
    dx = points[None, :, 0] - px[:, None]
    dy = points[None, :, 1] - py[:, None]
    along = np.clip(c * dx + sn * dy, -rear_m, front_m)
    d = np.hypot(dx - along * c, dy - along * sn)
    d0 = d[0]
    hit = (d[1:] < half_width_m) & (d[1:] < d0[None, :] - 0.005)
    rows = np.flatnonzero(hit.any(axis=1))
    if rows.size == 0:
        return math.inf
    return float(s[rows[0]] - SWEEP_STEP_M)


class SafetyLayer:
    """See the module docstring."""

    def __init__(self, cfg: ExploreConfig) -> None:
        self.cfg = cfg
        self.points = np.zeros((0, 2))
        self.dynamic = np.zeros(0, dtype=bool)
        self.scan_t_s: float | None = None
        self.pose_t_s: float | None = None
        self.degraded = False
        self.stops = 0  #: commands the layer set to 0 (not counting stale input)
        self.slowdowns = 0
        #: the scan's frame in the car's current frame (None: the car is where it scanned)
        self.motion: tuple[float, float, float] | None = None

    def on_scan(
        self, t_s: float, points_base: FloatArray, unexplained: npt.NDArray[np.bool_] | None = None
    ) -> None:
        """A scan's returns as (n, 2) points in the car's (rear-axle) frame.

        ``unexplained``: returns the map does not explain (no wall near them): they may be
        people and may move towards the car, so they get ``dynamic_margin_m`` more room.
        """
        self.points = np.asarray(points_base, dtype=np.float64).reshape(-1, 2)
        if unexplained is None:
            unexplained = np.ones(self.points.shape[0], dtype=bool)
        self.dynamic = np.asarray(unexplained, dtype=bool)
        self.scan_t_s = t_s
        self.motion = None

    def set_motion(self, scan_in_car: tuple[float, float, float] | None) -> None:
        """Where the last scan's frame is now: its pose (x_m, y_m, yaw_rad) in the car's
        current frame (``between(pose_now, pose_at_scan)``); None: where it was."""
        self.motion = scan_in_car

    def current_points(self) -> FloatArray:
        """The last scan's returns in the car's current frame (see :meth:`set_motion`)."""
        if self.motion is None or self.points.size == 0:
            return self.points
        x, y, yaw = self.motion
        c, s = math.cos(yaw), math.sin(yaw)
        p = self.points
        return np.column_stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]])

    def on_pose(self, t_s: float) -> None:
        self.pose_t_s = t_s

    def limit(
        self, now_s: float, speed_m_s: float, curvature_1_m: float, horizon_m: float = math.inf
    ) -> SafetyVerdict:
        """The speed allowed now; ``horizon_m``: the car stops by itself after this distance
        (the end of its path segment), so a return beyond it plus ``HORIZON_MARGIN_M`` is no
        reason to brake."""
        cfg = self.cfg
        if self.degraded:
            return SafetyVerdict(0.0, 0.0, "degraded")
        if self.scan_t_s is None or now_s - self.scan_t_s > cfg.scan_timeout_s:
            return SafetyVerdict(0.0, 0.0, "stale_scan")
        if self.pose_t_s is None or now_s - self.pose_t_s > cfg.pose_timeout_s:
            return SafetyVerdict(0.0, 0.0, "stale_pose")
        if speed_m_s == 0.0:
            return SafetyVerdict(0.0, math.inf, "clear")
        gear = 1.0 if speed_m_s > 0 else -1.0
        reach = stopping_distance_m(cfg, speed_m_s) + cfg.stop_margin_m + SWEEP_STEP_M
        reach = min(reach, horizon_m + HORIZON_MARGIN_M)
        body = (cfg.body_front_m, cfg.body_rear_m)
        points = self.current_points()
        static = points[~self.dynamic]
        moving = points[self.dynamic]
        w = cfg.body_half_width_m + cfg.lateral_margin_m
        free = corridor_free_m(static, curvature_1_m, gear, w, *body, reach_m=reach)
        if moving.size:
            dm = cfg.dynamic_margin_m
            free_dyn = corridor_free_m(
                moving, curvature_1_m, gear, w + dm, *body, reach_m=reach + dm
            )
            free = min(free, max(0.0, free_dyn - dm))
        if free > horizon_m:
            return SafetyVerdict(speed_m_s, free, "clear")
        vmax = max_speed_for(cfg, free)
        if vmax <= 0.02:
            self.stops += 1
            return SafetyVerdict(0.0, free, "stop")
        if vmax < abs(speed_m_s):
            self.slowdowns += 1
            return SafetyVerdict(gear * vmax, free, "slow")
        return SafetyVerdict(speed_m_s, free, "clear")


def scan_points_base(
    ranges_m: FloatArray,
    angles_rad: FloatArray,
    hit: npt.NDArray[np.bool_],
    mount: tuple[float, float, float],
) -> FloatArray:
    """(n, 2) returns in the car's frame from a scan in the laser's frame."""
    r, a = ranges_m[hit], angles_rad[hit] + mount[2]
    return np.column_stack([mount[0] + r * np.cos(a), mount[1] + r * np.sin(a)])
