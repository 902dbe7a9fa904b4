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

import itertools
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
NODES_PER_EXPANSION = 4  #: node storage per allowed expansion (most children are pruned)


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


def arc(x: float, y: float, yaw: float, kappa: float, s: float) -> tuple[float, float, float]:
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
        self.prim_sub = np.ascontiguousarray(np.stack([p[2] for p in prims]))
        self.prim_gear = np.array([float(p[0]) for p in prims])
        self.prim_kappa = np.array([p[1] for p in prims])
        self.prim_cost = np.array(
            [
                cfg.plan_step_m * (cfg.reverse_penalty if g < 0 else 1.0)
                + STEER_COST * cfg.plan_step_m * abs(k) * self.radius_m
                for g, k, _ in prims
            ]
        )
        self.last_expansions = 0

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
        rows, cols = cm.shape
        key_cell = cfg.plan_cell_m
        ky_n = math.ceil(rows * cm.resolution_m / key_cell) + 1
        kx_n = math.ceil(cols * cm.resolution_m / key_cell) + 1
        best_g = np.full((ky_n, kx_n, cfg.plan_yaw_bins), np.inf, dtype=np.float32)
        closed = np.zeros((ky_n, kx_n, cfg.plan_yaw_bins), dtype=np.uint8)
        max_nodes = limit * NODES_PER_EXPANSION + 1
        nodes = np.empty((max_nodes, 7))
        heap_f = np.empty(max_nodes)
        heap_i = np.empty(max_nodes, dtype=np.int64)
        stats = np.zeros(2, dtype=np.int64)
        found = kernels.hybrid_astar(
            np.ascontiguousarray(cm.clearance_m), cm.origin_xy_m[0], cm.origin_xy_m[1],
            cm.resolution_m, np.ascontiguousarray(h_map), self.prim_sub, self.prim_gear,
            self.prim_cost, self.axis, float(start[0]), float(start[1]), float(start[2]),
            float(goal_xy[0]), float(goal_xy[1]), float(tol), float(self.required_m),
            float(relaxed), START_RELAX_M, key_cell, cfg.plan_yaw_bins, cfg.plan_step_m,
            cfg.switch_penalty_m, HEURISTIC_WEIGHT, int(limit), nodes, best_g, closed,
            heap_f, heap_i, stats,
        )  # fmt: skip
        self.last_expansions = int(stats[0])
        if found < 0:
            return None
        return Path(self._trace(nodes, int(found)), float(nodes[found, 5]), int(stats[0]))

    def _trace(self, nodes: FloatArray, idx: int) -> FloatArray:
        chain = []
        while idx >= 0:
            chain.append(idx)
            idx = int(nodes[idx, 4])
        chain.reverse()
        first_gear = float(nodes[chain[1], 3]) if len(chain) > 1 else 1.0
        pts = [(nodes[chain[0], 0], nodes[chain[0], 1], nodes[chain[0], 2], first_gear)]
        for a, b in itertools.pairwise(chain):
            gear = float(nodes[b, 3])
            px, py, pyaw = nodes[a, 0], nodes[a, 1], nodes[a, 2]
            dyaw = nodes[b, 2] - pyaw
            # the primitive: the one of this gear whose end yaw change matches
            best = 0
            for p in range(len(self.prim_gear)):
                if self.prim_gear[p] == gear and abs(self.prim_sub[p, -1, 2] - dyaw) < 1e-9:
                    best = p
                    break
            c0, s0 = math.cos(pyaw), math.sin(pyaw)
            for dx, dy, dy_aw in self.prim_sub[best]:
                pts.append((px + c0 * dx - s0 * dy, py + s0 * dx + c0 * dy, pyaw + dy_aw, gear))
        arr = np.array(pts, dtype=np.float64)
        arr[:, 2] = np.arctan2(np.sin(arr[:, 2]), np.cos(arr[:, 2]))
        return arr


def path_curvatures(points: FloatArray) -> FloatArray:
    """|dyaw / ds| between consecutive path points (for checks of the turning radius)."""
    d = np.diff(points[:, :2], axis=0)
    ds = np.hypot(d[:, 0], d[:, 1])
    dyaw = np.abs(np.arctan2(np.sin(np.diff(points[:, 2])), np.cos(np.diff(points[:, 2]))))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ds > 1e-9, dyaw / ds, 0.0)
