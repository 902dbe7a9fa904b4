"""The reactive safety layer beneath the planner: whatever the map says, never drive into a return.

On every scan the layer keeps the lidar's returns in the car's frame (:meth:`SafetyLayer.on_scan`).
For each command (:meth:`SafetyLayer.limit`) it takes the corridor the car will sweep on its
commanded arc (curvature ``k``, the gear's direction): the points whose distance from that
arc is below ``half_width + lateral_margin``, measured from the bumper (``body_front`` ahead,
``body_rear`` behind) along the arc.  The nearest such point is the free distance ``d``.  The
speed allowed is the largest ``v`` whose stopping distance ``v reaction_s + v^2 / (2 decel)``
fits into ``d - stop_margin``; nothing fits: stop.  Inputs that are too old stop the car too:
no scan for ``scan_timeout_s`` (lidar or receive path stalled), no SLAM pose for
``pose_timeout_s`` (SLAM lost, a queue backlog), or the daemon DEGRADED.  The layer only ever
lowers the speed, keeps its sign and the steering; it never starts the car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.explore.config import ExploreConfig

FloatArray = npt.NDArray[np.float64]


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
) -> float:
    """Free arc length ahead of the bumper (``gear`` +1) or behind the tail (-1)."""
    if points.size == 0:
        return math.inf
    x = points[:, 0] * gear  # mirrored when reversing: the direction of travel is +x
    y = points[:, 1]
    # reversing on curvature k sweeps the same circle (centre (0, 1/k)) as driving forward on
    # k does in the mirrored frame, so k keeps its sign
    k = curvature_1_m
    bumper = front_m if gear > 0 else rear_m
    if abs(k) < 1e-6:
        inside = (np.abs(y) <= half_width_m) & (x > 0.0)
        s = x[inside] - bumper
    else:
        r = 1.0 / k
        # the body's corner ahead sweeps a wider circle than the axle: widen the corridor
        width = half_width_m + math.hypot(abs(r) + half_width_m, bumper) - abs(r) - half_width_m
        rho = np.hypot(x, y - r)
        lateral = np.abs(rho - abs(r))
        # polar angle around the centre, from the car, in the direction of travel
        theta = np.arctan2(x, (r - y) * math.copysign(1.0, r))
        inside = (lateral <= width) & (theta > 0.0)
        s = theta[inside] * abs(r) - bumper
    s = s[s > -0.02]  # beside the body (behind the bumper) is not in the way
    if s.size == 0:
        return math.inf
    return float(max(0.0, np.min(s)))


class SafetyLayer:
    """See the module docstring."""

    def __init__(self, cfg: ExploreConfig) -> None:
        self.cfg = cfg
        self.points = np.zeros((0, 2))
        self.scan_t_s: float | None = None
        self.pose_t_s: float | None = None
        self.degraded = False
        self.stops = 0  #: commands the layer set to 0 (not counting stale input)
        self.slowdowns = 0

    def on_scan(self, t_s: float, points_base: FloatArray) -> None:
        """A scan's returns as (n, 2) points in the car's (rear-axle) frame."""
        self.points = np.asarray(points_base, dtype=np.float64).reshape(-1, 2)
        self.scan_t_s = t_s

    def on_pose(self, t_s: float) -> None:
        self.pose_t_s = t_s

    def limit(self, now_s: float, speed_m_s: float, curvature_1_m: float) -> SafetyVerdict:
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
        free = corridor_free_m(
            self.points,
            curvature_1_m,
            gear,
            cfg.body_half_width_m + cfg.lateral_margin_m,
            cfg.body_front_m,
            cfg.body_rear_m,
        )
        vmax = max_speed_for(cfg, free)
        if vmax <= 0.02:
            self.stops += 1
            return SafetyVerdict(0.0, free, "stop")
        if vmax < abs(speed_m_s):
            self.slowdowns += 1
            return SafetyVerdict(gear * vmax, free, "slow")
        return SafetyVerdict(speed_m_s, free, "clear")


def scan_points_base(
    ranges_m: FloatArray, angles_rad: FloatArray, hit: npt.NDArray[np.bool_], mount: tuple[float, float, float]
) -> FloatArray:
    """(n, 2) returns in the car's frame from a scan in the laser's frame."""
    r, a = ranges_m[hit], angles_rad[hit] + mount[2]
    return np.column_stack([mount[0] + r * np.cos(a), mount[1] + r * np.sin(a)])
