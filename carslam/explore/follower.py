"""Pure pursuit along a planned path, one gear segment at a time (Coulter 1992).

The path is cut at its cusps (:meth:`carslam.explore.planner.Path.segments`); each piece is
driven in one gear.  At every command (50 Hz) the follower finds the nearest path point ahead
of its progress, takes the look-ahead point ``L = lookahead_m + lookahead_gain_s |v|`` further
along (past the segment's end: on the end's tangent, so the car arrives at the cusp itself)
and steers on the circle through the rear axle, tangent to the car's heading, through that
point: curvature ``k = 2 y / (x^2 + y^2)`` with ``(x, y)`` the point in the car's frame -- the
same formula forward and in reverse -- so ``delta = atan(l k)``, clamped to the steering limit.
Speed: the segment's gear speed, reduced so that ``v^2 |k| <= max_lateral_accel``,
``v |k| <= max_yaw_rate`` (a scan turning fast is blurred for SLAM) and so that
the car can stop at the segment's end (``v <= sqrt(2 a d)`` and ``v <= d / 0.8 s``: the
motor's speed lag carries the car on after the command drops); at a cusp it stops, waits until
it stands, then takes the next piece.  Farther than ``off_path_m`` from the path: it reports
``off_path`` (the explorer re-plans).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.explore.config import ExploreConfig
from carslam.explore.planner import Path

FloatArray = npt.NDArray[np.float64]
END_TOLERANCE_M = 0.08  #: a segment's end is reached this close (along the path)
STAND_M_S = 0.03  #: below this the car stands (gear change allowed)
ARRIVAL_DECEL_M_S2 = 0.4
ARRIVAL_TIME_S = 0.8  #: v <= distance left / this (the speed lag, 0.35 s, and the pose's age)
MIN_SPEED_M_S = 0.1  #: slowest speed while a segment is not finished
SEARCH_AHEAD_POINTS = 12  #: 0.6 m of path at the planner's 5 cm spacing


@dataclass(frozen=True)
class FollowCommand:
    speed_m_s: float  #: signed: negative = reverse
    curvature_1_m: float
    status: str  #: "driving", "cusp" (stopping to change gear), "done", "off_path"
    segment_left_m: float = 0.0  #: path length to the end of the segment being driven


class PurePursuit:
    """See the module docstring."""

    def __init__(self, cfg: ExploreConfig) -> None:
        self.cfg = cfg
        self.max_curvature = 1.0 / cfg.min_turn_radius_m
        self.segments: list[FloatArray] = []
        self._cum: list[FloatArray] = []
        self.k = 0
        self.i = 0
        self.path: Path | None = None

    def set_path(self, path: Path | None) -> None:
        self.path = path
        self.segments = path.segments() if path is not None else []
        self._cum = []
        for seg in self.segments:
            d = np.hypot(np.diff(seg[:, 0]), np.diff(seg[:, 1]))
            self._cum.append(np.concatenate([[0.0], np.cumsum(d)]))
        self.k = 0
        self.i = 0

    @property
    def active(self) -> bool:
        return self.k < len(self.segments)

    def remaining_m(self) -> float:
        """Path length left (all segments)."""
        if not self.active:
            return 0.0
        total = float(self._cum[self.k][-1] - self._cum[self.k][self.i])
        return total + sum(float(c[-1]) for c in self._cum[self.k + 1 :])

    def remaining_points(self) -> FloatArray:
        """The path points still ahead (for the explorer's re-checks on a new map)."""
        if not self.active:
            return np.zeros((0, 4))
        parts = [self.segments[self.k][self.i :], *self.segments[self.k + 1 :]]
        return np.concatenate(parts)

    def command(self, pose: tuple[float, float, float], v_m_s: float) -> FollowCommand:
        cfg = self.cfg
        if not self.active:
            return FollowCommand(0.0, 0.0, "done")
        seg, cum = self.segments[self.k], self._cum[self.k]
        gear = 1.0 if seg[0, 3] >= 0 else -1.0
        x, y, yaw = pose
        # progress is searched a short way ahead only: a path that comes back near itself
        # must not make the car skip the loop
        lo, hi = self.i, min(len(seg), self.i + SEARCH_AHEAD_POINTS)
        d = np.hypot(seg[lo:hi, 0] - x, seg[lo:hi, 1] - y)
        j = int(np.argmin(d))
        self.i = lo + j
        if float(d[j]) > cfg.off_path_m:
            return FollowCommand(0.0, 0.0, "off_path")
        remaining = float(cum[-1] - cum[self.i])
        end = seg[-1]
        # along-path distance left, measured as the end's offset along its own tangent too
        ahead = gear * ((end[0] - x) * math.cos(end[2]) + (end[1] - y) * math.sin(end[2]))
        if remaining < END_TOLERANCE_M or ahead < END_TOLERANCE_M * 0.5:
            if abs(v_m_s) > STAND_M_S:
                return FollowCommand(0.0, 0.0, "cusp")
            self.k += 1
            self.i = 0
            if not self.active:
                return FollowCommand(0.0, 0.0, "done")
            return self.command(pose, v_m_s)
        look = cfg.lookahead_m + cfg.lookahead_gain_s * abs(v_m_s)
        target_s = cum[self.i] + look
        if target_s <= cum[-1]:
            t = int(np.searchsorted(cum, target_s))
            px, py = seg[t, 0], seg[t, 1]
        else:
            extra = target_s - cum[-1]
            px = end[0] + gear * extra * math.cos(end[2])
            py = end[1] + gear * extra * math.sin(end[2])
        dx, dy = px - x, py - y
        c, s = math.cos(yaw), math.sin(yaw)
        xc, yc = c * dx + s * dy, -s * dx + c * dy
        dd = xc * xc + yc * yc
        kappa = 2.0 * yc / dd if dd > 1e-9 else 0.0
        kappa = max(-self.max_curvature, min(self.max_curvature, kappa))
        v = cfg.cruise_speed_m_s if gear > 0 else cfg.reverse_speed_m_s
        if abs(kappa) > 1e-6:
            v = min(v, math.sqrt(cfg.max_lateral_accel_m_s2 / abs(kappa)))
            v = min(v, cfg.max_yaw_rate_rad_s / abs(kappa))  # scans blur in fast turns
        v = min(v, math.sqrt(2.0 * ARRIVAL_DECEL_M_S2 * remaining) + 0.02)
        v = min(v, remaining / ARRIVAL_TIME_S)  # the speed lag carries the car on
        v = max(v, MIN_SPEED_M_S)
        return FollowCommand(gear * v, kappa, "driving", remaining)


def steering_pct(cfg: ExploreConfig, curvature_1_m: float) -> float:
    """The steering instruction (percent, positive left) for a path curvature."""
    delta_deg = math.degrees(math.atan(cfg.wheelbase_m * curvature_1_m))
    return max(-100.0, min(100.0, 100.0 * delta_deg / cfg.max_steering_deg))


class SpeedEstimator:
    """Signed speed from odometry poses: displacement along the heading over ``window_s``.

    The per-sample speed of the odometry is quantised by the Hall pulses (2 cm); over 0.15 s
    the displacement is a steady measure, signed by the heading (negative in reverse).
    """

    def __init__(self, window_s: float = 0.15) -> None:
        self.window_s = window_s
        self._hist: list[tuple[float, float, float, float]] = []

    def update(self, t_s: float, x_m: float, y_m: float, yaw_rad: float) -> float:
        h = self._hist
        h.append((t_s, x_m, y_m, yaw_rad))
        while len(h) > 2 and h[1][0] <= t_s - self.window_s:
            h.pop(0)
        return self.speed()

    def speed(self) -> float:
        h = self._hist
        if len(h) < 2:
            return 0.0
        t0, x0, y0, _ = h[0]
        t1, x1, y1, yaw1 = h[-1]
        dt = t1 - t0
        if dt <= 1e-6:
            return 0.0
        return ((x1 - x0) * math.cos(yaw1) + (y1 - y0) * math.sin(yaw1)) / dt
