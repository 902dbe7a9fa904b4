"""numba kernels of the explorer: obstacle distance and geodesic distance on a grid.

Every kernel is compiled by :func:`carslam.jit.kernel` and has a pure-Python twin (``*_py``)
doing the same arithmetic in the same order; tests compare the two.  Both are chamfer
transforms with the weights 1 (edge neighbour) and sqrt(2) (diagonal neighbour), in cells:

``obstacle_distance``
    Distance from every cell to the nearest obstacle cell (two raster sweeps, forward and
    backward: the classic 8-neighbour chamfer; within 8 % of the Euclidean distance).
``geodesic``
    Distance from one seed cell through passable cells only (``inf`` where unreachable):
    forward and backward sweeps repeated until nothing changes (a room needs a few; a spiral
    corridor more), at most ``max_sweeps`` pairs.  Returns the number of sweep pairs run.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from carslam.jit import kernel

SQRT2 = math.sqrt(2.0)


def obstacle_distance_py(obstacle: npt.NDArray[np.bool_], out: npt.NDArray[np.float64]) -> None:
    """Twin of :func:`obstacle_distance`: ``out`` (same shape) gets the chamfer distance."""
    rows, cols = obstacle.shape
    big = 1e18
    d = math.sqrt(2.0)
    for r in range(rows):
        for c in range(cols):
            out[r, c] = 0.0 if obstacle[r, c] else big
    for r in range(rows):
        for c in range(cols):
            v = out[r, c]
            if c > 0 and out[r, c - 1] + 1.0 < v:
                v = out[r, c - 1] + 1.0
            if r > 0:
                if out[r - 1, c] + 1.0 < v:
                    v = out[r - 1, c] + 1.0
                if c > 0 and out[r - 1, c - 1] + d < v:
                    v = out[r - 1, c - 1] + d
                if c + 1 < cols and out[r - 1, c + 1] + d < v:
                    v = out[r - 1, c + 1] + d
            out[r, c] = v
    for r in range(rows - 1, -1, -1):
        for c in range(cols - 1, -1, -1):
            v = out[r, c]
            if c + 1 < cols and out[r, c + 1] + 1.0 < v:
                v = out[r, c + 1] + 1.0
            if r + 1 < rows:
                if out[r + 1, c] + 1.0 < v:
                    v = out[r + 1, c] + 1.0
                if c + 1 < cols and out[r + 1, c + 1] + d < v:
                    v = out[r + 1, c + 1] + d
                if c > 0 and out[r + 1, c - 1] + d < v:
                    v = out[r + 1, c - 1] + d
            out[r, c] = v


def geodesic_py(
    passable: npt.NDArray[np.bool_],
    seed_row: int,
    seed_col: int,
    max_sweeps: int,
    out: npt.NDArray[np.float64],
) -> int:
    """Twin of :func:`geodesic`: chamfer distance from the seed through passable cells."""
    rows, cols = passable.shape
    d = math.sqrt(2.0)
    for r in range(rows):
        for c in range(cols):
            out[r, c] = math.inf
    if not (0 <= seed_row < rows and 0 <= seed_col < cols) or not passable[seed_row, seed_col]:
        return 0
    out[seed_row, seed_col] = 0.0
    sweeps = 0
    while sweeps < max_sweeps:
        sweeps += 1
        changed = False
        for r in range(rows):
            for c in range(cols):
                if not passable[r, c]:
                    continue
                v = out[r, c]
                if c > 0 and out[r, c - 1] + 1.0 < v:
                    v = out[r, c - 1] + 1.0
                if r > 0:
                    if out[r - 1, c] + 1.0 < v:
                        v = out[r - 1, c] + 1.0
                    if c > 0 and out[r - 1, c - 1] + d < v:
                        v = out[r - 1, c - 1] + d
                    if c + 1 < cols and out[r - 1, c + 1] + d < v:
                        v = out[r - 1, c + 1] + d
                if v < out[r, c]:
                    out[r, c] = v
                    changed = True
        for r in range(rows - 1, -1, -1):
            for c in range(cols - 1, -1, -1):
                if not passable[r, c]:
                    continue
                v = out[r, c]
                if c + 1 < cols and out[r, c + 1] + 1.0 < v:
                    v = out[r, c + 1] + 1.0
                if r + 1 < rows:
                    if out[r + 1, c] + 1.0 < v:
                        v = out[r + 1, c] + 1.0
                    if c + 1 < cols and out[r + 1, c + 1] + d < v:
                        v = out[r + 1, c + 1] + d
                    if c > 0 and out[r + 1, c - 1] + d < v:
                        v = out[r + 1, c - 1] + d
                if v < out[r, c]:
                    out[r, c] = v
                    changed = True
        if not changed:
            break
    return sweeps


obstacle_distance = kernel(obstacle_distance_py)
geodesic = kernel(geodesic_py)


def warm_up() -> None:
    """Compile (or load from the cache) both kernels on a tiny grid."""
    occ = np.zeros((3, 3), dtype=np.bool_)
    occ[0, 0] = True
    out = np.empty((3, 3))
    obstacle_distance(occ, out)
    geodesic(~occ, 1, 1, 4, out)
