"""The reference trajectory: where the car was, from the measurements alone (never truth.csv).

With a world (``world.json`` or ``--world``) every scan is *localised* against the walls:

1. **Prediction.**  Dead reckoning (:func:`dead_reckoning`: gyro minus the drive's first
   standstill mean, Hall pulse distance, direction from the reverse bit) carries the previous
   scan's pose to the next scan's time; the first scan starts at ``world.start_pose`` refined
   by a grid search (+-0.4 m, +-20 deg).
2. **Scan model.**  Bin k of a scan whose header tick is ``T`` was measured at
   ``tau + skew * k * period / n`` with ``tau = T - latency``; the car's motion between
   ``tau`` and the bin's time comes from dead reckoning, its positions smoothed over 0.1 s
   (only matters with ``motion_skew``).  Its end point is
   ``P (+) motion_k (+) mount (+) (r_k - range_bias) * (cos, sin)(k 2 pi / n + yaw_offset)``.
   The lidar parameters (:class:`LidarParams`) are those of the model being tested: the
   lidar effects are fitted *with* the localisation by calling :func:`localise` with
   candidate parameters.
3. **Gauss-Newton** on the point-to-wall distances (nearest wall segment of each end point,
   exact point-to-segment distance), each weighted by the model's range noise
   (``max(0.01 r, 5 mm)``), end points farther than 0.25 m from any wall ignored; up to 8
   iterations, each step with a weak prior on the predicted pose (``PRIOR_SD``: an unpinned
   direction stays at the prediction).  The pose ``P`` is the car's rear-axle pose at
   ``tau``.  A scan with fewer than 40 matched bins, a normalised residual above 4, or a
   position standard deviation above 1.5 cm (a featureless corridor: the walls do not pin
   the pose) is flagged ``ok = False`` and not used.
4. **Between scans** the 100 Hz pose at each odometry time is the dead-reckoned motion from the
   scan before, blended linearly in time with the dead-reckoned motion back from the scan
   after (so the reference goes through every localised pose and follows the odometry's shape
   in between).

The reference yaw rate and speed the signal comparisons use are taken over scan intervals
(:meth:`Reference.intervals`): the change of the localised pose between two good scans, which
depends on no odometry sensor at all.

Without any world the trajectory is the SLAM filter's (:mod:`carslam.mapping.filter`, the
best particle's path) and ``source`` is ``"slam"``: in the SLAM map's own frame, with the
lidar's own errors inside it, so the lidar effects cannot be checked from it (the report says
so).

Accuracy (tests/calibrate/test_reference.py, simulator drives against their truth): see
docs/calibrate.md, "Reference accuracy".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam import transform
from carslam.calibrate.drive import Drive
from carslam.errors import CarslamError

FloatArray = npt.NDArray[np.float64]

MAX_MATCH_M = 0.25  #: an end point farther than this from every wall is not used
MIN_POINTS = 40  #: fewer matched bins: the scan is not localised
RANGE_SIGMA_FLOOR_M = 0.005
GN_ITERATIONS = 8
#: a scan whose position is less certain than this (a featureless corridor) is not used
MAX_POSITION_SD_M = 0.015
#: the prior on a scan's predicted pose in the Gauss-Newton steps (x, y, yaw): weak next to
#: what walls say (mm), it keeps an unpinned direction at the prediction
PRIOR_SD = (0.3, 0.3, math.radians(5.0))
#: the SLAM reference's uncertainty per scan (its errors are not known per scan; they are
#: correlated along the path, and a few % of scale over a window is common)
SLAM_POSITION_SD_M = 0.05
SLAM_YAW_SD_DEG = 1.0


class ReferenceError(CarslamError):
    """No reference trajectory can be made (no scans, no world and no SLAM result)."""


@dataclass(frozen=True)
class LidarParams:
    """The lidar terms the localiser models (those of the model being tested)."""

    yaw_offset_rad: float = 0.0
    range_bias_m: float = 0.0
    latency_s: float = 0.0
    motion_skew: bool = False

    @classmethod
    def from_model(cls, model: Any) -> LidarParams:
        """The lidar terms of a :class:`carslam.sim.model.CarModel`."""
        t = model.terms()
        return cls(
            t.lidar_yaw_offset_rad, t.lidar_range_bias_m, t.lidar_latency_s, t.lidar_motion_skew
        )


# ---------------------------------------------------------------------------------------------
# dead reckoning


def standstill_mask(drive: Drive, hold_s: float = 0.5) -> npt.NDArray[np.bool_]:
    """Samples inside a standstill: no Hall pulse on either wheel within ``hold_s`` on both
    sides (the car cannot be turning: a car does not rotate in place).  wheel_speed is not
    used: at standstill it reads 1-2 cm/s a third of the time (its noise, truncated)."""
    moving = (drive.dpulses_left != 0) | (drive.dpulses_right != 0)
    t = drive.t_s
    idx = np.flatnonzero(moving)
    if idx.size == 0:
        return np.ones(t.size, dtype=bool)
    tm = t[idx]
    j = np.searchsorted(tm, t)
    prev = np.where(j > 0, tm[np.maximum(j - 1, 0)], -np.inf)
    nxt = np.where(j < tm.size, tm[np.minimum(j, tm.size - 1)], np.inf)
    out: npt.NDArray[np.bool_] = (t - prev > hold_s) & (nxt - t > hold_s)
    return out


def dead_reckoning(drive: Drive, gyro_bias_dps: float | None = None) -> FloatArray:
    """(n, 3) x, y, yaw (unwrapped) at the odometry times, from gyro + Hall pulses.

    The gyro bias is the mean gyro over the drive's first standstill (``gyro_bias_dps`` given:
    that value).  Purely relative: the start is (0, 0, 0).
    """
    if gyro_bias_dps is None:
        still = standstill_mask(drive)
        idx = np.flatnonzero(still)
        if idx.size:
            breaks = np.flatnonzero(np.diff(idx) > 1)
            first = idx[: breaks[0] + 1] if breaks.size else idx
            gyro_bias_dps = float(np.mean(drive.gyro_dps[first]))
        else:
            gyro_bias_dps = 0.0
    rate = np.radians(drive.gyro_dps - gyro_bias_dps)
    dt = drive.dt_s
    dyaw = rate * dt
    sign = np.where(drive.reverse, -1.0, 1.0)
    ds = sign * 0.5 * (drive.dpulses_left + drive.dpulses_right) * drive.pulse_m
    yaw = np.cumsum(dyaw)
    mid = yaw - 0.5 * dyaw
    x = np.cumsum(ds * np.cos(mid))
    y = np.cumsum(ds * np.sin(mid))
    return np.column_stack([x, y, yaw])


def interp_poses(t: FloatArray, poses: FloatArray, tq: FloatArray) -> FloatArray:
    """Linear interpolation of (n, 3) poses (yaw unwrapped) at times ``tq`` (clamped)."""
    return np.column_stack([np.interp(tq, t, poses[:, i]) for i in range(3)])


def compose(a: FloatArray, b: FloatArray) -> FloatArray:
    """a (+) b for (..., 3) poses, the yaw unwrapped (the reference's yaw tracks are continuous)."""
    return transform.compose(a, b, wrap_yaw=False)


def relative(a: FloatArray, b: FloatArray) -> FloatArray:
    """a^-1 (+) b for (..., 3) poses, the yaw difference unwrapped."""
    return transform.between(a, b, wrap_yaw=False)


# ---------------------------------------------------------------------------------------------
# scan geometry


def nearest_wall(
    px: FloatArray, py: FloatArray, walls: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """For points (n,): distance to the nearest wall segment and the closest point on it.

    The candidate walls of each point come from the world's :class:`WallIndex` (the
    ``CANDIDATES`` nearest walls of the point's 5 cm cell); the distance is exact."""
    index = wall_index(walls)
    cand = index.candidates(px, py)  # (n, k)
    w = walls[cand]  # (n, k, 4)
    ax, ay = w[..., 0], w[..., 1]
    ex, ey = w[..., 2] - ax, w[..., 3] - ay
    den = np.maximum(ex * ex + ey * ey, 1e-18)
    s = np.clip(((px[:, None] - ax) * ex + (py[:, None] - ay) * ey) / den, 0.0, 1.0)
    cx, cy = ax + s * ex, ay + s * ey
    d2 = (px[:, None] - cx) ** 2 + (py[:, None] - cy) ** 2
    j = np.argmin(d2, axis=1)
    r = np.arange(px.size)
    return np.sqrt(d2[r, j]), cx[r, j], cy[r, j]


CELL_M = 0.05
CANDIDATES = 3


class WallIndex:
    """The ``CANDIDATES`` nearest walls of every 5 cm cell of the world's bounding box (+1 m).

    A point's nearest wall is among its cell's candidates unless two walls come within a cell
    diagonal of each other in distance, where either is as good for the fit."""

    def __init__(self, walls: FloatArray, cell_m: float = CELL_M) -> None:
        self.cell_m = cell_m
        xs = np.concatenate([walls[:, 0], walls[:, 2]])
        ys = np.concatenate([walls[:, 1], walls[:, 3]])
        self.x0, self.y0 = float(xs.min()) - 1.0, float(ys.min()) - 1.0
        self.nx = math.ceil((float(xs.max()) + 1.0 - self.x0) / cell_m) + 1
        self.ny = math.ceil((float(ys.max()) + 1.0 - self.y0) / cell_m) + 1
        k = min(CANDIDATES, walls.shape[0])
        cx = self.x0 + (np.arange(self.nx) + 0.5) * cell_m
        cy = self.y0 + (np.arange(self.ny) + 0.5) * cell_m
        gx, gy = (a.ravel() for a in np.meshgrid(cx, cy, indexing="ij"))
        out = np.empty((gx.size, k), dtype=np.int64)
        ax, ay = walls[:, 0][None, :], walls[:, 1][None, :]
        ex, ey = (walls[:, 2] - walls[:, 0])[None, :], (walls[:, 3] - walls[:, 1])[None, :]
        den = np.maximum(ex * ex + ey * ey, 1e-18)
        step = max(1, 2_000_000 // max(walls.shape[0], 1))
        for a in range(0, gx.size, step):
            px, py = gx[a : a + step, None], gy[a : a + step, None]
            t = np.clip(((px - ax) * ex + (py - ay) * ey) / den, 0.0, 1.0)
            d2 = (px - ax - t * ex) ** 2 + (py - ay - t * ey) ** 2
            out[a : a + step] = np.argpartition(d2, k - 1, axis=1)[:, :k]
        self.table = out.reshape(self.nx, self.ny, k)

    def candidates(self, px: FloatArray, py: FloatArray) -> npt.NDArray[np.int64]:
        i = np.clip(((px - self.x0) / self.cell_m).astype(np.int64), 0, self.nx - 1)
        j = np.clip(((py - self.y0) / self.cell_m).astype(np.int64), 0, self.ny - 1)
        out: npt.NDArray[np.int64] = self.table[i, j]
        return out


_INDEX: dict[bytes, WallIndex] = {}


def wall_index(walls: FloatArray) -> WallIndex:
    """The (cached) :class:`WallIndex` of a set of walls."""
    key = np.ascontiguousarray(walls, dtype=np.float64).tobytes()
    idx = _INDEX.get(key)
    if idx is None:
        if len(_INDEX) > 8:
            _INDEX.clear()
        idx = _INDEX[key] = WallIndex(np.asarray(walls, dtype=np.float64))
    return idx


def bin_offsets_s(scan_period_s: float, n_bins: int, params: LidarParams) -> FloatArray:
    """When bin k is measured relative to ``tau`` (0, or k period / n with motion skew)."""
    if not params.motion_skew:
        return np.zeros(n_bins)
    return np.arange(n_bins) * scan_period_s / n_bins


@dataclass(frozen=True)
class ScanPoints:
    """The usable bins of one scan in the car frame at ``tau`` (before the pose is applied)."""

    bins: npt.NDArray[np.int64]
    origin: FloatArray  #: (m, 3) lidar pose per bin, relative to the car pose at tau
    ranges_m: FloatArray  #: (m,) measured range minus the range bias
    angles_rad: FloatArray  #: (m,) beam angle in the lidar frame (+ yaw offset)


def scan_points(
    drive: Drive, j: int, params: LidarParams, dr: FloatArray | None = None
) -> ScanPoints:
    """The usable (HIT) bins of scan ``j`` with each bin's lidar pose relative to the car at
    ``tau = T - latency`` (skew: the dead-reckoned motion to the bin's time)."""
    scan = drive.scans[j]
    n = scan.n_bins
    hit = np.flatnonzero(scan.status == 0)
    off = bin_offsets_s(scan.period_s, n, params)[hit]
    mount = np.array(drive.mount, dtype=np.float64)
    if params.motion_skew and dr is not None:
        tau = scan.t_s - params.latency_s
        base = interp_poses(drive.t_s, dr, np.array([tau]))[0]
        at = interp_poses(drive.t_s, dr, tau + off)
        motion = relative(np.broadcast_to(base, at.shape), at)
        origin = compose(motion, np.broadcast_to(mount, motion.shape))
    else:
        origin = np.broadcast_to(mount, (hit.size, 3)).copy()
    angles = hit * (2.0 * math.pi / n) + params.yaw_offset_rad
    return ScanPoints(hit, origin, scan.ranges_m[hit] - params.range_bias_m, angles)


def endpoints(pose: FloatArray, pts: ScanPoints) -> tuple[FloatArray, FloatArray]:
    """World end points of the bins for car pose ``pose`` (x, y, yaw)."""
    lid = compose(np.broadcast_to(pose, pts.origin.shape), pts.origin)
    a = lid[:, 2] + pts.angles_rad
    return lid[:, 0] + pts.ranges_m * np.cos(a), lid[:, 1] + pts.ranges_m * np.sin(a)


def _gauss_newton(
    pose: FloatArray, pts: ScanPoints, walls: FloatArray, iterations: int = GN_ITERATIONS
) -> tuple[FloatArray, FloatArray, float, int]:
    """Refine ``pose``; return (pose, covariance 3x3, normalised rms, matched points).

    The steps are taken with a weak prior on the starting pose (``PRIOR_SD``): where the walls
    do not pin a direction (along a featureless corridor) the pose stays at the prediction
    instead of sliding along it, step by step and scan by scan, onto a feature that looks the
    same metres away.  Where the walls pin the pose (a few mm) the prior moves it by a
    ten-thousandth of its distance from the start.  The covariance returned is the walls'
    alone (the gate ``MAX_POSITION_SD_M`` asks what the walls say)."""
    sigma = np.maximum(0.01 * np.abs(pts.ranges_m), RANGE_SIGMA_FLOOR_M)
    start = pose.astype(np.float64).copy()
    prior = np.diag(1.0 / np.asarray(PRIOR_SD) ** 2)
    p = start.copy()
    cov = np.full((3, 3), np.nan)
    rms = math.inf
    used = 0
    for _ in range(iterations):
        ex, ey = endpoints(p, pts)
        d, cx, cy = nearest_wall(ex, ey, walls)
        ok = d < MAX_MATCH_M
        used = int(np.count_nonzero(ok))
        if used < MIN_POINTS:
            return p, cov, math.inf, used
        nx = np.where(d > 1e-9, (ex - cx) / np.maximum(d, 1e-9), 0.0)[ok]
        ny = np.where(d > 1e-9, (ey - cy) / np.maximum(d, 1e-9), 0.0)[ok]
        r = d[ok] / sigma[ok]
        # Huber weights (k = 3): a few bad bins cannot pull the pose
        w = np.where(r <= 3.0, 1.0, 3.0 / np.maximum(r, 1e-12)) / sigma[ok] ** 2
        jx, jy = nx, ny
        jt = nx * -(ey[ok] - p[1]) + ny * (ex[ok] - p[0])
        jac = np.column_stack([jx, jy, jt])
        h = jac.T @ (jac * w[:, None])
        g = jac.T @ (w * d[ok])
        try:
            step = -np.linalg.solve(h + prior, g + prior @ (p - start))
        except np.linalg.LinAlgError:
            return p, cov, math.inf, used
        p += step
        rms = float(np.sqrt(np.mean(np.minimum(r, 10.0) ** 2)))
        cov = np.linalg.inv(h) if np.all(np.isfinite(h)) else cov
        if abs(step[0]) < 1e-5 and abs(step[1]) < 1e-5 and abs(step[2]) < 1e-5:
            break
    return p, cov, rms, used


def _grid_seed(
    guess: FloatArray, pts: ScanPoints, walls: FloatArray, span_m: float, span_rad: float
) -> FloatArray:
    """The best pose of a coarse grid around ``guess`` (fraction of end points near a wall)."""
    sub = ScanPoints(pts.bins[::4], pts.origin[::4], pts.ranges_m[::4], pts.angles_rad[::4])
    yaws = np.linspace(-span_rad, span_rad, 21)
    offs = np.linspace(-span_m, span_m, 9)
    gx, gy = np.meshgrid(offs, offs, indexing="ij")
    best, best_score = guess, -1.0
    for dyaw in yaws:
        # the scan rotated once; the 81 translations share it
        base = guess + np.array([0.0, 0.0, dyaw])
        ex, ey = endpoints(base, sub)
        px = (ex[None, :] + gx.ravel()[:, None]).ravel()
        py = (ey[None, :] + gy.ravel()[:, None]).ravel()
        d, _, _ = nearest_wall(px, py, walls)
        score = np.mean(np.exp(-0.5 * (d.reshape(gx.size, -1) / 0.05) ** 2), axis=1)
        k = int(np.argmax(score))
        if score[k] > best_score:
            best_score = float(score[k])
            best = base + np.array([gx.ravel()[k], gy.ravel()[k], 0.0])
    return best


# ---------------------------------------------------------------------------------------------
# the reference


@dataclass(eq=False)
class Reference:
    """The reference trajectory of one drive (see the module docstring)."""

    source: str  #: "world" | "slam"
    params: LidarParams
    #: per scan: tau_s (= header time - latency), the car's pose there, 3x3 covariance,
    #: normalised rms of the fit, matched bins, ok
    scan_tau_s: FloatArray
    scan_pose: FloatArray
    scan_cov: FloatArray
    scan_rms: FloatArray
    scan_points: npt.NDArray[np.int64]
    scan_ok: npt.NDArray[np.bool_]
    #: at the odometry times: x, y, yaw (unwrapped); the 100 Hz reference
    t_s: FloatArray
    pose: FloatArray
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_good(self) -> int:
        return int(np.count_nonzero(self.scan_ok))

    def fit_cost(self) -> float:
        """Sum over good scans of the squared normalised residuals (the lidar likelihood,
        up to a constant; lower is better).  Lidar parameters are compared by it."""
        ok = self.scan_ok
        return float(np.sum(self.scan_rms[ok] ** 2 * self.scan_points[ok]))

    def intervals(self, max_gap_s: float = 0.4) -> dict[str, FloatArray]:
        """Consecutive good scans: t0, t1, the pose change (in the first pose's frame), the
        yaw change, the chord length, and their standard deviations from the covariances."""
        idx = np.flatnonzero(self.scan_ok)
        a, b = idx[:-1], idx[1:]
        dt = self.scan_tau_s[b] - self.scan_tau_s[a]
        keep = (dt > 0) & (dt <= max_gap_s)
        a, b = a[keep], b[keep]
        pa, pb = self.scan_pose[a], self.scan_pose[b]
        rel = relative(pa, pb)
        var_yaw = self.scan_cov[a, 2, 2] + self.scan_cov[b, 2, 2]
        var_xy = (
            self.scan_cov[a, 0, 0] + self.scan_cov[a, 1, 1] + self.scan_cov[b, 0, 0]
            + self.scan_cov[b, 1, 1]
        ) / 2.0  # fmt: skip
        return {
            "i0": a.astype(np.float64),
            "i1": b.astype(np.float64),
            "t0": self.scan_tau_s[a],
            "t1": self.scan_tau_s[b],
            "dx": rel[:, 0],
            "dy": rel[:, 1],
            "dyaw": pb[:, 2] - pa[:, 2],
            "chord": np.hypot(rel[:, 0], rel[:, 1]),
            "sd_yaw": np.sqrt(np.maximum(var_yaw, 0.0)),
            "sd_xy": np.sqrt(np.maximum(var_xy, 0.0)),
        }

    def summary(self) -> dict[str, Any]:
        ok = self.scan_ok
        sd_yaw = np.sqrt(np.maximum(self.scan_cov[ok, 2, 2], 0.0)) if ok.any() else np.zeros(1)
        return {
            "source": self.source,
            "scans": int(ok.size),
            "scans_localised": int(ok.sum()),
            "median_fit_rms": float(np.median(self.scan_rms[ok])) if ok.any() else None,
            "median_yaw_sd_deg": float(np.degrees(np.median(sd_yaw))),
            **self.info,
        }


def localise(
    drive: Drive,
    world: Any,
    params: LidarParams | None = None,
    *,
    initial: Reference | None = None,
    dr: FloatArray | None = None,
) -> Reference:
    """Localise every scan of ``drive`` against ``world``'s walls (see the module docstring).

    ``params``: the lidar terms of the model being tested (default: none).  ``initial``: a
    reference from an earlier call (other parameters): its poses seed this one (faster, and
    the same branch).  ``dr``: the dead reckoning if already computed.
    """
    params = params or LidarParams()
    if not drive.scans:
        raise ReferenceError(f"{drive.path}: no lidar scans to localise")
    walls = np.asarray(world.walls, dtype=np.float64)
    dr = dead_reckoning(drive) if dr is None else dr
    if initial is not None:
        same = reparametrise(drive, initial, params, dr)
        if same is not None:
            return same
    # the motion within a skewed scan: the Hall pulses' 2 cm steps smoothed over 0.1 s (the
    # raw steps make the de-skewed bins jitter along the track by ~1 cm)
    dr_motion = smooth_positions(dr) if params.motion_skew else dr
    m = len(drive.scans)
    tau = np.array([s.t_s for s in drive.scans]) - params.latency_s
    dr_tau = interp_poses(drive.t_s, dr, tau)
    poses = np.zeros((m, 3))
    covs = np.full((m, 3, 3), np.nan)
    rms = np.full(m, np.inf)
    npts = np.zeros(m, dtype=np.int64)
    ok = np.zeros(m, dtype=bool)
    tracked_all = np.zeros(m, dtype=bool)
    last: int | None = None
    for j in range(m):
        pts = scan_points(drive, j, params, dr_motion)
        if pts.bins.size < MIN_POINTS:
            continue
        if initial is not None and initial.scan_ok[j]:
            guess = initial.scan_pose[j].copy()
        elif last is not None:
            guess = compose(poses[last], relative(dr_tau[last], dr_tau[j]))
        else:
            x0, y0, yaw0 = world.start_pose
            guess = _grid_seed(np.array([x0, y0, yaw0]), pts, walls, 0.4, math.radians(20))
        p, cov, r, used = _gauss_newton(guess, pts, walls)
        lost = last is None or j - last > 3
        if not (r < 4.0) and initial is None and lost:
            span = 0.3 if last is not None else 0.6
            seed = _grid_seed(guess, pts, walls, span, math.radians(15))
            p2, cov2, r2, used2 = _gauss_newton(seed, pts, walls)
            if r2 < r:
                p, cov, r, used = p2, cov2, r2, used2
        poses[j], covs[j], rms[j], npts[j] = p, cov, r, used
        tracked = bool(r < 4.0 and used >= MIN_POINTS and np.all(np.isfinite(cov)))
        tracked_all[j] = tracked
        ok[j] = tracked and np.linalg.eigvalsh(cov[:2, :2]).max() < MAX_POSITION_SD_M**2
        if tracked:
            # a scan that fits but does not pin the pose (a corridor) still seeds the next:
            # along the corridor its pose is the prediction's
            last = j
    # unwrap the yaw along the scans (a localised yaw is only known modulo 2 pi)
    good = np.flatnonzero(tracked_all)
    if np.count_nonzero(ok) < 2:
        raise ReferenceError(
            f"{drive.path}: only {np.count_nonzero(ok)} of {m} scans could be localised against "
            "the world (is it the room this drive was recorded in?)"
        )
    yaw = poses[good, 2]
    pred = dr_tau[good, 2]
    # each step: the localised change nearest the dead-reckoned change
    dyaw = np.diff(yaw)
    dpred = np.diff(pred)
    dyaw = dpred + (dyaw - dpred + math.pi) % (2 * math.pi) - math.pi
    poses[good, 2] = yaw[0] + np.concatenate([[0.0], np.cumsum(dyaw)])
    # the 100 Hz reference is pinned to every tracked scan (in a corridor: across it)
    traj = blend(drive.t_s, dr, tau[good], poses[good])
    return Reference(
        source="world",
        params=params,
        scan_tau_s=tau,
        scan_pose=poses,
        scan_cov=covs,
        scan_rms=rms,
        scan_points=npts,
        scan_ok=ok,
        t_s=drive.t_s.copy(),
        pose=traj,
    )


def smooth_positions(dr: FloatArray, n: int = 11) -> FloatArray:
    """Dead reckoning with x, y smoothed by an n-sample moving average (yaw unchanged)."""
    out = dr.copy()
    k = np.ones(n) / n
    for c in (0, 1):
        pad = np.concatenate(
            [np.full(n // 2, dr[0, c]), dr[:, c], np.full(n - 1 - n // 2, dr[-1, c])]
        )
        out[:, c] = np.convolve(pad, k, mode="valid")
    return out


def reparametrise(
    drive: Drive, ref: Reference, params: LidarParams, dr: FloatArray
) -> Reference | None:
    """``ref`` under lidar terms that differ from its own only in latency and yaw offset
    (neither with motion skew), without localising again; None for any other change.

    Exact: a latency moves no bin (the same poses, at ``tau = T - latency``), and a yaw offset
    turns every beam about the lidar by the same angle, so the lidar's localised pose keeps
    its position and turns by the difference of the offsets; the car's pose is that pose
    minus the mount.  The covariances are kept (the mount's lever arm changes them by
    0.1 m x the angle).
    """
    p0 = ref.params
    if (
        ref.source != "world"
        or p0.motion_skew
        or params.motion_skew
        or p0.range_bias_m != params.range_bias_m
    ):
        return None
    if p0 == params:
        return ref
    mount = np.asarray(drive.mount, dtype=np.float64)
    lid = compose(ref.scan_pose, np.broadcast_to(mount, ref.scan_pose.shape))
    lid[:, 2] += p0.yaw_offset_rad - params.yaw_offset_rad
    c, s = math.cos(mount[2]), math.sin(mount[2])
    inv = np.array([-(c * mount[0] + s * mount[1]), s * mount[0] - c * mount[1], -mount[2]])
    poses = compose(lid, np.broadcast_to(inv, lid.shape))
    tau = ref.scan_tau_s + p0.latency_s - params.latency_s
    good = np.flatnonzero(ref.scan_ok)
    return Reference(
        source=ref.source,
        params=params,
        scan_tau_s=tau,
        scan_pose=poses,
        scan_cov=ref.scan_cov.copy(),
        scan_rms=ref.scan_rms.copy(),
        scan_points=ref.scan_points.copy(),
        scan_ok=ref.scan_ok.copy(),
        t_s=ref.t_s.copy(),
        pose=blend(drive.t_s, dr, tau[good], poses[good]),
        info=dict(ref.info),
    )


def blend(t: FloatArray, dr: FloatArray, key_t: FloatArray, key_pose: FloatArray) -> FloatArray:
    """Poses at times ``t``: dead reckoning ``dr`` pinned to the key poses (see step 4)."""
    dr_key = interp_poses(t, dr, key_t)
    out = np.zeros((t.size, 3))
    k = np.clip(np.searchsorted(key_t, t, side="right") - 1, 0, key_t.size - 2)
    a, b = k, k + 1
    fwd = compose(key_pose[a], relative(dr_key[a], dr))
    back = compose(key_pose[b], relative(dr_key[b], dr))
    alpha = np.clip((t - key_t[a]) / np.maximum(key_t[b] - key_t[a], 1e-9), 0.0, 1.0)
    out = fwd + (back - fwd) * alpha[:, None]
    before = t < key_t[0]
    out[before] = compose(key_pose[0], relative(dr_key[0], dr[before]))
    after = t > key_t[-1]
    out[after] = compose(key_pose[-1], relative(dr_key[-1], dr[after]))
    return out


def slam_reference(drive: Drive, seed: int = 0) -> Reference:
    """The SLAM filter's trajectory as the reference (no world): ``source = "slam"``."""
    from carslam.config import build, section_class, with_values
    from carslam.mapping.filter import SlamFilter
    from carslam.odometry.gateway import decode_pairs
    from firmware_protocol.recording import CAN_LOG, iter_messages

    # the pairs through the gateway, from can.log alone (a Recording would read truth.csv)
    can_cfg = with_values(
        build(section_class("can"), {}, "can"),
        "can",
        {
            "lidar_mount_x_m": drive.mount[0],
            "lidar_mount_y_m": drive.mount[1],
            "lidar_mount_yaw_rad": drive.mount[2],
        },
    )
    pairs, _ = decode_pairs(
        iter_messages(drive.path / CAN_LOG),
        can_cfg,
        build(section_class("odometry"), {}, "odometry"),
    )
    cfg = build(section_class("slam"), {}, "slam")
    times: list[float] = []
    with SlamFilter(cfg, seed=seed) as slam:
        for k, (scan, odom) in enumerate(pairs):
            slam.process(scan.with_index(k), odom)
            times.append(float(scan.t_s))
        best = slam.best_trajectory()
    if len(best) < 2:
        raise ReferenceError(f"{drive.path}: SLAM processed too few scans for a reference")
    idx = np.array([i for i, _ in best], dtype=np.int64)
    key_t = np.array(times)[idx]
    key_pose = np.array([p for _, p in best], dtype=np.float64)
    key_pose[:, 2] = np.unwrap(key_pose[:, 2])
    dr = dead_reckoning(drive)
    traj = blend(drive.t_s, dr, key_t, key_pose)
    scan_t = drive.scan_times()
    m = scan_t.size
    ok = np.zeros(m, dtype=bool)
    # every scan's pose from the 100 Hz reference (dead reckoning pinned to the SLAM poses):
    # interpolating between the processed scans alone would cut the corners
    pose = interp_poses(drive.t_s, traj, scan_t)
    ok = (scan_t >= key_t[0]) & (scan_t <= key_t[-1])
    cov = np.zeros((m, 3, 3))
    # SLAM's own uncertainty is not known per scan: the documented floor (docs/calibrate.md)
    cov[:, 0, 0] = cov[:, 1, 1] = SLAM_POSITION_SD_M**2
    cov[:, 2, 2] = math.radians(SLAM_YAW_SD_DEG) ** 2
    return Reference(
        source="slam",
        params=LidarParams(),
        scan_tau_s=scan_t,
        scan_pose=pose,
        scan_cov=cov,
        scan_rms=np.zeros(m),
        scan_points=np.zeros(m, dtype=np.int64),
        scan_ok=ok,
        t_s=drive.t_s.copy(),
        pose=traj,
        info={"slam_scans": int(idx.size)},
    )


def predicted_ranges(
    world: Any,
    pose: FloatArray,
    mount: tuple[float, float, float],
    n_bins: int,
    params: LidarParams | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Ray cast of every bin at car pose ``pose`` (instantaneous scan): (range_m, incidence_deg)
    with the simulator's own ray caster (:func:`carslam.sim.kernels.cast_rays`); inf / 0 where
    no wall is hit."""
    from carslam.sim import kernels

    params = params or LidarParams()
    lid = compose(np.asarray(pose, dtype=np.float64), np.asarray(mount, dtype=np.float64))
    ang = lid[2] + params.yaw_offset_rad + np.arange(n_bins) * (2.0 * math.pi / n_bins)
    walls = np.ascontiguousarray(world.walls, dtype=np.float64)
    ox = np.full(n_bins, lid[0])
    oy = np.full(n_bins, lid[1])
    ranges = np.empty(n_bins)
    wi = np.empty(n_bins, dtype=np.int64)
    kernels.cast_rays(ox, oy, np.ascontiguousarray(ang), walls, ranges, wi)
    inc = np.zeros(n_bins)
    hit = wi >= 0
    e = walls[wi[hit]]
    ex, ey = e[:, 2] - e[:, 0], e[:, 3] - e[:, 1]
    cross = np.abs(np.cos(ang[hit]) * ey - np.sin(ang[hit]) * ex) / np.hypot(ex, ey)
    inc[hit] = np.degrees(np.arccos(np.minimum(1.0, cross)))
    return ranges, inc
