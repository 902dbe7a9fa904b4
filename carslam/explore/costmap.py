"""The explorer's view of the live map: free / unknown / occupied, clearance, frontiers.

From the best particle's :class:`~carslam.mapping.grid.OccupancyGrid` (probability, NaN =
unknown, walls above ``occupied_threshold``):

* ``blocked`` = occupied or unknown (the planner never drives into the unknown), except the
  cells the car's body has covered (the car stood there: they are free, even when the lidar,
  mounted ahead of the rear axle, has not seen them yet);
* ``clearance_m``: chamfer distance of every cell to the nearest blocked cell
  (:func:`carslam.explore.kernels.obstacle_distance`); the car's body is a capsule of radius
  ``half_width`` around its axis, so a pose is safe when every point of the axis has a
  clearance above ``half_width + inflation`` (the costmap inflated by the footprint);
* frontiers: known-free cells with an unknown 4-neighbour, grouped 8-connected into clusters
  (explore_lite's definition), each with its length (cells x resolution) and centroid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.explore import kernels

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Frontier:
    """A cluster of frontier cells."""

    cells: npt.NDArray[np.int64]  #: (n, 2) row, col
    size_m: float
    centroid_xy_m: tuple[float, float]


@dataclass(eq=False)
class Costmap:
    """One snapshot of the map as the planner sees it (see the module docstring)."""

    origin_xy_m: tuple[float, float]
    resolution_m: float
    free: BoolArray  #: known and not occupied
    unknown: BoolArray
    occupied: BoolArray
    blocked: BoolArray
    clearance_m: FloatArray
    wall_distance_m: FloatArray  #: distance to the nearest occupied cell (unknown is not)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.free.shape[0]), int(self.free.shape[1]))

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        return (
            math.floor((y_m - self.origin_xy_m[1]) / self.resolution_m),
            math.floor((x_m - self.origin_xy_m[0]) / self.resolution_m),
        )

    def center_of(self, row: int, col: int) -> tuple[float, float]:
        r = self.resolution_m
        return (self.origin_xy_m[0] + (col + 0.5) * r, self.origin_xy_m[1] + (row + 0.5) * r)

    def inside(self, row: int, col: int) -> bool:
        rows, cols = self.shape
        return 0 <= row < rows and 0 <= col < cols

    def wall_distance_at(self, xy: FloatArray) -> FloatArray:
        """Distance (m) to the nearest occupied cell at (n, 2) points; inf outside the grid."""
        res = self.resolution_m
        cols = np.floor((xy[:, 0] - self.origin_xy_m[0]) / res).astype(np.int64)
        rows = np.floor((xy[:, 1] - self.origin_xy_m[1]) / res).astype(np.int64)
        h, w = self.shape
        ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        out = np.full(xy.shape[0], np.inf)
        out[ok] = self.wall_distance_m[rows[ok], cols[ok]]
        return out

    def clearance_at(self, xy: FloatArray) -> FloatArray:
        """Clearance (m) at (n, 2) points; 0 outside the grid."""
        res = self.resolution_m
        cols = np.floor((xy[:, 0] - self.origin_xy_m[0]) / res).astype(np.int64)
        rows = np.floor((xy[:, 1] - self.origin_xy_m[1]) / res).astype(np.int64)
        h, w = self.shape
        ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        out = np.zeros(xy.shape[0])
        out[ok] = self.clearance_m[rows[ok], cols[ok]]
        return out


def body_axis_points(rear_m: float, front_m: float, step_m: float) -> FloatArray:
    """Offsets along the car's axis (from the rear axle) at which the capsule is checked."""
    n = max(2, math.ceil((rear_m + front_m) / step_m) + 1)
    return np.linspace(-rear_m, front_m, n)


def footprint_cells(
    shape: tuple[int, int],
    origin_xy_m: tuple[float, float],
    resolution_m: float,
    poses: FloatArray,
    rear_m: float,
    front_m: float,
    half_width_m: float,
) -> BoolArray:
    """Cells covered by the car's capsule at the (n, 3) ``poses``."""
    out = np.zeros(shape, dtype=bool)
    if poses.size == 0:
        return out
    axis = body_axis_points(rear_m, front_m, resolution_m)
    k = math.ceil(half_width_m / resolution_m)
    offs = np.arange(-k, k + 1)
    dr, dc = np.meshgrid(offs, offs, indexing="ij")
    disk = (dr**2 + dc**2) * resolution_m**2 <= half_width_m**2 + 1e-12
    dr, dc = dr[disk], dc[disk]
    poses = poses.reshape(-1, 3)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    px = (poses[:, 0:1] + c[:, None] * axis[None, :]).ravel()
    py = (poses[:, 1:2] + s[:, None] * axis[None, :]).ravel()
    cols = np.floor((px - origin_xy_m[0]) / resolution_m).astype(np.int64)
    rows = np.floor((py - origin_xy_m[1]) / resolution_m).astype(np.int64)
    rr = (rows[:, None] + dr[None, :]).ravel()
    cc = (cols[:, None] + dc[None, :]).ravel()
    ok = (rr >= 0) & (rr < shape[0]) & (cc >= 0) & (cc < shape[1])
    out[rr[ok], cc[ok]] = True
    return out


def build_costmap(
    probability: npt.NDArray[np.floating],
    origin_xy_m: tuple[float, float],
    resolution_m: float,
    occupied_threshold: float,
    *,
    driven_poses: FloatArray | None = None,
    body: tuple[float, float, float] = (0.06, 0.34, 0.095),
) -> Costmap:
    """The costmap of a probability grid (NaN unknown); ``driven_poses`` (n, 3) are free."""
    p = np.asarray(probability)
    unknown = ~np.isfinite(p)
    with np.errstate(invalid="ignore"):
        occupied = np.where(unknown, False, p > occupied_threshold)
    free = ~unknown & ~occupied
    if driven_poses is not None and len(driven_poses):
        covered = footprint_cells(
            p.shape, origin_xy_m, resolution_m, np.asarray(driven_poses), *body
        )
        covered &= ~occupied
        free = free | covered
        unknown = unknown & ~covered
    blocked = ~free
    dist = np.empty(p.shape, dtype=np.float64)
    kernels.obstacle_distance(np.ascontiguousarray(blocked), dist)
    # the grid's edge is unknown beyond: distance to the border counts as clearance too
    rows, cols = p.shape
    r_idx = np.arange(rows)[:, None]
    c_idx = np.arange(cols)[None, :]
    edge = np.minimum(np.minimum(r_idx + 1, rows - r_idx), np.minimum(c_idx + 1, cols - c_idx))
    dist = np.minimum(dist, edge.astype(np.float64))
    wall = np.empty(p.shape, dtype=np.float64)
    kernels.obstacle_distance(np.ascontiguousarray(occupied), wall)
    return Costmap(
        wall_distance_m=wall * resolution_m,
        origin_xy_m=(float(origin_xy_m[0]), float(origin_xy_m[1])),
        resolution_m=float(resolution_m),
        free=free,
        unknown=unknown,
        occupied=occupied,
        blocked=blocked,
        clearance_m=dist * resolution_m,
    )


def frontier_mask(cm: Costmap) -> BoolArray:
    """Free cells with at least one unknown 4-neighbour."""
    u = cm.unknown
    nb = np.zeros_like(u)
    nb[1:, :] |= u[:-1, :]
    nb[:-1, :] |= u[1:, :]
    nb[:, 1:] |= u[:, :-1]
    nb[:, :-1] |= u[:, 1:]
    return cm.free & nb


def find_frontiers(cm: Costmap, min_size_m: float) -> list[Frontier]:
    """8-connected clusters of frontier cells at least ``min_size_m`` long."""
    mask = frontier_mask(cm)
    rows, cols = np.nonzero(mask)
    seen = np.zeros_like(mask)
    out: list[Frontier] = []
    h, w = mask.shape
    for r0, c0 in zip(rows.tolist(), cols.tolist()):
        if seen[r0, c0]:
            continue
        seen[r0, c0] = True
        stack = [(r0, c0)]
        cells: list[tuple[int, int]] = []
        while stack:
            r, c = stack.pop()
            cells.append((r, c))
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if 0 <= rr < h and 0 <= cc < w and mask[rr, cc] and not seen[rr, cc]:
                        seen[rr, cc] = True
                        stack.append((rr, cc))
        size_m = len(cells) * cm.resolution_m
        if size_m < min_size_m:
            continue
        arr = np.array(cells, dtype=np.int64)
        cr, cc_ = arr.mean(axis=0)
        x = cm.origin_xy_m[0] + (cc_ + 0.5) * cm.resolution_m
        y = cm.origin_xy_m[1] + (cr + 0.5) * cm.resolution_m
        out.append(Frontier(arr, size_m, (float(x), float(y))))
    return out
