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


obstacle_distance = kernel(obstacle_distance_py, name="obstacle_distance")
geodesic = kernel(geodesic_py, name="geodesic")


def hybrid_astar_py(
    clearance: npt.NDArray[np.float64],
    origin_x: float,
    origin_y: float,
    res: float,
    h_map: npt.NDArray[np.float64],
    prim_sub: npt.NDArray[np.float64],
    prim_gear: npt.NDArray[np.float64],
    prim_cost: npt.NDArray[np.float64],
    axis: npt.NDArray[np.float64],
    start_x: float,
    start_y: float,
    start_yaw: float,
    goal_x: float,
    goal_y: float,
    tol: float,
    required: float,
    relaxed: float,
    relax_len: float,
    key_cell: float,
    yaw_bins: int,
    step: float,
    switch_penalty: float,
    weight: float,
    max_expansions: int,
    nodes: npt.NDArray[np.float64],
    best_g: npt.NDArray[np.float32],
    closed: npt.NDArray[np.uint8],
    heap_f: npt.NDArray[np.float64],
    heap_i: npt.NDArray[np.int64],
    stats: npt.NDArray[np.int64],
) -> int:
    """Twin of :func:`hybrid_astar`: the search of :mod:`carslam.explore.planner`.

    ``prim_sub`` (P, S, 3): each primitive's substep poses relative to the node; ``nodes``
    (N, 6) rows x, y, yaw, gear, parent, g (and a 7th column: length driven) are filled in;
    ``best_g`` / ``closed`` are (ky, kx, yaw_bins) over the grid's extent in ``key_cell``
    cells.  Returns the index of the node that reached the goal, -1 if none; ``stats`` gets
    [expansions, nodes].
    """
    rows, cols = clearance.shape
    h_rows, h_cols = h_map.shape
    n_prims, n_sub = prim_sub.shape[0], prim_sub.shape[1]
    n_axis = axis.shape[0]
    ky_n, kx_n = best_g.shape[0], best_g.shape[1]
    two_pi = 2.0 * math.pi
    yaw_bin = two_pi / yaw_bins
    max_nodes = nodes.shape[0]
    heap_cap = heap_f.shape[0]
    # start node
    nodes[0, 0] = start_x
    nodes[0, 1] = start_y
    nodes[0, 2] = start_yaw
    nodes[0, 3] = 0.0
    nodes[0, 4] = -1.0
    nodes[0, 5] = 0.0
    nodes[0, 6] = 0.0
    n_nodes = 1
    e = math.hypot(goal_x - start_x, goal_y - start_y)
    hr = math.floor((start_y - origin_y) / res)
    hc = math.floor((start_x - origin_x) / res)
    h0 = e + 50.0
    if 0 <= hr < h_rows and 0 <= hc < h_cols and h_map[hr, hc] < 1e300:
        h0 = max(e, h_map[hr, hc])
    heap_f[0] = weight * h0
    heap_i[0] = 0
    size = 1
    expansions = 0
    found = -1
    while size > 0 and expansions < max_expansions:
        # pop the smallest
        idx = heap_i[0]
        size -= 1
        if size > 0:
            lf = heap_f[size]
            li = heap_i[size]
            pos = 0
            while True:
                child = 2 * pos + 1
                if child >= size:
                    break
                if child + 1 < size and heap_f[child + 1] < heap_f[child]:
                    child += 1
                if heap_f[child] < lf:
                    heap_f[pos] = heap_f[child]
                    heap_i[pos] = heap_i[child]
                    pos = child
                else:
                    break
            heap_f[pos] = lf
            heap_i[pos] = li
        x = nodes[idx, 0]
        y = nodes[idx, 1]
        yaw = nodes[idx, 2]
        gear = nodes[idx, 3]
        g = nodes[idx, 5]
        travelled = nodes[idx, 6]
        kx = math.floor((x - origin_x) / key_cell)
        ky = math.floor((y - origin_y) / key_cell)
        kyaw = math.floor((yaw % two_pi) / yaw_bin) % yaw_bins
        if kx < 0 or ky < 0 or kx >= kx_n or ky >= ky_n:
            continue
        if closed[ky, kx, kyaw] != 0:
            continue
        closed[ky, kx, kyaw] = 1
        expansions += 1
        if math.hypot(goal_x - x, goal_y - y) <= tol:
            found = idx
            break
        c0 = math.cos(yaw)
        s0 = math.sin(yaw)
        req = relaxed if travelled < relax_len else required
        for p in range(n_prims):
            ok = True
            nx = x
            ny = y
            nyaw = yaw
            for k in range(n_sub):
                px = x + c0 * prim_sub[p, k, 0] - s0 * prim_sub[p, k, 1]
                py = y + s0 * prim_sub[p, k, 0] + c0 * prim_sub[p, k, 1]
                pyaw = yaw + prim_sub[p, k, 2]
                ca = math.cos(pyaw)
                sa = math.sin(pyaw)
                for a in range(n_axis):
                    qx = px + ca * axis[a]
                    qy = py + sa * axis[a]
                    r = math.floor((qy - origin_y) / res)
                    c = math.floor((qx - origin_x) / res)
                    if r < 0 or c < 0 or r >= rows or c >= cols or clearance[r, c] < req:
                        ok = False
                        break
                if not ok:
                    break
                nx = px
                ny = py
                nyaw = pyaw
            if not ok:
                continue
            pgear = prim_gear[p]
            ng = g + prim_cost[p]
            if gear != 0.0 and pgear != gear:
                ng += switch_penalty
            nkx = math.floor((nx - origin_x) / key_cell)
            nky = math.floor((ny - origin_y) / key_cell)
            nkyaw = math.floor((nyaw % two_pi) / yaw_bin) % yaw_bins
            if nkx < 0 or nky < 0 or nkx >= kx_n or nky >= ky_n:
                continue
            if closed[nky, nkx, nkyaw] != 0 or ng >= best_g[nky, nkx, nkyaw]:
                continue
            if n_nodes >= max_nodes or size >= heap_cap:
                continue
            best_g[nky, nkx, nkyaw] = ng
            nodes[n_nodes, 0] = nx
            nodes[n_nodes, 1] = ny
            nodes[n_nodes, 2] = nyaw
            nodes[n_nodes, 3] = pgear
            nodes[n_nodes, 4] = idx
            nodes[n_nodes, 5] = ng
            nodes[n_nodes, 6] = travelled + step
            e = math.hypot(goal_x - nx, goal_y - ny)
            hr = math.floor((ny - origin_y) / res)
            hc = math.floor((nx - origin_x) / res)
            hv = e + 50.0
            if 0 <= hr < h_rows and 0 <= hc < h_cols and h_map[hr, hc] < 1e300:
                hv = max(e, h_map[hr, hc])
            f = ng + weight * hv
            # push
            pos = size
            size += 1
            while pos > 0:
                parent = (pos - 1) // 2
                if heap_f[parent] > f:
                    heap_f[pos] = heap_f[parent]
                    heap_i[pos] = heap_i[parent]
                    pos = parent
                else:
                    break
            heap_f[pos] = f
            heap_i[pos] = n_nodes
            n_nodes += 1
    stats[0] = expansions
    stats[1] = n_nodes
    return found


hybrid_astar = kernel(hybrid_astar_py, name="hybrid_astar")


def warm_up() -> None:
    """Compile (or load from the cache) the three kernels on a tiny grid, with the argument
    types of their callers (costmap, explorer, planner), so that the first plan does not wait
    for a compile (the daemon calls this off its loop before READY=1)."""
    occ = np.zeros((3, 3), dtype=np.bool_)
    occ[0, 0] = True
    out = np.empty((3, 3))
    obstacle_distance(occ, out)
    geodesic(~occ, 1, 1, 4, out)
    n = 5
    hybrid_astar(
        out, 0.0, 0.0, 0.05, np.zeros((3, 3)), np.zeros((1, 1, 3)), np.ones(1), np.ones(1),
        np.zeros(2), 0.05, 0.05, 0.0, 0.05, 0.05, 0.1, 0.0, 0.0, 0.5, 0.05, 4, 0.05, 1.0, 1.5,
        1, np.empty((n, 7)), np.full((2, 2, 4), np.inf, dtype=np.float32),
        np.zeros((2, 2, 4), dtype=np.uint8), np.empty(n), np.empty(n, dtype=np.int64),
        np.zeros(2, dtype=np.int64),
    )  # fmt: skip
