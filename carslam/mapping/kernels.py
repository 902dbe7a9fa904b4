"""The hot loops of the SLAM core: numba kernels, each with a pure-Python twin.

Every kernel here is compiled by :func:`carslam.jit.kernel` (``cache=True``, ``nogil=True``) so
that the filter can run them on a thread pool.  The ``*_py`` twin of each kernel is an
independent, deliberately plain implementation (no shifts, no caches, no early exits) that the
tests in ``tests/mapping/test_kernels.py`` compare against the kernel on random inputs and edge
cases.  Kernels stay within numba 0.56 (no ``np.linalg`` - there is no SciPy on the car -, no
``parallel=True``, random numbers are drawn by the caller).

Map layout (see :mod:`carslam.mapping.grid`).  All particles' grids live in one tile pool
``tiles[tile, channel, row, col]`` (float32, ``T x T`` cells per tile) with the channels

    0 hits    endpoints that fell in the cell
    1 visits  beams that ended in or passed through the cell
    2,3 sum_dx, sum_dy   sum of the endpoint offsets from the cell's lower-left corner (m)

which is GMapping's ``PointAccumulator``: occupancy = hits / visits and the mean endpoint
``corner + sum / hits`` locates the wall to sub-cell precision.  A particle's grid is a table
``table[tile_row, tile_col]`` of tile numbers (-1 = never observed); global cell ``(cx, cy)``
covers ``[cx * res, (cx + 1) * res)`` and lies in tile ``(cx // T, cy // T)``, table entry
``(cy // T - ty0, cx // T - tx0)``.  Tiles are shared between particles with reference counts
and copied on the first write (:func:`integrate_scans`).

Scan matcher (:func:`match_particles`).  A likelihood smooth in the pose: each endpoint ``e``
is attracted by the mean endpoints ``m_c`` of the occupied cells ``c`` around it whose cell one
step towards the sensor is not occupied (GMapping's free-cell test, Grisetti et al. 2007),
weighted by ``g = exp(-|e - m_c|^2 / 2 sigma^2)``.  The sum of these Gaussians along a wall is
almost constant, so the fit behaves like point-to-line ICP; it is solved by Gauss-Newton
(iteratively re-weighted least squares, Levenberg damping) first with a wide window and
``sigma`` (capture), then with a 3x3 window and a narrow ``sigma`` (precision).  The
observation log-likelihood that enters the particle weight is GMapping's: per endpoint
``-d^2 / 2 sigma_l^2`` with ``d`` the distance to the nearest valid mean endpoint, clipped at
``likelihood_null_m``.

Loop-closure search (:func:`capture_search`).  Gauss-Newton only captures a few decimetres; the
search scores that likelihood on a regular grid of poses (+-1.6 m and +-4 deg around the
match, every few endpoints) - a brute-force correlative search in the manner of E. Olson,
"Real-time correlative scan matching", ICRA 2009, bounded by the partial sums instead of
Olson's multi-resolution tables.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from carslam.jit import kernel

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

HITS, VISITS, SUM_DX, SUM_DY = 0, 1, 2, 3
N_CHANNELS = 4

#: beam codes of the map update (``is_hit``): free space only, end cell hit, "no return"
BEAM_FREE, BEAM_HIT, BEAM_NO_RETURN = 0, 1, 2
#: a no-return beam adds this much of a visit to each cell it clears (a real beam adds 1): it
#: is weak evidence - the RPLIDAR drops ~1 % of bins at random, whatever is in front of them
NO_RETURN_VISIT = 0.25
#: a no-return beam stops before the first cell with hits > this x visits (the matcher's
#: fullness threshold): it never clears through or beyond a wall of the particle's map
NO_RETURN_STOP = 0.1

#: the window (cells each side) in which :func:`match_information` takes an endpoint's local
#: wall: wider than the matcher's 3x3, so a wall seen at a grazing angle is a line, not a point
STRUCTURE_RADIUS = 2
#: a "cell one step back towards the sensor" for :func:`_wall_points` that lies outside every
#: map, so the free-cell test is skipped (:func:`match_information` wants the wall's shape)
NO_FREE_CELL_TEST = -(1 << 40)

#: indices into the matcher's parameter vector (a float64 array keeps the signature stable)
P_RES = 0
P_COARSE_RADIUS = 1
P_COARSE_SIGMA = 2
P_FINE_SIGMA = 3
P_ITERATIONS = 4
P_FULLNESS = 5
P_LIK_SIGMA = 6
P_LIK_NULL = 7
P_MAX_STEP_XY = 8
P_MAX_STEP_YAW = 9
P_COARSE_TOL = 10
P_FINE_TOL = 11
P_COARSE_STRIDE = 12
P_COARSE_ITERATIONS = 13
P_COARSE_TRIGGER = 14
P_COARSE_LINES = 15
P_FINE_LINES = 16
P_PRIOR_XY = 17
P_PRIOR_YAW = 18
N_PARAMS = 19

# -- cells ---------------------------------------------------------------------------------------


@kernel(inline=True)
def _wall_points(
    tiles: npt.NDArray[np.float32],
    table: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    res: float,
    fullness: float,
    cx: int,
    cy: int,
    fx: int,
    fy: int,
    radius: int,
    out: FloatArray,
) -> int:
    """The matcher's wall points around an endpoint: writes them to ``out[:n]``, returns n.

    The endpoint lies in cell ``(cx, cy)``, the cell one step back towards the sensor is
    ``(fx, fy)``.  For each cell ``(cx + dx, cy + dy)`` of the window ``|dx|, |dy| <=
    radius`` (row by row): the cell is a wall point if it is occupied (hits > 0, visits > 0, hits >
    ``fullness`` x visits) and passes GMapping's free-cell test (its cell one step back, ``(fx
    + dx, fy + dy)``, is not occupied: never seen, or hits < ``fullness`` x visits); its
    mean endpoint ``corner + sum / hits`` goes to ``out`` (``(2 radius + 1)^2`` rows).

    Inlined into :func:`_loglik_bounded` and :func:`_gauss_newton` (the one cell lookup and
    free-cell test of both) at no measurable cost; the same test as a per-cell helper that
    returns early, called or inlined, made the matcher 4-11x slower (docs/slam.md, "Helper
    kernels in the hot loops").
    """
    mask = (1 << shift) - 1
    nty = table.shape[0]
    ntx = table.shape[1]
    n = 0
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            x = cx + dx
            y = cy + dy
            ti = (y >> shift) - ty0
            tj = (x >> shift) - tx0
            if ti < 0 or tj < 0 or ti >= nty or tj >= ntx:
                continue
            tile = table[ti, tj]
            if tile < 0:
                continue
            cr = y & mask
            cq = x & mask
            hits = tiles[tile, HITS, cr, cq]
            visits = tiles[tile, VISITS, cr, cq]
            if hits <= 0.0 or visits <= 0.0 or hits <= fullness * visits:
                continue
            # GMapping's free-cell test: the cell one step back is not occupied
            x2 = fx + dx
            y2 = fy + dy
            ti = (y2 >> shift) - ty0
            tj = (x2 >> shift) - tx0
            if ti >= 0 and tj >= 0 and ti < nty and tj < ntx:
                tile2 = table[ti, tj]
                if tile2 >= 0:
                    v2 = tiles[tile2, VISITS, y2 & mask, x2 & mask]
                    if v2 > 0.0 and tiles[tile2, HITS, y2 & mask, x2 & mask] >= fullness * v2:
                        continue
            out[n, 0] = x * res + tiles[tile, SUM_DX, cr, cq] / hits
            out[n, 1] = y * res + tiles[tile, SUM_DY, cr, cq] / hits
            n += 1
    return n


# -- likelihood ---------------------------------------------------------------------------------


@kernel
def pose_loglik(
    tiles: npt.NDArray[np.float32],
    table: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    pose: FloatArray,
    points: FloatArray,
    dirs: FloatArray,
    params: FloatArray,
) -> tuple[float, int]:
    """GMapping's observation log-likelihood of ``points`` (base frame) at ``pose``.

    Returns ``(sum over endpoints of max(-d^2, -null^2) / (2 sigma_l^2), endpoints matched)``
    where ``d`` is the distance to the nearest valid wall point in the 3x3 cells around the
    endpoint.
    """
    walls = np.empty((9, 2))
    return _loglik_bounded(
        tiles, table, tx0, ty0, shift, pose, points, dirs, params, -math.inf, walls
    )


@kernel
def _loglik_bounded(
    tiles: npt.NDArray[np.float32],
    table: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    pose: FloatArray,
    points: FloatArray,
    dirs: FloatArray,
    params: FloatArray,
    floor: float,
    walls: FloatArray,
) -> tuple[float, int]:
    """:func:`pose_loglik`, given up (log-likelihood -inf) as soon as the partial sum drops to
    ``floor`` or below: every endpoint's term is <= 0, so the pose cannot beat ``floor`` any
    more (exact, the bound of the loop-closure search; ``floor = -inf`` never gives up).
    ``walls`` (9 x 2) is the scratch array of :func:`_wall_points`."""
    res = params[P_RES]
    fullness = params[P_FULLNESS]
    two_s2 = 2.0 * params[P_LIK_SIGMA] ** 2
    null2 = params[P_LIK_NULL] ** 2
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    total = 0.0
    matched = 0
    for k in range(points.shape[0]):
        ex = pose[0] + c * points[k, 0] - s * points[k, 1]
        ey = pose[1] + s * points[k, 0] + c * points[k, 1]
        ux = c * dirs[k, 0] - s * dirs[k, 1]
        uy = s * dirs[k, 0] + c * dirs[k, 1]
        cx = math.floor(ex / res)
        cy = math.floor(ey / res)
        fx = math.floor((ex - ux * res) / res)
        fy = math.floor((ey - uy * res) / res)
        best = null2
        n_walls = _wall_points(
            tiles, table, tx0, ty0, shift, res, fullness, cx, cy, fx, fy, 1, walls
        )
        for iw in range(n_walls):
            mx = walls[iw, 0]
            my = walls[iw, 1]
            d2 = (ex - mx) ** 2 + (ey - my) ** 2
            if d2 < best:
                best = d2
        if best < null2:
            matched += 1
        total -= best / two_s2
        if total <= floor:
            return -math.inf, matched
    return total, matched


# -- scan matching ------------------------------------------------------------------------------


@kernel
def _solve3(a: FloatArray, b: FloatArray, out: FloatArray) -> bool:
    """Solve the symmetric 3x3 system ``a x = b`` (Cramer); False if singular."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    if not (abs(det) > 1e-300):
        return False
    c10 = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    c12 = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    c20 = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    c21 = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    c22 = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    out[0] = (c00 * b[0] + c10 * b[1] + c20 * b[2]) / det
    out[1] = (c01 * b[0] + c11 * b[1] + c21 * b[2]) / det
    out[2] = (c02 * b[0] + c12 * b[1] + c22 * b[2]) / det
    return True


@kernel
def _gauss_newton(
    tiles: npt.NDArray[np.float32],
    table: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    pose: FloatArray,
    points: FloatArray,
    dirs: FloatArray,
    res: float,
    fullness: float,
    radius: int,
    sigma: float,
    iterations: int,
    max_step_xy: float,
    max_step_yaw: float,
    tolerance: float,
    stride: int,
    lines: bool,
    prior: FloatArray,
    info: FloatArray,
) -> int:
    """Refine ``pose`` in place; fill ``info`` (3x3) with the last normal matrix / sigma^2.

    Uses every ``stride``-th endpoint; stops when a step moves less than ``tolerance`` (m and
    rad).  Returns the number of endpoints that had a wall point in their window at the last
    iteration.
    """
    h = np.zeros((3, 3))
    b = np.zeros(3)
    step = np.zeros(3)
    inv_two_s2 = 1.0 / (2.0 * sigma * sigma)
    inv_s2 = 1.0 / (sigma * sigma)
    line_spread2 = (0.25 * res) ** 2
    walls = np.empty(((2 * radius + 1) ** 2, 2))
    used = 0
    for _it in range(iterations):
        h[:, :] = 0.0
        b[:] = 0.0
        used = 0
        c = math.cos(pose[2])
        s = math.sin(pose[2])
        for k in range(0, points.shape[0], stride):
            rx = c * points[k, 0] - s * points[k, 1]
            ry = s * points[k, 0] + c * points[k, 1]
            ex = pose[0] + rx
            ey = pose[1] + ry
            ux = c * dirs[k, 0] - s * dirs[k, 1]
            uy = s * dirs[k, 0] + c * dirs[k, 1]
            cx = math.floor(ex / res)
            cy = math.floor(ey / res)
            fx = math.floor((ex - ux * res) / res)
            fy = math.floor((ey - uy * res) / res)
            sw = 0.0
            sx = 0.0
            sy = 0.0
            sxx = 0.0
            sxy = 0.0
            syy = 0.0
            n_walls = _wall_points(
                tiles, table, tx0, ty0, shift, res, fullness, cx, cy, fx, fy, radius, walls
            )
            for iw in range(n_walls):
                mx = walls[iw, 0]
                my = walls[iw, 1]
                qx = ex - mx
                qy = ey - my
                g = math.exp(-(qx * qx + qy * qy) * inv_two_s2)
                if g < 1e-6:
                    continue
                sw += g
                sx += g * mx
                sy += g * my
                sxx += g * mx * mx
                sxy += g * mx * my
                syy += g * my * my
            if sw <= 0.0:
                continue
            used += 1
            wx = sx / sw
            wy = sy / sw
            qx = ex - wx
            qy = ey - wy
            cxx = sxx / sw - wx * wx
            cxy = sxy / sw - wx * wy
            cyy = syy / sw - wy * wy
            if lines and cxx + cyy > line_spread2:
                # point-to-line: the wall through the weighted mean along the major axis
                theta = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
                nx = -math.sin(theta)
                ny = math.cos(theta)
                r = nx * qx + ny * qy
                w = math.exp(-r * r * inv_two_s2)
                j2 = -nx * ry + ny * rx
                h[0, 0] += w * nx * nx
                h[0, 1] += w * nx * ny
                h[1, 1] += w * ny * ny
                h[0, 2] += w * nx * j2
                h[1, 2] += w * ny * j2
                h[2, 2] += w * j2 * j2
                b[0] += w * nx * r
                b[1] += w * ny * r
                b[2] += w * j2 * r
            else:
                # point-to-point on a lone wall point; J = [[1, 0, -ry], [0, 1, rx]]
                w = math.exp(-(qx * qx + qy * qy) * inv_two_s2)
                h[0, 0] += w
                h[1, 1] += w
                h[0, 2] += -w * ry
                h[1, 2] += w * rx
                h[2, 2] += w * (rx * rx + ry * ry)
                b[0] += w * qx
                b[1] += w * qy
                b[2] += w * (-ry * qx + rx * qy)
        h[1, 0] = h[0, 1]
        h[2, 0] = h[0, 2]
        h[2, 1] = h[1, 2]
        for i in range(3):
            for j in range(3):
                info[i, j] = h[i, j] / (sigma * sigma)
        if used == 0:
            return 0
        # in information units, plus the prior (x_start, 1 / sigma_prior^2): a MAP fit, so a
        # degenerate direction (a corridor) stays where the motion put it
        for i in range(3):
            b[i] *= inv_s2
            for j in range(3):
                h[i, j] *= inv_s2
        h[0, 0] += prior[3]
        h[1, 1] += prior[3]
        h[2, 2] += prior[4]
        b[0] += prior[3] * (pose[0] - prior[0])
        b[1] += prior[3] * (pose[1] - prior[1])
        b[2] += prior[4] * (pose[2] - prior[2])
        # Levenberg damping
        for i in range(3):
            h[i, i] += 1e-3 * h[i, i] + 1e-9
        if not _solve3(h, b, step):
            return used
        sx = -step[0]
        sy = -step[1]
        st = -step[2]
        n_xy = math.sqrt(sx * sx + sy * sy)
        if n_xy > max_step_xy:
            sx *= max_step_xy / n_xy
            sy *= max_step_xy / n_xy
        if abs(st) > max_step_yaw:
            st = math.copysign(max_step_yaw, st)
        pose[0] += sx
        pose[1] += sy
        pose[2] += st
        if n_xy < tolerance and abs(st) < tolerance:
            break
    return used


@kernel
def match_particles(
    tiles: npt.NDArray[np.float32],
    tables: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    lo: int,
    hi: int,
    start_poses: FloatArray,
    points: FloatArray,
    dirs: FloatArray,
    params: FloatArray,
    out_poses: FloatArray,
    out_info: FloatArray,
    out_loglik: FloatArray,
    out_matched: IntArray,
) -> None:
    """Scan-match particles ``lo..hi-1`` against their own grids (rows of ``tables``).

    For each particle: Gauss-Newton from ``start_poses[p]``, coarse then fine; writes the
    mode ``out_poses[p]``, the fine stage's information matrix ``out_info[p]`` (3x3),
    the log-likelihood at the mode ``out_loglik[p]`` and the matched endpoint count.
    """
    res = params[P_RES]
    fullness = params[P_FULLNESS]
    iterations = int(params[P_ITERATIONS])
    pose = np.zeros(3)
    info = np.zeros((3, 3))
    n_points = points.shape[0]
    prior = np.zeros(5)
    prior[3] = params[P_PRIOR_XY]
    prior[4] = params[P_PRIOR_YAW]
    for p in range(lo, hi):
        table = tables[p]
        pose[:] = start_poses[p]
        prior[:3] = start_poses[p]
        # one fine step first: if most endpoints already see a wall, the coarse search is
        # not needed (the usual case when every scan is processed)
        used = _gauss_newton(
            tiles,
            table,
            tx0,
            ty0,
            shift,
            pose,
            points,
            dirs,
            res,
            fullness,
            1,
            params[P_FINE_SIGMA],
            1,
            params[P_MAX_STEP_XY],
            params[P_MAX_STEP_YAW],
            params[P_FINE_TOL],
            1,
            params[P_FINE_LINES] > 0.0,
            prior,
            info,
        )
        fine_iterations = iterations - 1
        if used < params[P_COARSE_TRIGGER] * n_points:
            pose[:] = start_poses[p]
            fine_iterations = iterations
            _gauss_newton(
                tiles,
                table,
                tx0,
                ty0,
                shift,
                pose,
                points,
                dirs,
                res,
                fullness,
                int(params[P_COARSE_RADIUS]),
                params[P_COARSE_SIGMA],
                int(params[P_COARSE_ITERATIONS]),
                params[P_MAX_STEP_XY],
                params[P_MAX_STEP_YAW],
                params[P_COARSE_TOL],
                int(params[P_COARSE_STRIDE]),
                params[P_COARSE_LINES] > 0.0,
                prior,
                info,
            )
        if fine_iterations > 0:
            _gauss_newton(
                tiles,
                table,
                tx0,
                ty0,
                shift,
                pose,
                points,
                dirs,
                res,
                fullness,
                1,
                params[P_FINE_SIGMA],
                fine_iterations,
                params[P_MAX_STEP_XY],
                params[P_MAX_STEP_YAW],
                params[P_FINE_TOL],
                1,
                params[P_FINE_LINES] > 0.0,
                prior,
                info,
            )
        lik, matched = pose_loglik(tiles, table, tx0, ty0, shift, pose, points, dirs, params)
        out_poses[p, :] = pose
        out_info[p, :, :] = info
        out_loglik[p] = lik
        out_matched[p] = matched


@kernel
def match_information(
    tiles: npt.NDArray[np.float32],
    table: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    pose: FloatArray,
    points: FloatArray,
    dirs: FloatArray,
    params: FloatArray,
    out: FloatArray,
) -> int:
    """How well the walls around the endpoints constrain ``pose``: ``out`` (3x3, map frame,
    per m^2 of residual) is the Gauss-Newton information of a point-to-line fit at ``pose``.

    Each endpoint's wall points (the mean endpoints of the occupied cells of its 5x5 window,
    ``STRUCTURE_RADIUS``) have a mean and a scatter with eigenvalues ``l1 >= l2``; the
    endpoint adds ``J^T M J`` (``J`` the Jacobian of the endpoint in the pose) with ``M = n
    n^T``, ``n`` the wall's normal (the scatter's minor axis): a wall constrains only its
    normal, as in a point-to-plane degeneracy analysis (J. Zhang, M. Kaess, S. Singh, "On
    degeneracy of optimization-based state estimation problems", ICRA 2016); a lone wall
    point (``l1 <= (res / 4)^2``) or a round scatter constrains both directions (``M = I``).
    Unlike the point-to-point fit's own information, this one is (near) singular along a
    featureless corridor.
    Returns the number of endpoints with a wall point.  ``dirs`` is not used (the matcher's
    arguments, so that the filter calls both alike).
    """
    res = params[P_RES]
    fullness = params[P_FULLNESS]
    line_spread2 = (0.25 * res) ** 2
    walls = np.empty(((2 * STRUCTURE_RADIUS + 1) ** 2, 2))
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.0
    used = 0
    for k in range(points.shape[0]):
        rx = c * points[k, 0] - s * points[k, 1]
        ry = s * points[k, 0] + c * points[k, 1]
        ex = pose[0] + rx
        ey = pose[1] + ry
        cx = math.floor(ex / res)
        cy = math.floor(ey / res)
        # the occupied cells of the window, without GMapping's free-cell test (the wall's
        # shape, not its side): a "cell one step back" outside every map skips that test
        n_walls = _wall_points(
            tiles, table, tx0, ty0, shift, res, fullness, cx, cy,
            NO_FREE_CELL_TEST, NO_FREE_CELL_TEST, STRUCTURE_RADIUS, walls,
        )  # fmt: skip
        if n_walls == 0:
            continue
        used += 1
        sx = 0.0
        sy = 0.0
        for iw in range(n_walls):
            sx += walls[iw, 0]
            sy += walls[iw, 1]
        mx = sx / n_walls
        my = sy / n_walls
        cxx = 0.0
        cxy = 0.0
        cyy = 0.0
        for iw in range(n_walls):
            qx = walls[iw, 0] - mx
            qy = walls[iw, 1] - my
            cxx += qx * qx
            cxy += qx * qy
            cyy += qy * qy
        cxx /= n_walls
        cxy /= n_walls
        cyy /= n_walls
        half = 0.5 * (cxx + cyy)
        root = math.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
        l1 = half + root
        if l1 <= line_spread2:
            m00 = 1.0
            m01 = 0.0
            m11 = 1.0
        elif root > 0.0:
            # the projector on the normal (minor axis), (l1 I - C) / (l1 - l2)
            m00 = (l1 - cxx) / (2.0 * root)
            m01 = -cxy / (2.0 * root)
            m11 = (l1 - cyy) / (2.0 * root)
        else:
            # a round scatter (a corner, a post): both directions
            m00 = 1.0
            m01 = 0.0
            m11 = 1.0
        # J = [[1, 0, -ry], [0, 1, rx]]; J^T M J
        a2 = -ry * m00 + rx * m01
        b2 = -ry * m01 + rx * m11
        out[0, 0] += m00
        out[0, 1] += m01
        out[1, 1] += m11
        out[0, 2] += a2
        out[1, 2] += b2
        out[2, 2] += -ry * a2 + rx * b2
    out[1, 0] = out[0, 1]
    out[2, 0] = out[0, 2]
    out[2, 1] = out[1, 2]
    return used


@kernel
def capture_search(
    tiles: npt.NDArray[np.float32],
    table: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    pose: FloatArray,
    points: FloatArray,
    dirs: FloatArray,
    params: FloatArray,
    radius_m: float,
    step_m: float,
    yaw_rad: float,
    yaw_step_rad: float,
    out_pose: FloatArray,
) -> float:
    """Exhaustive search of :func:`pose_loglik` on a grid of poses around ``pose``.

    The grid is ``pose + (i step_m, j step_m, k yaw_step_rad)`` for ``|i|, |j| <=
    floor(radius_m / step_m)``, ``|k| <= floor(yaw_rad / yaw_step_rad)`` (map frame).  Writes
    the best pose to ``out_pose`` and returns its log-likelihood; ``pose`` itself is scored
    first and only a strictly better pose replaces it (then yaw, x, y in increasing order).
    A pose is abandoned as soon as its partial sum falls to the best so far (exact: every
    endpoint's term is <= 0).
    """
    kxy = math.floor(radius_m / step_m + 1e-9)
    kt = math.floor(yaw_rad / yaw_step_rad + 1e-9) if yaw_step_rad > 0.0 else 0
    trial = np.empty(3)
    walls = np.empty((9, 2))
    out_pose[:] = pose
    best, _ = pose_loglik(tiles, table, tx0, ty0, shift, pose, points, dirs, params)
    for k in range(-kt, kt + 1):
        trial[2] = pose[2] + k * yaw_step_rad
        for i in range(-kxy, kxy + 1):
            trial[0] = pose[0] + i * step_m
            for j in range(-kxy, kxy + 1):
                trial[1] = pose[1] + j * step_m
                lik, _ = _loglik_bounded(
                    tiles, table, tx0, ty0, shift, trial, points, dirs, params, best, walls
                )
                if lik > best:
                    best = lik
                    out_pose[:] = trial
    return best


# -- map update ---------------------------------------------------------------------------------


@kernel
def _writable_tile(
    tiles: npt.NDArray[np.float32],
    refcount: npt.NDArray[np.int32],
    free_stack: npt.NDArray[np.int32],
    free_top: IntArray,
    table: npt.NDArray[np.int32],
    i: int,
    j: int,
) -> int:
    """Tile number at table (i, j) that this particle may write: allocate or copy on write."""
    t = int(table[i, j])
    if t >= 0 and refcount[t] == 1:
        return t
    top = free_top[0] - 1
    n = int(free_stack[top])
    free_top[0] = top
    if t < 0:
        tiles[n, :, :, :] = 0.0
    else:
        tiles[n, :, :, :] = tiles[t, :, :, :]
        refcount[t] -= 1
    refcount[n] = 1
    table[i, j] = n
    return n


@kernel
def _is_wall(
    tiles: npt.NDArray[np.float32],
    table: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    x: int,
    y: int,
) -> bool:
    """Cell (x, y) of this grid has hits > ``NO_RETURN_STOP`` x visits (no-return rays stop)."""
    i = (y >> shift) - ty0
    j = (x >> shift) - tx0
    if i < 0 or j < 0 or i >= table.shape[0] or j >= table.shape[1]:
        return False
    t = table[i, j]
    if t < 0:
        return False
    mask = (1 << shift) - 1
    h = tiles[t, HITS, y & mask, x & mask]
    return h > 0.0 and h > NO_RETURN_STOP * tiles[t, VISITS, y & mask, x & mask]


@kernel
def integrate_scans(
    tiles: npt.NDArray[np.float32],
    refcount: npt.NDArray[np.int32],
    free_stack: npt.NDArray[np.int32],
    free_top: IntArray,
    tables: npt.NDArray[np.int32],
    tx0: int,
    ty0: int,
    shift: int,
    res: float,
    poses: FloatArray,
    origin: FloatArray,
    ends: FloatArray,
    is_hit: npt.NDArray[np.uint8],
    p_start: int,
) -> int:
    """Ray-trace the scan into the grid of every particle from ``p_start`` on.

    ``origin`` (2,) is the laser in the base frame, ``ends`` (n, 2) the beam ends in the base
    frame; a beam with ``is_hit == BEAM_HIT`` marks its end cell hit (and adds the endpoint to
    the cell's sum), every other cell on its Bresenham line gets a visit; a ``BEAM_FREE`` beam
    (a hit beyond the usable range) only visits, its end cell included.  A ``BEAM_NO_RETURN``
    beam adds ``NO_RETURN_VISIT`` to each cell and stops before the first cell of the
    particle's grid that is occupied (hits > ``NO_RETURN_STOP`` x visits), or before a
    diagonal step that passes between two cells of which one is occupied.  Tiles are made
    private (copy-on-write) as they are first written.  Before a particle is started the kernel
    checks that the free stack holds as many tiles as the bounding box of its scan; if not it
    returns that particle's index (the caller grows the pool and calls again); else it returns
    ``poses.shape[0]``.
    """
    T = 1 << shift
    mask = T - 1
    nty = tables.shape[1]
    ntx = tables.shape[2]
    for p in range(p_start, poses.shape[0]):
        c = math.cos(poses[p, 2])
        s = math.sin(poses[p, 2])
        sx = poses[p, 0] + c * origin[0] - s * origin[1]
        sy = poses[p, 1] + s * origin[0] + c * origin[1]
        x0c = math.floor(sx / res)
        y0c = math.floor(sy / res)
        lo_x = x0c
        hi_x = x0c
        lo_y = y0c
        hi_y = y0c
        for k in range(ends.shape[0]):
            cx = math.floor((poses[p, 0] + c * ends[k, 0] - s * ends[k, 1]) / res)
            cy = math.floor((poses[p, 1] + s * ends[k, 0] + c * ends[k, 1]) / res)
            lo_x = min(lo_x, cx)
            hi_x = max(hi_x, cx)
            lo_y = min(lo_y, cy)
            hi_y = max(hi_y, cy)
        need = ((hi_x >> shift) - (lo_x >> shift) + 1) * ((hi_y >> shift) - (lo_y >> shift) + 1)
        if free_top[0] < need:
            return p
        table = tables[p]
        for k in range(ends.shape[0]):
            ex = poses[p, 0] + c * ends[k, 0] - s * ends[k, 1]
            ey = poses[p, 1] + s * ends[k, 0] + c * ends[k, 1]
            x1 = math.floor(ex / res)
            y1 = math.floor(ey / res)
            code = is_hit[k]
            hit = code == BEAM_HIT
            weak = code == BEAM_NO_RETURN
            visit = NO_RETURN_VISIT if weak else 1.0
            # Bresenham from (x0c, y0c) to (x1, y1)
            x = x0c
            y = y0c
            ddx = abs(x1 - x0c)
            ddy = -abs(y1 - y0c)
            stx = 1 if x1 > x0c else -1
            sty = 1 if y1 > y0c else -1
            err = ddx + ddy
            last_i = -1
            last_j = -1
            tile = -1
            while True:
                at_end = x == x1 and y == y1
                i = (y >> shift) - ty0
                j = (x >> shift) - tx0
                if 0 <= i < nty and 0 <= j < ntx:
                    r = y & mask
                    q = x & mask
                    if weak and _is_wall(tiles, table, tx0, ty0, shift, x, y):
                        break
                    if i != last_i or j != last_j:
                        tile = _writable_tile(tiles, refcount, free_stack, free_top, table, i, j)
                        last_i = i
                        last_j = j
                    tiles[tile, VISITS, r, q] += visit
                    if at_end and hit:
                        tiles[tile, HITS, r, q] += 1.0
                        tiles[tile, SUM_DX, r, q] += ex - x * res
                        tiles[tile, SUM_DY, r, q] += ey - y * res
                if at_end:
                    break
                e2 = 2 * err
                if (
                    weak
                    and e2 >= ddy
                    and e2 <= ddx
                    and (
                        _is_wall(tiles, table, tx0, ty0, shift, x + stx, y)
                        or _is_wall(tiles, table, tx0, ty0, shift, x, y + sty)
                    )
                ):
                    break  # a diagonal step between two wall cells: no slipping through
                if e2 >= ddy:
                    err += ddy
                    x += stx
                if e2 <= ddx:
                    err += ddx
                    y += sty
    return poses.shape[0]


# -- resampling ---------------------------------------------------------------------------------


@kernel
def low_variance_indices(weights: FloatArray, n_out: int, u0: float) -> IntArray:
    """Low-variance (systematic) resampling: ``n_out`` ancestor indices for ``weights``.

    ``weights`` must be normalised; ``u0`` is uniform in [0, 1) (drawn by the caller).  Thrun,
    Burgard, Fox, "Probabilistic Robotics", table 4.4.
    """
    out = np.empty(n_out, dtype=np.int64)
    step = 1.0 / n_out
    u = u0 * step
    i = 0
    acc = weights[0]
    last = weights.shape[0] - 1
    for m in range(n_out):
        target = u + m * step
        while target >= acc and i < last:
            i += 1
            acc += weights[i]
        out[m] = i
    return out


# -- loop closure: branch and bound -------------------------------------------------------------


@kernel
def bnb_search(
    levels: npt.NDArray[np.float32],
    px: npt.NDArray[np.int32],
    py: npt.NDArray[np.int32],
    width: int,
    min_score: float,
    exclude: FloatArray,
    out: FloatArray,
) -> float:
    """Branch-and-bound correlative search over precomputed max-grids (Hess et al., "Real-Time
    Loop Closure in 2D LIDAR SLAM", ICRA 2016).

    ``levels[h, r, c]`` is the maximum of ``levels[0]`` over rows ``r .. r + 2^h - 1`` and
    columns ``c .. c + 2^h - 1``.  ``px[k, p]``, ``py[k, p]`` are the cells of point ``p``
    rotated by the ``k``-th heading at offset (0, 0); a candidate ``(k, dx, dy)`` with
    ``0 <= dx, dy < width`` scores ``sum_p levels[0, py + dy, px + dx] / n_points``.  The
    grid must hold every ``py + dy + 2^h - 1``, ``px + dx + 2^h - 1`` (the caller pads it).
    ``exclude`` = ``(k, dx, dy, k_radius, xy_radius)``: candidates with ``|k - k0| <=
    k_radius`` and ``|dx - dx0|, |dy - dy0| <= xy_radius`` are not taken (``xy_radius < 0``:
    none) - the second best distinct peak.  Writes ``(score, k, dx, dy)`` to ``out`` and
    returns the score; ``-1`` when no candidate scores above ``min_score``.
    """
    n_yaw = px.shape[0]
    n_pts = px.shape[1]
    top = levels.shape[0] - 1
    step_top = 1 << top
    n_side = (width + step_top - 1) // step_top
    n_top = n_yaw * n_side * n_side
    cap = n_top + 4 * (top + 1) + 4
    st_h = np.empty(cap, dtype=np.int64)
    st_k = np.empty(cap, dtype=np.int64)
    st_x = np.empty(cap, dtype=np.int64)
    st_y = np.empty(cap, dtype=np.int64)
    st_s = np.empty(cap, dtype=np.float64)
    scores = np.empty(n_top, dtype=np.float64)
    ks = np.empty(n_top, dtype=np.int64)
    xs = np.empty(n_top, dtype=np.int64)
    ys = np.empty(n_top, dtype=np.int64)
    inv = 1.0 / max(n_pts, 1)
    m = 0
    for k in range(n_yaw):
        for ix in range(n_side):
            for iy in range(n_side):
                dx = ix * step_top
                dy = iy * step_top
                acc = 0.0
                for p in range(n_pts):
                    acc += levels[top, py[k, p] + dy, px[k, p] + dx]
                scores[m] = acc * inv
                ks[m] = k
                xs[m] = dx
                ys[m] = dy
                m += 1
    order = np.argsort(scores, kind="mergesort")
    n = 0
    for q in range(n_top):  # ascending: the best is on top of the stack
        i = order[q]
        st_h[n] = top
        st_k[n] = ks[i]
        st_x[n] = xs[i]
        st_y[n] = ys[i]
        st_s[n] = scores[i]
        n += 1
    best = min_score
    out[0] = -1.0
    out[1] = 0.0
    out[2] = 0.0
    out[3] = 0.0
    ek = exclude[0]
    ex = exclude[1]
    ey = exclude[2]
    ekr = exclude[3]
    exr = exclude[4]
    child_s = np.empty(4, dtype=np.float64)
    child_x = np.empty(4, dtype=np.int64)
    child_y = np.empty(4, dtype=np.int64)
    while n > 0:
        n -= 1
        h = st_h[n]
        k = st_k[n]
        x = st_x[n]
        y = st_y[n]
        s = st_s[n]
        if s <= best:
            continue
        if h == 0:
            if exr >= 0.0 and abs(k - ek) <= ekr and abs(x - ex) <= exr and abs(y - ey) <= exr:
                continue
            best = s
            out[0] = s
            out[1] = k
            out[2] = x
            out[3] = y
            continue
        half = 1 << (h - 1)
        c = 0
        for a in range(2):
            for b in range(2):
                cx = x + a * half
                cy = y + b * half
                if cx >= width or cy >= width:
                    continue
                acc = 0.0
                for p in range(n_pts):
                    acc += levels[h - 1, py[k, p] + cy, px[k, p] + cx]
                acc *= inv
                if acc > best:
                    child_s[c] = acc
                    child_x[c] = cx
                    child_y[c] = cy
                    c += 1
        # push in ascending order of score (insertion sort of at most four)
        for i in range(1, c):
            j = i
            while j > 0 and child_s[j - 1] > child_s[j]:
                child_s[j - 1], child_s[j] = child_s[j], child_s[j - 1]
                child_x[j - 1], child_x[j] = child_x[j], child_x[j - 1]
                child_y[j - 1], child_y[j] = child_y[j], child_y[j - 1]
                j -= 1
        for i in range(c):
            st_h[n] = h - 1
            st_k[n] = k
            st_x[n] = child_x[i]
            st_y[n] = child_y[i]
            st_s[n] = child_s[i]
            n += 1
    return out[0]


# -- pure-Python twins --------------------------------------------------------------------------


def _cell_py(
    tiles: np.ndarray, table: np.ndarray, tx0: int, ty0: int, t_cells: int, cx: int, cy: int
) -> np.ndarray | None:
    ti, r = divmod(cy, t_cells)
    tj, q = divmod(cx, t_cells)
    i, j = ti - ty0, tj - tx0
    if not (0 <= i < table.shape[0] and 0 <= j < table.shape[1]) or table[i, j] < 0:
        return None
    return tiles[table[i, j], :, r, q]


def _occ_py(
    tiles: np.ndarray, table: np.ndarray, tx0: int, ty0: int, t: int, cx: int, cy: int
) -> float:
    cell = _cell_py(tiles, table, tx0, ty0, t, cx, cy)
    if cell is None or cell[VISITS] <= 0:
        return -1.0
    return float(cell[HITS] / cell[VISITS])


def _wall_points_py(
    tiles: np.ndarray,
    table: np.ndarray,
    tx0: int,
    ty0: int,
    shift: int,
    res: float,
    fullness: float,
    cx: int,
    cy: int,
    fx: int,
    fy: int,
    radius: int,
) -> list[tuple[float, float]]:
    """Twin of :func:`_wall_points`: the list of wall points."""
    t = 1 << shift
    walls = []
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            cell = _cell_py(tiles, table, tx0, ty0, t, cx + dx, cy + dy)
            if cell is None or cell[VISITS] <= 0 or cell[HITS] <= 0:
                continue
            if cell[HITS] <= fullness * cell[VISITS]:
                continue
            if _occ_py(tiles, table, tx0, ty0, t, fx + dx, fy + dy) >= fullness:
                continue
            walls.append(
                (
                    (cx + dx) * res + float(cell[SUM_DX] / cell[HITS]),
                    (cy + dy) * res + float(cell[SUM_DY] / cell[HITS]),
                )
            )
    return walls


def _walls_py(
    tiles: np.ndarray,
    table: np.ndarray,
    tx0: int,
    ty0: int,
    shift: int,
    res: float,
    fullness: float,
    e: np.ndarray,
    u: np.ndarray,
    radius: int,
) -> list[tuple[float, float]]:
    cx, cy = math.floor(e[0] / res), math.floor(e[1] / res)
    fx, fy = math.floor((e[0] - u[0] * res) / res), math.floor((e[1] - u[1] * res) / res)
    return _wall_points_py(tiles, table, tx0, ty0, shift, res, fullness, cx, cy, fx, fy, radius)


def _turn(yaw: float, v: np.ndarray) -> np.ndarray:
    """``v`` rotated by ``yaw``, with the kernels' operation order (same rounding)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def pose_loglik_py(
    tiles: np.ndarray,
    table: np.ndarray,
    tx0: int,
    ty0: int,
    shift: int,
    pose: np.ndarray,
    points: np.ndarray,
    dirs: np.ndarray,
    params: np.ndarray,
) -> tuple[float, int]:
    """Twin of :func:`pose_loglik`."""
    res, fullness = params[P_RES], params[P_FULLNESS]
    null2 = params[P_LIK_NULL] ** 2
    total, matched = 0.0, 0
    for p, d in zip(points, dirs):
        r = _turn(pose[2], p)
        e = np.array([pose[0] + r[0], pose[1] + r[1]])
        walls = _walls_py(tiles, table, tx0, ty0, shift, res, fullness, e, _turn(pose[2], d), 1)
        dists = [(e[0] - mx) ** 2 + (e[1] - my) ** 2 for mx, my in walls]
        # a wall point of a corrupted cell (NaN mean endpoint) is no match
        d2 = min([v for v in dists if not math.isnan(v)], default=null2)
        d2 = min(d2, null2)
        matched += d2 < null2
        total -= d2 / (2.0 * params[P_LIK_SIGMA] ** 2)
    return total, matched


def _gauss_newton_py(
    tiles: np.ndarray,
    table: np.ndarray,
    tx0: int,
    ty0: int,
    shift: int,
    pose: np.ndarray,
    points: np.ndarray,
    dirs: np.ndarray,
    params: np.ndarray,
    radius: int,
    sigma: float,
    iterations: int,
    tolerance: float,
    stride: int,
    lines: bool,
    start: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, int]:
    res, fullness = params[P_RES], params[P_FULLNESS]
    w_prior = np.array([params[P_PRIOR_XY], params[P_PRIOR_XY], params[P_PRIOR_YAW]])
    info = np.zeros((3, 3))
    used = 0
    for _ in range(iterations):
        h = np.zeros((3, 3))
        b = np.zeros(3)
        used = 0
        for p, d in zip(points[::stride], dirs[::stride]):
            r = _turn(pose[2], p)
            e = np.array([pose[0] + r[0], pose[1] + r[1]])
            u = _turn(pose[2], d)
            walls = np.array(
                _walls_py(tiles, table, tx0, ty0, shift, res, fullness, e, u, radius)
            ).reshape(-1, 2)
            g = np.exp(-np.sum((e - walls) ** 2, axis=1) / (2.0 * sigma * sigma))
            keep = g >= 1e-6
            walls, g = walls[keep], g[keep]
            if g.size == 0:
                continue
            used += 1
            mean = (g[:, None] * walls).sum(axis=0) / g.sum()
            cov = (g[:, None, None] * np.einsum("ki,kj->kij", walls, walls)).sum(axis=0) / g.sum()
            cov -= np.outer(mean, mean)
            q = e - mean
            jac = np.array([[1.0, 0.0, -r[1]], [0.0, 1.0, r[0]]])
            if lines and np.trace(cov) > (0.25 * res) ** 2:
                _evals, evecs = np.linalg.eigh(cov)
                normal = evecs[:, 0]
                dist = float(normal @ q)
                w = math.exp(-dist * dist / (2.0 * sigma * sigma))
                row = normal @ jac
                h += w * np.outer(row, row)
                b += w * row * dist
            else:
                w = math.exp(-(q @ q) / (2.0 * sigma * sigma))
                h += w * jac.T @ jac
                b += w * jac.T @ q
        info = h / sigma**2
        if used == 0:
            break
        h = info + np.diag(w_prior)
        b = b / sigma**2 + w_prior * (pose - start)
        h = h + np.diag(1e-3 * np.diag(h) + 1e-9)
        step = -np.linalg.solve(h, b)
        n_xy = math.hypot(step[0], step[1])
        if n_xy > params[P_MAX_STEP_XY]:
            step[:2] *= params[P_MAX_STEP_XY] / n_xy
        step[2] = float(np.clip(step[2], -params[P_MAX_STEP_YAW], params[P_MAX_STEP_YAW]))
        pose = pose + step
        if n_xy < tolerance and abs(step[2]) < tolerance:
            break
    return pose, info, used


def match_particles_py(
    tiles: np.ndarray,
    tables: np.ndarray,
    tx0: int,
    ty0: int,
    shift: int,
    start_poses: np.ndarray,
    points: np.ndarray,
    dirs: np.ndarray,
    params: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Twin of :func:`match_particles` for all particles: (poses, info, loglik, matched)."""
    n = start_poses.shape[0]
    poses, infos = np.zeros((n, 3)), np.zeros((n, 3, 3))
    lik, matched = np.zeros(n), np.zeros(n, dtype=np.int64)
    for p in range(n):
        start = np.array(start_poses[p], dtype=np.float64)
        fine = (1, params[P_FINE_SIGMA])
        pose, info, used = _gauss_newton_py(
            tiles, tables[p], tx0, ty0, shift, start, points, dirs, params, *fine, 1,
            params[P_FINE_TOL], 1, params[P_FINE_LINES] > 0.0, start,
        )  # fmt: skip
        fine_iterations = int(params[P_ITERATIONS]) - 1
        if used < params[P_COARSE_TRIGGER] * points.shape[0]:
            fine_iterations += 1
            pose, info, _ = _gauss_newton_py(
                tiles, tables[p], tx0, ty0, shift, start, points, dirs, params,
                int(params[P_COARSE_RADIUS]), params[P_COARSE_SIGMA],
                int(params[P_COARSE_ITERATIONS]), params[P_COARSE_TOL],
                int(params[P_COARSE_STRIDE]), params[P_COARSE_LINES] > 0.0, start,
            )  # fmt: skip
        if fine_iterations > 0:
            pose, info, _ = _gauss_newton_py(
                tiles, tables[p], tx0, ty0, shift, pose, points, dirs, params, *fine,
                fine_iterations, params[P_FINE_TOL], 1, params[P_FINE_LINES] > 0.0, start,
            )  # fmt: skip
        poses[p], infos[p] = pose, info
        lik[p], matched[p] = pose_loglik_py(
            tiles, tables[p], tx0, ty0, shift, pose, points, dirs, params
        )
    return poses, infos, lik, matched


def match_information_py(
    tiles: np.ndarray,
    table: np.ndarray,
    tx0: int,
    ty0: int,
    shift: int,
    pose: np.ndarray,
    points: np.ndarray,
    dirs: np.ndarray,
    params: np.ndarray,
) -> tuple[np.ndarray, int]:
    """Twin of :func:`match_information`: (information 3x3, endpoints with a wall point)."""
    res, fullness = params[P_RES], params[P_FULLNESS]
    info = np.zeros((3, 3))
    used = 0
    for p in points:
        r = _turn(pose[2], p)
        e = np.array([pose[0] + r[0], pose[1] + r[1]])
        cx, cy = math.floor(e[0] / res), math.floor(e[1] / res)
        walls_list = []
        for dy in range(-STRUCTURE_RADIUS, STRUCTURE_RADIUS + 1):
            for dx in range(-STRUCTURE_RADIUS, STRUCTURE_RADIUS + 1):
                cell = _cell_py(tiles, table, tx0, ty0, 1 << shift, cx + dx, cy + dy)
                if cell is None or cell[VISITS] <= 0 or cell[HITS] <= fullness * cell[VISITS]:
                    continue
                if cell[HITS] <= 0:
                    continue
                walls_list.append(
                    (
                        (cx + dx) * res + float(cell[SUM_DX] / cell[HITS]),
                        (cy + dy) * res + float(cell[SUM_DY] / cell[HITS]),
                    )
                )
        walls = np.array(walls_list).reshape(-1, 2)
        if walls.shape[0] == 0:
            continue
        used += 1
        q = walls - walls.mean(axis=0)
        evals, evecs = np.linalg.eigh(q.T @ q / walls.shape[0])
        if evals[1] <= (0.25 * res) ** 2 or evals[1] - evals[0] <= 0.0:
            m = np.eye(2)
        else:
            m = np.outer(evecs[:, 0], evecs[:, 0])
        jac = np.array([[1.0, 0.0, -r[1]], [0.0, 1.0, r[0]]])
        info += jac.T @ m @ jac
    return info, used


def capture_search_py(
    tiles: np.ndarray,
    table: np.ndarray,
    tx0: int,
    ty0: int,
    shift: int,
    pose: np.ndarray,
    points: np.ndarray,
    dirs: np.ndarray,
    params: np.ndarray,
    radius_m: float,
    step_m: float,
    yaw_rad: float,
    yaw_step_rad: float,
) -> tuple[np.ndarray, float]:
    """Twin of :func:`capture_search`: ``(best pose, its log-likelihood)``."""
    kxy = math.floor(radius_m / step_m + 1e-9)
    kt = math.floor(yaw_rad / yaw_step_rad + 1e-9) if yaw_step_rad > 0.0 else 0
    args = (points, dirs, params)
    best_pose = np.array(pose, dtype=np.float64)
    best = pose_loglik_py(tiles, table, tx0, ty0, shift, best_pose, *args)[0]
    for k in range(-kt, kt + 1):
        for i in range(-kxy, kxy + 1):
            for j in range(-kxy, kxy + 1):
                trial = np.array(
                    [pose[0] + i * step_m, pose[1] + j * step_m, pose[2] + k * yaw_step_rad]
                )
                lik = pose_loglik_py(tiles, table, tx0, ty0, shift, trial, *args)[0]
                if lik > best:
                    best, best_pose = lik, trial
    return best_pose, float(best)


def bresenham_py(x0: int, y0: int, x1: int, y1: int) -> list[tuple[int, int]]:
    """The cells of the line (x0, y0) -> (x1, y1), both ends included (plain Bresenham)."""
    cells = []
    dx, dy = abs(x1 - x0), -abs(y1 - y0)
    sx, sy = (1 if x1 > x0 else -1), (1 if y1 > y0 else -1)
    err = dx + dy
    while True:
        cells.append((x0, y0))
        if (x0, y0) == (x1, y1):
            return cells
        e2 = 2 * err
        if e2 >= dy:
            err += dy
            x0 += sx
        if e2 <= dx:
            err += dx
            y0 += sy


def integrate_dense_py(
    dense: np.ndarray,
    cx0: int,
    cy0: int,
    res: float,
    pose: np.ndarray,
    origin: np.ndarray,
    ends: np.ndarray,
    is_hit: np.ndarray,
) -> None:
    """Twin of :func:`integrate_scans` for one particle on a dense grid ``dense[y, x, ch]``
    whose cell (0, 0) is global cell (cx0, cy0)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])

    def to_map(v: np.ndarray) -> tuple[float, float]:
        return (pose[0] + c * v[0] - s * v[1], pose[1] + s * v[0] + c * v[1])

    def wall(x: int, y: int) -> bool:
        i, j = y - cy0, x - cx0
        if not (0 <= i < dense.shape[0] and 0 <= j < dense.shape[1]):
            return False
        h = dense[i, j, HITS]
        return bool(h > 0 and h > NO_RETURN_STOP * dense[i, j, VISITS])

    sx, sy = to_map(origin)
    x0, y0 = math.floor(sx / res), math.floor(sy / res)
    for end, code in zip(ends, is_hit):
        e = to_map(end)
        x1, y1 = math.floor(e[0] / res), math.floor(e[1] / res)
        hit, weak = code == BEAM_HIT, code == BEAM_NO_RETURN
        line = bresenham_py(x0, y0, x1, y1)
        for k, (x, y) in enumerate(line):
            if weak and k > 0:
                px, py = line[k - 1]
                if px != x and py != y and (wall(x, py) or wall(px, y)):
                    break
            i, j = y - cy0, x - cx0
            if not (0 <= i < dense.shape[0] and 0 <= j < dense.shape[1]):
                continue
            if weak and wall(x, y):
                break
            dense[i, j, VISITS] += NO_RETURN_VISIT if weak else 1.0
            if hit and (x, y) == (x1, y1):
                dense[i, j, HITS] += 1
                dense[i, j, SUM_DX] += e[0] - x * res
                dense[i, j, SUM_DY] += e[1] - y * res


def low_variance_indices_py(weights: np.ndarray, n_out: int, u0: float) -> np.ndarray:
    """Twin of :func:`low_variance_indices` (cumulative sum + binary search)."""
    cum = np.cumsum(weights)
    targets = (u0 + np.arange(n_out)) / n_out
    idx = np.searchsorted(cum, targets, side="right")
    return np.minimum(idx, len(weights) - 1).astype(np.int64)


def bnb_search_py(
    levels: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    width: int,
    min_score: float,
    exclude: np.ndarray,
) -> tuple[float, int, int, int]:
    """Twin of :func:`bnb_search`: every candidate scored on ``levels[0]`` (brute force).
    Returns ``(score, k, dx, dy)``; ties keep the first in ``(k, dx, dy)`` order."""
    best = (-1.0, 0, 0, 0)
    top_score = float(min_score)
    n_pts = px.shape[1]
    for k in range(px.shape[0]):
        for dx in range(width):
            for dy in range(width):
                if exclude[4] >= 0 and (
                    abs(k - exclude[0]) <= exclude[3]
                    and abs(dx - exclude[1]) <= exclude[4]
                    and abs(dy - exclude[2]) <= exclude[4]
                ):
                    continue
                acc = 0.0
                for p in range(n_pts):
                    acc += float(levels[0, py[k, p] + dy, px[k, p] + dx])
                score = acc * (1.0 / max(n_pts, 1))
                if score > top_score:
                    top_score = score
                    best = (score, k, dx, dy)
    return best
