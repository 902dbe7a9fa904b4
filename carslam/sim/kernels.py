"""numba kernels of the simulator: lidar ray casting and the vehicle's fine-step integrator.

Every kernel is compiled by :func:`carslam.jit.kernel` and has a pure-Python twin (``*_py``)
that does the same arithmetic in the same order; tests compare the two on random inputs and
edge cases.  Kernels stay within numba 0.56 (no newer features, no random numbers inside).
Every kernel is a module-level function and calls its helper kernels by their global names:
numba's on-disk cache (``cache=True``) finds such a function again in the next process, while
a closure made by a factory is compiled anew in every process.  The twin of a kernel that calls
helpers is the same code object with the helpers' names bound to their twins (:func:`_twin`).

Ray casting
    Ray ``o + t d`` (``d = (cos a, sin a)``) against wall ``p + u e`` (``e = q - p``): with
    ``w = p - o`` and ``den = d x e`` (2-D cross product ``a x b = a_x b_y - a_y b_x``),
    ``t = (w x e) / den`` and ``u = (w x d) / den``; the wall is hit when ``den != 0``,
    ``t > 0`` and ``0 <= u <= 1``.  The nearest hit gives the range and the index of the wall
    (for the incidence angle); ``inf`` / ``-1`` when no wall is hit.

Vehicle integration (docs/reference-car.md, "Motion")
    Kinematic bicycle at the rear-axle centre, ``x' = v cos yaw``, ``y' = v sin yaw``,
    ``yaw' = v tan(delta) / l``.  Speed and wheel angle follow their targets through
    first-order lags, discretised exactly for a step ``dt``:
    ``v += (v_target - v) (1 - exp(-dt / tau))``.  Over each step the pose moves along the
    exact arc of the step's mean speed and mean wheel angle (trapezoid), so a constant command
    gives an exact circle of radius ``l / tan(delta)`` whatever ``dt``.  Each rear wheel rolls
    at ``v -+ yaw_rate * track / 2``; its path integrates ``|v_wheel| + slip_s |a|``
    (``wheel_slip`` effect; ``a = dv/dt`` of the step).  Collisions: the car body is a capsule
    (a segment along the car's axis from ``-rear_m`` to ``front_m`` with radius
    ``half_width_m``); a step whose end pose puts a wall closer than the radius to that segment
    is refused: the pose stays, the speed drops to 0, and the step is counted.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.jit import kernel

#: indices into the vehicle state vector
X, Y, YAW, V, DELTA, PATH_L, PATH_R, ACCEL = range(8)
N_STATE = 8
#: column meaning of the pose history ring: x_m, y_m, yaw_rad (unwrapped), v_m_s
N_HIST = 4


def cast_rays_py(
    ox: npt.NDArray[np.float64],
    oy: npt.NDArray[np.float64],
    angles: npt.NDArray[np.float64],
    walls: npt.NDArray[np.float64],
    ranges: npt.NDArray[np.float64],
    wall_index: npt.NDArray[np.int64],
) -> None:
    """Twin of :func:`cast_rays`: fills ``ranges`` (inf: no hit) and ``wall_index`` (-1)."""
    n, m = angles.shape[0], walls.shape[0]
    for i in range(n):
        dx, dy = math.cos(angles[i]), math.sin(angles[i])
        best, best_j = math.inf, -1
        for j in range(m):
            ex = walls[j, 2] - walls[j, 0]
            ey = walls[j, 3] - walls[j, 1]
            den = dx * ey - dy * ex
            if abs(den) < 1e-12:
                continue
            wx = walls[j, 0] - ox[i]
            wy = walls[j, 1] - oy[i]
            t = (wx * ey - wy * ex) / den
            u = (wx * dy - wy * dx) / den
            if t > 1e-9 and 0.0 <= u <= 1.0 and t < best:
                best, best_j = t, j
        ranges[i] = best
        wall_index[i] = best_j


cast_rays = kernel(cast_rays_py)


def _point_segment_distance_py(
    px: float, py: float, ax: float, ay: float, bx: float, by: float
) -> float:
    ex, ey = bx - ax, by - ay
    den = ex * ex + ey * ey
    s = 0.0
    if den > 0.0:
        s = ((px - ax) * ex + (py - ay) * ey) / den
        s = min(1.0, max(0.0, s))
    dx, dy = ax + s * ex - px, ay + s * ey - py
    return math.sqrt(dx * dx + dy * dy)


_point_segment_distance = kernel(_point_segment_distance_py)


def _twin(compiled: Any, **helpers: Callable[..., Any]) -> Callable[..., Any]:
    """The pure-Python twin of a kernel that calls other kernels.

    Such a kernel is an ordinary module-level function that calls its helper kernels by their
    global names (so numba's cache finds it again in the next process: a closure or a function
    made at run time is recompiled every time).  Its twin is the *same code object* run with
    the helpers' names bound to their twins -- one source text, no copy to drift apart.
    """
    func = getattr(compiled, "py_func", compiled)  # plain function under NUMBA_DISABLE_JIT
    namespace = dict(func.__globals__)
    namespace.update(helpers)
    twin = types.FunctionType(func.__code__, namespace, f"{func.__name__}_py", func.__defaults__)
    twin.__doc__ = f"Pure-Python twin of :func:`{func.__name__}`."
    twin.__qualname__ = f"{func.__qualname__}_py"
    return twin


@kernel
def segment_distance(
    ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float
) -> float:
    """Shortest distance between segments AB and CD (0 when they cross)."""
    r_x, r_y = bx - ax, by - ay
    s_x, s_y = dx - cx, dy - cy
    den = r_x * s_y - r_y * s_x
    if den != 0.0:
        qx, qy = cx - ax, cy - ay
        t = (qx * s_y - qy * s_x) / den
        u = (qx * r_y - qy * r_x) / den
        if 0.0 <= t <= 1.0 and 0.0 <= u <= 1.0:
            return 0.0
    d1 = _point_segment_distance(ax, ay, cx, cy, dx, dy)
    d2 = _point_segment_distance(bx, by, cx, cy, dx, dy)
    d3 = _point_segment_distance(cx, cy, ax, ay, bx, by)
    d4 = _point_segment_distance(dx, dy, ax, ay, bx, by)
    return min(min(d1, d2), min(d3, d4))


segment_distance_py = _twin(segment_distance, _point_segment_distance=_point_segment_distance_py)


@kernel
def body_clearance(
    x: float,
    y: float,
    yaw: float,
    walls: npt.NDArray[np.float64],
    rear_m: float,
    front_m: float,
) -> float:
    """Distance from the car's axis segment (-rear_m .. front_m) to the nearest wall."""
    c, s = math.cos(yaw), math.sin(yaw)
    ax, ay = x - rear_m * c, y - rear_m * s
    bx, by = x + front_m * c, y + front_m * s
    best = math.inf
    for j in range(walls.shape[0]):
        d = segment_distance(ax, ay, bx, by, walls[j, 0], walls[j, 1], walls[j, 2], walls[j, 3])
        if d < best:
            best = d
    return best


body_clearance_py = _twin(body_clearance, segment_distance=segment_distance_py)


@kernel
def integrate(
    state: npt.NDArray[np.float64],
    v_target: float,
    delta_target: float,
    tau_v_s: float,
    tau_delta_s: float,
    n_steps: int,
    dt_s: float,
    wheelbase_m: float,
    half_track_m: float,
    slip_s: float,
    walls: npt.NDArray[np.float64],
    body: npt.NDArray[np.float64],
    hist: npt.NDArray[np.float64],
    hist_row: int,
) -> int:
    """Advance ``state`` by ``n_steps`` steps of ``dt_s``; return refused (collision) steps.

    ``body`` = (rear_m, front_m, half_width_m); rows ``hist_row + 1 .. hist_row + n_steps``
    (mod len(hist)) of the ring ``hist`` receive the pose after each step.
    """
    alpha_v = 1.0 if tau_v_s <= 0.0 else 1.0 - math.exp(-dt_s / tau_v_s)
    alpha_d = 1.0 if tau_delta_s <= 0.0 else 1.0 - math.exp(-dt_s / tau_delta_s)
    n_hist = hist.shape[0]
    refused = 0
    for k in range(n_steps):
        v0, d0 = state[3], state[4]
        v1 = v0 + (v_target - v0) * alpha_v
        d1 = d0 + (delta_target - d0) * alpha_d
        v_mid = 0.5 * (v0 + v1)
        w = v_mid * math.tan(0.5 * (d0 + d1)) / wheelbase_m
        yaw0 = state[2]
        dyaw = w * dt_s
        if abs(dyaw) < 1e-9:
            nx = state[0] + v_mid * dt_s * math.cos(yaw0 + 0.5 * dyaw)
            ny = state[1] + v_mid * dt_s * math.sin(yaw0 + 0.5 * dyaw)
        else:
            r = v_mid / w
            nx = state[0] + r * (math.sin(yaw0 + dyaw) - math.sin(yaw0))
            ny = state[1] - r * (math.cos(yaw0 + dyaw) - math.cos(yaw0))
        state[4] = d1
        moved = v_mid != 0.0
        if moved and body_clearance(nx, ny, yaw0 + dyaw, walls, body[0], body[1]) < body[2]:
            refused += 1
            state[3] = 0.0
            state[7] = 0.0
        else:
            a = (v1 - v0) / dt_s
            state[0], state[1], state[2] = nx, ny, yaw0 + dyaw
            state[3] = v1
            state[7] = a
            extra = slip_s * abs(a)
            state[5] += (abs(v_mid - w * half_track_m) + extra) * dt_s
            state[6] += (abs(v_mid + w * half_track_m) + extra) * dt_s
        row = (hist_row + 1 + k) % n_hist
        hist[row, 0] = state[0]
        hist[row, 1] = state[1]
        hist[row, 2] = state[2]
        hist[row, 3] = state[3]
    return refused


integrate_py = _twin(integrate, body_clearance=body_clearance_py)


def lidar_geometry_py(
    hist: npt.NDArray[np.float64],
    k_now: int,
    dt_s: float,
    bin_t_s: npt.NDArray[np.float64],
    bins: npt.NDArray[np.int64],
    n_bins: int,
    mount: npt.NDArray[np.float64],
    yaw_offset_rad: float,
    walls: npt.NDArray[np.float64],
    poses: npt.NDArray[np.float64],
    ranges: npt.NDArray[np.float64],
    incidence_deg: npt.NDArray[np.float64],
) -> None:
    """Twin of :func:`lidar_geometry`.

    For each bin ``bins[i]`` measured at ``bin_t_s[i]``: the car's pose, linearly interpolated
    in the pose ring ``hist`` (row j holds grid step j mod len; the newest is ``k_now``; times
    before boot give step 0), into ``poses[i]``; the beam from the lidar mount at angle
    ``yaw + mount_yaw + yaw_offset + 2 pi bins[i] / n_bins``; the nearest wall's distance into
    ``ranges[i]`` (inf: none) and the beam's incidence on it (degrees from the wall's normal)
    into ``incidence_deg[i]`` (0 without a hit).
    """
    n_hist = hist.shape[0]
    for i in range(bins.shape[0]):
        idx = bin_t_s[i] / dt_s
        if idx < 0.0:
            idx = 0.0
        i0 = int(idx + 1e-6)  # idx >= 0: truncation is floor
        frac = idx - i0
        if frac < 0.0:
            frac = 0.0
        elif frac > 1.0:
            frac = 1.0
        i1 = i0 + 1 if i0 < k_now else k_now
        r0, r1 = i0 % n_hist, i1 % n_hist
        x = hist[r0, 0] + (hist[r1, 0] - hist[r0, 0]) * frac
        y = hist[r0, 1] + (hist[r1, 1] - hist[r0, 1]) * frac
        yaw = hist[r0, 2] + (hist[r1, 2] - hist[r0, 2]) * frac
        poses[i, 0], poses[i, 1], poses[i, 2] = x, y, yaw
        c, s = math.cos(yaw), math.sin(yaw)
        ox = x + c * mount[0] - s * mount[1]
        oy = y + s * mount[0] + c * mount[1]
        a = yaw + mount[2] + yaw_offset_rad + 2.0 * math.pi * bins[i] / n_bins
        dx, dy = math.cos(a), math.sin(a)
        best, best_j = math.inf, -1
        for j in range(walls.shape[0]):
            ex = walls[j, 2] - walls[j, 0]
            ey = walls[j, 3] - walls[j, 1]
            den = dx * ey - dy * ex
            if abs(den) < 1e-12:
                continue
            wx = walls[j, 0] - ox
            wy = walls[j, 1] - oy
            t = (wx * ey - wy * ex) / den
            u = (wx * dy - wy * dx) / den
            if t > 1e-9 and 0.0 <= u <= 1.0 and t < best:
                best, best_j = t, j
        ranges[i] = best
        if best_j >= 0:
            ex = walls[best_j, 2] - walls[best_j, 0]
            ey = walls[best_j, 3] - walls[best_j, 1]
            cross = abs(dx * ey - dy * ex) / math.sqrt(ex * ex + ey * ey)
            incidence_deg[i] = math.degrees(math.acos(min(1.0, cross)))
        else:
            incidence_deg[i] = 0.0


lidar_geometry = kernel(lidar_geometry_py)


def lidar_readout_py(
    true_m: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64],
    u: npt.NDArray[np.float64],
    p_miss: npt.NDArray[np.float64],
    bias_m: float,
    noise_fraction: float,
    range_min_m: float,
    range_max_m: float,
    out_mm: npt.NDArray[np.uint16],
) -> int:
    """Twin of :func:`lidar_readout`: noisy range -> mm (0: out of range or missed).

    ``r = true + bias + noise_fraction * true * z``; inside ``range_min_m..range_max_m`` and
    not missed (``u < min(1, p_miss)``) it reads ``round(r * 1000)`` mm, else 0.  Returns the
    number of returns lost to misses (the firmware's ``invalid_samples``).
    """
    missed_valid = 0
    for i in range(true_m.shape[0]):
        t = true_m[i]
        if not math.isfinite(t):
            out_mm[i] = 0
            continue
        r = t + bias_m + noise_fraction * t * z[i]
        valid = range_min_m <= r <= range_max_m
        missed = u[i] < min(1.0, p_miss[i])
        if valid and missed:
            missed_valid += 1
        out_mm[i] = np.uint16(round(r * 1000.0)) if valid and not missed else 0
    return missed_valid


lidar_readout = kernel(lidar_readout_py)


#: every kernel, by name (warm_up compiles them all; the cache test checks them all)
KERNELS = (
    "cast_rays", "segment_distance", "body_clearance", "integrate", "lidar_geometry",
    "lidar_readout",
)  # fmt: skip


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, not in the middle of a real-time run.

    The argument types are the ones the simulator passes (C-contiguous float64 / int64 /
    uint16 arrays, Python ints and floats), so no signature is compiled later.
    """
    walls = np.array([[0.0, 0.0, 1.0, 0.0]])
    one = np.zeros(1)
    cast_rays(one, one + 0.5, one, walls, np.empty(1), np.empty(1, dtype=np.int64))
    segment_distance(0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0)
    body_clearance(0.5, 0.5, 0.0, walls, 0.06, 0.34)
    hist = np.zeros((2, N_HIST))
    integrate(
        np.zeros(N_STATE), 0.0, 0.0, 0.1, 0.1, 1, 0.001, 0.26, 0.08, 0.0, walls,
        np.array([0.05, 0.3, 0.1]), hist, 0,
    )  # fmt: skip
    lidar_geometry(
        hist, 1, 0.001, one, np.zeros(1, dtype=np.int64), 360, np.zeros(3), 0.0, walls,
        np.zeros((1, 3)), np.zeros(1), np.zeros(1),
    )  # fmt: skip
    lidar_readout(one + 1.0, one, one, one, 0.0, 0.01, 0.15, 12.0, np.zeros(1, dtype=np.uint16))
