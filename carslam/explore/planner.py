"""Hybrid A* for the car's kinematic bicycle, forward and reverse (Dolgov et al. 2008).

The car model is the reference car's (docs/reference-car.md): a kinematic bicycle at the
rear-axle centre, ``yaw' = v tan(delta) / l``, wheelbase ``l`` = 0.26 m and a steering limit of
45 deg, so the tightest circle has the radius ``R_min = l / tan(45 deg)`` = 0.26 m.  The planner
uses a fraction of the limit (``plan_steering_fraction``, default 0.8: ``R`` = 0.36 m), which
leaves the path follower room to correct.

Search: nodes are continuous poses binned by ``plan_cell_m`` and ``plan_yaw_bins``; each node
expands by motion primitives, arcs of length ``plan_step_m`` with curvature ``k in {-1/R,
-1/2R, 0, 1/2R, 1/R}``, driven forward or in reverse (Reeds-Shepp's gear set).  Costs: arc
length, times ``reverse_penalty`` in reverse, plus ``switch_penalty_m`` per change of gear, plus
a small cost for steering.  Every arc is checked at 5 cm steps: at each step the car's capsule
(its axis from ``-body_rear`` to ``body_front``) must keep ``half_width + inflation`` from every
blocked cell (occupied or unknown).  The heuristic is the larger of the Euclidean distance and
the grid distance from the goal through cells the capsule's centre line could pass (a
holonomic, obstacle-aware bound, computed by :func:`carslam.explore.kernels.geodesic`); it is
weighted by 1.5 (a bounded-suboptimal search, much faster).  The goal is reached within
``goal_tolerance_m`` (any heading).  Near the start, where the car may already be closer to a
wall than the inflation asks (it stopped there), the clearance asked is relaxed to what the
start pose has, never below the bare body.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.explore import kernels
from carslam.explore.config import ExploreConfig
from carslam.explore.costmap import Costmap, body_axis_points

FloatArray = npt.NDArray[np.float64]
HEURISTIC_WEIGHT = 1.5
STEER_COST = 0.05  #: per metre and unit of |k| R
SUBSTEP_M = 0.05
START_RELAX_M = 0.5  #: path length over which the start's own clearance is accepted


@dataclass(frozen=True)
class Path:
    """A planned path: (n, 4) rows x_m, y_m, yaw_rad, direction (+1 forward, -1 reverse)."""

    points: FloatArray
    cost: float
    expansions: int

    @property
    def length_m(self) -> float:
        d = np.diff(self.points[:, :2], axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())

    def segments(self) -> list[FloatArray]:
        """The path cut at every change of gear (cusp): each piece has one direction."""
        pts = self.points
        if len(pts) < 2:
            return [pts]
        cuts = np.flatnonzero(np.diff(pts[1:, 3]) != 0) + 1
        out = []
        start = 0
        for c in cuts.tolist():
            out.append(pts[start : c + 1])
            start = c
        out.append(pts[start:])
        return [s for s in out if len(s) >= 2]


def arc(
    x: float, y: float, yaw: float, kappa: float, s: float
) -> tuple[float, float, float]:
    """Pose after driving the signed arc length ``s`` with curvature ``kappa``."""
    if abs(kappa) < 1e-9:
        return x + s * math.cos(yaw), y + s * math.sin(yaw), yaw
    yaw1 = yaw + s * kappa
    return (
        x + (math.sin(yaw1) - math.sin(yaw)) / kappa,
        y - (math.cos(yaw1) - math.cos(yaw)) / kappa,
        yaw1,
    )


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class HybridAStar:
    """See the module docstring."""

    def __init__(self, cfg: ExploreConfig) -> None:
        self.cfg = cfg
        self.radius_m = cfg.plan_turn_radius_m
        k = 1.0 / self.radius_m
        self.curvatures = (-k, -0.5 * k, 0.0, 0.5 * k, k)
        self.axis = body_axis_points(cfg.body_rear_m, cfg.body_front_m, SUBSTEP_M)
        self.required_m = cfg.body_half_width_m + cfg.inflation_m
        n_sub = max(1, math.ceil(cfg.plan_step_m / SUBSTEP_M))
        # local primitives: for each (gear, curvature) the substep poses relative to the node
        prims = []
        for gear in (1, -1):
            for kappa in self.curvatures:
                subs = [
                    arc(0.0, 0.0, 0.0, kappa, gear * cfg.plan_step_m * (i + 1) / n_sub)
                    for i in range(n_sub)
                ]
                prims.append((gear, kappa, np.array(subs)))
        self.prims = prims
        self.n_sub = n_sub

    # ------------------------------------------------------------------ checks
    def pose_clearance(self, cm: Costmap, poses: FloatArray) -> FloatArray:
        """Smallest clearance along the body axis of each (n, 3) pose."""
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        px = poses[:, 0:1] + c[:, None] * self.axis[None, :]
        py = poses[:, 1:2] + s[:, None] * self.axis[None, :]
        cl = cm.clearance_at(np.column_stack([px.ravel(), py.ravel()]))
        return cl.reshape(poses.shape[0], self.axis.size).min(axis=1)

    def safe(self, cm: Costmap, poses: FloatArray, required_m: float | None = None) -> bool:
        req = self.required_m if required_m is None else required_m
        return bool(np.all(self.pose_clearance(cm, poses) >= req))

    def heuristic_map(self, cm: Costmap, goal_xy: tuple[float, float]) -> FloatArray:
        """Grid distance (m) from the goal through cells with clearance >= the body's."""
        passable = np.ascontiguousarray(cm.clearance_m >= self.cfg.body_half_width_m)
        gr, gc = cm.cell_of(*goal_xy)
        out = np.empty(cm.shape)
        if cm.inside(gr, gc):
            passable[gr, gc] = True
            kernels.geodesic(passable, gr, gc, 64, out)
        else:
            out.fill(math.inf)
        return out * cm.resolution_m

    # ------------------------------------------------------------------ search
    def plan(
        self,
        cm: Costmap,
        start: tuple[float, float, float],
        goal_xy: tuple[float, float],
        *,
        tolerance_m: float | None = None,
        heuristic: FloatArray | None = None,
        max_expansions: int | None = None,
    ) -> Path | None:
        """A drivable path from ``start`` to within the tolerance of ``goal_xy``, or None."""
        cfg = self.cfg
        tol = cfg.goal_tolerance_m if tolerance_m is None else tolerance_m
        limit = cfg.plan_max_expansions if max_expansions is None else max_expansions
        h_map = self.heuristic_map(cm, goal_xy) if heuristic is None else heuristic
        sr, sc = cm.cell_of(start[0], start[1])
        if not cm.inside(sr, sc):
            return None
        start_cl = float(self.pose_clearance(cm, np.array([start]))[0])
        floor_m = cfg.body_half_width_m + 0.01
        relaxed = max(min(self.required_m, start_cl - 0.005), floor_m)
        gx, gy = goal_xy
        cell, yaw_bin = cfg.plan_cell_m, 2.0 * math.pi / cfg.plan_yaw_bins
        res = cm.resolution_m
        ox, oy = cm.origin_xy_m
        h_rows, h_cols = h_map.shape

        def h(x: float, y: float) -> float:
            r = int((y - oy) // res)
            c = int((x - ox) // res)
            e = math.hypot(gx - x, gy - y)
            if 0 <= r < h_rows and 0 <= c < h_cols:
                g = h_map[r, c]
                if math.isfinite(g):
                    return max(e, float(g))
                return e + 50.0
            return e + 50.0

        def key(x: float, y: float, yaw: float) -> tuple[int, int, int]:
            return (
                int(math.floor(x / cell)),
                int(math.floor(y / cell)),
                int(math.floor((yaw % (2.0 * math.pi)) / yaw_bin)) % cfg.plan_yaw_bins,
            )

        # node arrays: x, y, yaw, gear, parent, g, travelled
        nodes: list[tuple[float, float, float, int, int, float, float]] = [
            (start[0], start[1], start[2], 0, -1, 0.0, 0.0)
        ]
        best_g: dict[tuple[int, int, int], float] = {key(*start): 0.0}
        closed: set[tuple[int, int, int]] = set()
        heap: list[tuple[float, int]] = [(HEURISTIC_WEIGHT * h(start[0], start[1]), 0)]
        expansions = 0
        n_prims = len(self.prims)
        n_sub = self.n_sub
        while heap and expansions < limit:
            _, idx = heapq.heappop(heap)
            x, y, yaw, gear, _, g, travelled = nodes[idx]
            k0 = key(x, y, yaw)
            if k0 in closed:
                continue
            closed.add(k0)
            expansions += 1
            if math.hypot(gx - x, gy - y) <= tol:
                return Path(self._trace(nodes, idx), g, expansions)
            c0, s0 = math.cos(yaw), math.sin(yaw)
            # all primitives' substep poses in the world, checked in one lookup
            poses = np.empty((n_prims * n_sub, 3))
            for i, (_, _, subs) in enumerate(self.prims):
                poses[i * n_sub : (i + 1) * n_sub, 0] = x + c0 * subs[:, 0] - s0 * subs[:, 1]
                poses[i * n_sub : (i + 1) * n_sub, 1] = y + s0 * subs[:, 0] + c0 * subs[:, 1]
                poses[i * n_sub : (i + 1) * n_sub, 2] = yaw + subs[:, 2]
            clear = self.pose_clearance(cm, poses).reshape(n_prims, n_sub).min(axis=1)
            req = relaxed if travelled < START_RELAX_M else self.required_m
            for i, (pgear, kappa, _) in enumerate(self.prims):
                if clear[i] < req:
                    continue
                nx, ny, nyaw = poses[(i + 1) * n_sub - 1]
                step = cfg.plan_step_m
                cost = step * (cfg.reverse_penalty if pgear < 0 else 1.0)
                cost += STEER_COST * step * abs(kappa) * self.radius_m
                if gear != 0 and pgear != gear:
                    cost += cfg.switch_penalty_m
                ng = g + cost
                nk = key(nx, ny, nyaw)
                if nk in closed or ng >= best_g.get(nk, math.inf):
                    continue
                best_g[nk] = ng
                nodes.append((float(nx), float(ny), float(nyaw), pgear, idx, ng, travelled + step))
                heapq.heappush(heap, (ng + HEURISTIC_WEIGHT * h(nx, ny), len(nodes) - 1))
        return None

    def _trace(
        self, nodes: list[tuple[float, float, float, int, int, float, float]], idx: int
    ) -> FloatArray:
        chain = []
        while idx >= 0:
            chain.append(nodes[idx])
            idx = nodes[idx][4]
        chain.reverse()
        pts = [(chain[0][0], chain[0][1], chain[0][2], float(chain[1][3] if len(chain) > 1 else 1))]
        for parent, node in zip(chain[:-1], chain[1:]):
            gear = node[3]
            prim = next(
                p for p in self.prims if p[0] == gear and self._matches(parent, node, p[1])
            )
            c0, s0 = math.cos(parent[2]), math.sin(parent[2])
            for dx, dy, dyaw in prim[2]:
                pts.append(
                    (parent[0] + c0 * dx - s0 * dy, parent[1] + s0 * dx + c0 * dy,
                     parent[2] + dyaw, float(gear))
                )  # fmt: skip
        arr = np.array(pts, dtype=np.float64)
        arr[:, 2] = np.arctan2(np.sin(arr[:, 2]), np.cos(arr[:, 2]))
        return arr

    def _matches(
        self,
        parent: tuple[float, float, float, int, int, float, float],
        node: tuple[float, float, float, int, int, float, float],
        kappa: float,
    ) -> bool:
        x, y, yaw = arc(parent[0], parent[1], parent[2], kappa, node[3] * self.cfg.plan_step_m)
        return abs(x - node[0]) < 1e-6 and abs(y - node[1]) < 1e-6


def path_curvatures(points: FloatArray) -> FloatArray:
    """|dyaw / ds| between consecutive path points (for checks of the turning radius)."""
    d = np.diff(points[:, :2], axis=0)
    ds = np.hypot(d[:, 0], d[:, 1])
    dyaw = np.abs(np.arctan2(np.sin(np.diff(points[:, 2])), np.cos(np.diff(points[:, 2]))))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ds > 1e-9, dyaw / ds, 0.0)
