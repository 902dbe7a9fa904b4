"""The lidar signals and the fitters of the six lidar effects.

Every bin of every localised scan is compared with a ray cast at the reference pose, with the
lidar terms of the model being tested (yaw offset, range bias, latency, motion skew: the same
terms the localiser used, so the geometric effects are fitted *jointly* with the localisation:
a candidate's reference is ``ctx.reference_for(i, LidarParams(...))``).  The geometry of a bin
(its measurement pose, the beam's origin and angle, the ray cast range ``r_cast``, the
incidence on the wall hit, the range's Jacobian with respect to the car pose) is computed once
per drive and lidar terms (:func:`bin_geometry`) with the simulator's own ray caster
(:func:`carslam.sim.kernels.cast_rays`).

=================  =========================================================================
signal             measured vs. the model's prediction (its own noise in the sigma)
=================  =========================================================================
``lidar_ranges``   every HIT bin: ``r - bias - r_cast`` with sigma^2 = (1 % r_cast)^2 +
                   mm rounding (1/12 mm^2) + the reference pose's covariance through the
                   range's Jacobian.  Bins whose beam passes within a bin of an occluding
                   edge (the neighbouring beams hit another wall at a different range), beyond
                   75 deg of incidence or outside 0.2..11.5 m are left out (their prediction
                   depends on the pose more than on the lidar); ``|z|`` is capped at 8.
``lidar_misses``   misses (NO_RETURN) per (incidence 5 deg x range 0.5 m) cell: Pearson
                   residuals ``(k - sum p) / sqrt(sum p (1 - p))`` with the model's miss
                   probability per bin ``p = 1 - (1 - min(1, 0.01 + dropouts)) P(0.15 <= r +
                   bias + noise <= 12)`` (a return pushed out of range by the 1 % noise reads 0
                   too)
``scan_timing``    each localised pose against the odometry-propagated poses of the scans
                   ``H`` before and after it (dead reckoning between the scan times ``T -
                   latency``), averaged: a second difference that a constant gyro bias or
                   speed scale cancels, and that a missing latency leaves as ``latency``
                   times the change of the speed and yaw rate (along-track, cross-track and
                   yaw components)
=================  =========================================================================

How the effects are told apart (the fitters' evidence says it with numbers):

* ``lidar_range_bias``: the range residual is constant across range and incidence.  A
  residual that grows with range (a range *scale*, not in the catalogue) is refused: the
  fitter compares the bias with a bias + scale fit and declines when the scale is
  significant, so the workflow reports the residual as unexplained.
* ``lidar_yaw_offset``: the localised heading differs from the direction of travel by a
  constant (the rear-axle centre moves along its heading), whatever the speed and the
  turn; the yaw response to the commands agrees with the model (``steering_offset`` makes
  the car really turn: the gyro, the pulses and the poses agree with each other).
* ``lidar_latency``: the scan poses lag the odometry by ``v * latency`` and ``w * latency``:
  the whole scan is shifted in time; every bin still matches the walls.
* ``motion_skew``: each scan is distorted: fitting one rotation rate per scan to the range
  residuals along the bins (``J_yaw (k / n - 1/2) period``) gives a rate that follows the yaw
  rate (gain 1 with skew, 0 without); de-skewing removes it.  A latency does not distort.
* the two dropouts: one binomial regression of the misses on incidence and range together;
  the kind whose term explains the misses is kept, the other's fitted slope is near 0.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.calibrate.fitters import (
    Candidate,
    Context,
    SignalResult,
    fit_scalar,
    register_fitter,
    register_signal,
)
from carslam.calibrate.reference import (
    LidarParams,
    Reference,
    bin_offsets_s,
    compose,
    dead_reckoning,
    interp_poses,
    relative,
    smooth_positions,
)
from carslam.sim.effects import Effect, make_effect
from carslam.sim.model import CarModel

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

HIT, NO_RETURN, MISSING = 0, 1, 2
MAX_INCIDENCE_DEG = 75.0  #: lidar_ranges: bins beyond this incidence are left out
RANGE_WINDOW_M = (0.2, 11.5)  #: lidar_ranges: bins with r_cast outside are left out
Z_CAP = 8.0
ROUNDING_VAR_M2 = 1e-6 / 12.0
MISS_INC_EDGES = np.arange(0.0, 90.0 + 1e-9, 5.0)
MISS_RANGE_EDGES = np.arange(0.0, 12.5 + 1e-9, 0.5)
MIN_CELL_BINS = 100  #: fewer: the Pearson residual of a 1 % rate is too skewed
TIMING_H = 2  #: scan_timing: neighbours this many good scans away
TIMING_MAX_GAP_S = 0.5
#: scan_timing floors beyond the covariances: the Hall pulses' quantisation (along), the
#: interpolation of the dead reckoning between samples (cross, yaw)
TIMING_FLOOR_ALONG_M = 0.0045
TIMING_FLOOR_CROSS_M = 0.0
TIMING_FLOOR_YAW_RAD = math.radians(0.03)
#: motion_skew is tried (a localisation of every scan) only when the scans' distortion
#: follows the yaw rate with at least this gain (0 without skew, ~0.5 with it: the localiser
#: absorbs part of the rotation)
SKEW_MIN_GAIN = 0.15
#: lidar_range_bias is not fitted when the first estimate is below this
BIAS_MIN_M = 0.001
#: a fitted range scale (on top of the bias) this significant (chi2 units) refuses the bias
SCALE_REFUSE_CHI2 = 100.0


# ---------------------------------------------------------------------------------------------
# per-bin geometry


@dataclass(eq=False)
class BinGeometry:
    """Every bin of the good scans of one drive under one set of lidar terms."""

    scan: npt.NDArray[np.int64]  #: scan index
    bin: npt.NDArray[np.int64]
    n_bins: int
    status: npt.NDArray[np.uint8]
    r_meas: FloatArray  #: measured range (0 unless HIT)
    r_cast: FloatArray  #: ray cast at the bin's measurement pose (inf: no wall)
    incidence_deg: FloatArray
    jac: FloatArray  #: (N, 3) d r_cast / d (x, y, yaw) of the scan's pose
    var_pose: FloatArray  #: J cov J^T
    clean: BoolArray  #: not next to an occluding edge
    yaw_rate_dps: FloatArray  #: the reference's yaw rate at the scan
    speed_m_s: FloatArray
    boot_s: FloatArray
    #: (scans, 3, 3) the localised poses' covariance under the model's range noise (NaN:
    #: not a good scan)
    scan_cov: FloatArray


def status_all(drive: Any, good: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
    return np.concatenate([drive.scans[j].status for j in good]).astype(np.uint8)


def _per_scan_outer(jac: FloatArray, w: FloatArray, m: int, n: int) -> FloatArray:
    """(m, 3, 3): sum over each scan's n bins of w J J^T."""
    jw = jac * w[:, None]
    out = np.einsum("ni,nj->nij", jw, jac).reshape(m, n, 3, 3).sum(axis=1)
    return np.asarray(out)


def _geometry_key(params: LidarParams) -> LidarParams:
    """Lidar terms that give the same bin geometry: without motion skew neither the latency
    nor the yaw offset moves a beam in the world (the localiser turns the car instead)."""
    if params.motion_skew:
        return params
    return dataclasses.replace(params, latency_s=0.0, yaw_offset_rad=0.0)


def drive_dr(ctx: Context, i: int) -> FloatArray:
    """Dead reckoning at the odometry times with the gyro integrated by the trapezoid rule: a
    gyro sample is the yaw rate *at* its time, so the rectangle rule (a sample covers the
    10 ms before it) would run 5 ms ahead of the car, which is a latency."""
    key = ("lidar.dr", i)
    if key not in ctx.cache:
        d = ctx.drives[i]
        base = dead_reckoning(d)
        # the rectangle rule's yaw increments, and the bias it removed
        dyaw_rect = np.diff(np.concatenate([[0.0], base[:, 2]]))
        dt = d.dt_s
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = np.where(dt > 0, dyaw_rect / np.where(dt > 0, dt, 1.0), 0.0)
        prev = np.concatenate([[rate[0]], rate[:-1]])
        prev = np.where(dt > 0, prev, rate)
        dyaw = 0.5 * (rate + prev) * dt
        yaw = np.cumsum(dyaw)
        mid = yaw - 0.5 * dyaw
        sign = np.where(d.reverse, -1.0, 1.0)
        ds = sign * 0.5 * (d.dpulses_left + d.dpulses_right) * d.pulse_m
        ctx.cache[key] = np.column_stack(
            [np.cumsum(ds * np.cos(mid)), np.cumsum(ds * np.sin(mid)), yaw]
        )
    out: FloatArray = ctx.cache[key]
    return out


def _scan_rates(ref: Reference) -> tuple[FloatArray, FloatArray]:
    """Yaw rate (rad/s) and speed (m/s) of the reference at every scan (central differences
    over the good scans)."""
    m = ref.scan_ok.size
    w = np.zeros(m)
    v = np.zeros(m)
    g = np.flatnonzero(ref.scan_ok)
    if g.size >= 3:
        t = ref.scan_tau_s[g]
        p = ref.scan_pose[g]
        w[g] = np.gradient(p[:, 2], t)
        v[g] = np.hypot(np.gradient(p[:, 0], t), np.gradient(p[:, 1], t))
    return w, v


def bin_geometry(ctx: Context, i: int, params: LidarParams) -> BinGeometry:
    """The geometry of every bin of drive ``i``'s good scans (cached per geometry key)."""
    gkey = _geometry_key(params)
    key = ("lidar.geometry", i, gkey)
    if key in ctx.cache:
        cached: BinGeometry = ctx.cache[key]
        return cached
    from carslam.sim import kernels

    drive = ctx.drives[i]
    ref = ctx.reference_for(i, params)
    walls = np.ascontiguousarray(drive.world.walls, dtype=np.float64)
    good = np.flatnonzero(ref.scan_ok)
    n = drive.n_bins
    mount = np.array(drive.mount, dtype=np.float64)
    scans = [drive.scans[j] for j in good]
    good = np.array([j for j, s in zip(good, scans) if s.n_bins == n], dtype=np.int64)
    m = good.size
    k = np.tile(np.arange(n), m)
    sidx = np.repeat(good, n)
    pose = ref.scan_pose[sidx]
    if params.motion_skew:
        dr = smooth_positions(drive_dr(ctx, i))  # as the localiser does
        period = np.array([drive.scans[j].period_s for j in good])
        off = np.concatenate([bin_offsets_s(p, n, params) for p in period])
        tau = np.repeat(ref.scan_tau_s[good], n)
        base = interp_poses(drive.t_s, dr, tau)
        at = interp_poses(drive.t_s, dr, tau + off)
        origin_rel = compose(relative(base, at), np.broadcast_to(mount, base.shape))
    else:
        origin_rel = np.broadcast_to(mount, (k.size, 3))
    lid = compose(pose, origin_rel)
    ang = lid[:, 2] + k * (2.0 * math.pi / n) + params.yaw_offset_rad
    r_cast = np.empty(k.size)
    wi = np.empty(k.size, dtype=np.int64)
    kernels.cast_rays(
        np.ascontiguousarray(lid[:, 0]), np.ascontiguousarray(lid[:, 1]),
        np.ascontiguousarray(ang), walls, r_cast, wi,
    )  # fmt: skip
    hit = wi >= 0
    ex = np.where(hit, walls[wi, 2] - walls[wi, 0], 1.0)
    ey = np.where(hit, walls[wi, 3] - walls[wi, 1], 0.0)
    el = np.hypot(ex, ey)
    nx, ny = -ey / el, ex / el  # the wall's unit normal (either side)
    ux, uy = np.cos(ang), np.sin(ang)
    nu = nx * ux + ny * uy
    nu = np.where(np.abs(nu) < 1e-6, np.copysign(1e-6, nu), nu)
    inc = np.where(hit, np.degrees(np.arccos(np.minimum(1.0, np.abs(nu)))), 0.0)
    rr = np.where(hit, r_cast, 0.0)
    # d r / d origin = -n / (n.u); the origin turns with the car about its pose; the beam too
    ox, oy = lid[:, 0] - pose[:, 0], lid[:, 1] - pose[:, 1]
    d_yaw = (-(nx * -oy + ny * ox) - rr * (nx * -uy + ny * ux)) / nu
    jac = np.column_stack([-nx / nu, -ny / nu, d_yaw])
    jac[~hit] = 0.0
    # the pose's covariance as the localiser makes it: least squares on the point-to-wall
    # distances (cos(incidence) x the range residual) weighted by 1 / max(1 % r, 5 mm)^2
    # -- a sandwich A^-1 B A^-1 with the model's own range noise in B
    sigma_loc = np.maximum(0.01 * rr, 0.005)
    cos2 = np.where(hit, np.cos(np.radians(inc)) ** 2, 0.0)
    noise = (0.01 * rr) ** 2 + ROUNDING_VAR_M2
    w1 = np.where(hit & (status_all(drive, good) == HIT), cos2 / sigma_loc**2, 0.0)
    a_mat = _per_scan_outer(jac, w1, m, n)
    b_mat = _per_scan_outer(jac, w1 * w1 * noise, m, n)
    scan_cov = np.full((len(drive.scans), 3, 3), np.nan)
    for q, j in enumerate(good):
        try:
            ai = np.linalg.inv(a_mat[q])
        except np.linalg.LinAlgError:
            continue
        scan_cov[j] = ai @ b_mat[q] @ ai
    cov = scan_cov[sidx]
    var_pose = np.einsum("ni,nij,nj->n", jac, np.nan_to_num(cov), jac)
    # occluding edges: a neighbouring beam hits another wall at a clearly different range
    wi2 = wi.reshape(m, n)
    r2 = np.where(hit, r_cast, 1e6).reshape(m, n)
    clean = np.ones((m, n), dtype=bool)
    for s in (-1, 1):
        wn = np.roll(wi2, s, axis=1)
        rn = np.roll(r2, s, axis=1)
        jump = (wn != wi2) & (np.abs(rn - r2) > 0.05 + 0.05 * np.minimum(rn, r2))
        clean &= ~jump
    status = status_all(drive, good)
    r_meas = np.concatenate([drive.scans[j].ranges_m for j in good])
    w, v = _scan_rates(ref)
    boot = np.array([drive.scans[j].boot_s for j in good])
    geo = BinGeometry(
        scan_cov=scan_cov,
        scan=sidx,
        bin=k,
        n_bins=n,
        status=status,
        r_meas=r_meas,
        r_cast=r_cast,
        incidence_deg=inc,
        jac=jac,
        var_pose=var_pose,
        clean=clean.ravel(),
        yaw_rate_dps=np.repeat(np.degrees(w[good]), n),
        speed_m_s=np.repeat(v[good], n),
        boot_s=np.repeat(boot, n),
    )
    ctx.cache[key] = geo
    return geo


# ---------------------------------------------------------------------------------------------
# lidar_ranges


@dataclass(eq=False)
class RangeResiduals:
    e: FloatArray  #: r - bias - r_cast, m
    sd: FloatArray
    sel: npt.NDArray[np.int64]  #: indices into the geometry
    geo: BinGeometry


def range_residuals(ctx: Context, i: int, model: CarModel) -> RangeResiduals:
    params = LidarParams.from_model(model)
    geo = bin_geometry(ctx, i, params)
    car = model.car
    lo, hi = RANGE_WINDOW_M
    sel = np.flatnonzero(
        (geo.status == HIT) & geo.clean & np.isfinite(geo.r_cast) & (geo.r_cast >= lo)
        & (geo.r_cast <= min(hi, car.lidar_range_max_m - 0.5))
        & (geo.incidence_deg <= MAX_INCIDENCE_DEG)
    )  # fmt: skip
    rc = geo.r_cast[sel]
    e = geo.r_meas[sel] - params.range_bias_m - rc
    var = (car.lidar_range_noise * rc) ** 2 + ROUNDING_VAR_M2 + geo.var_pose[sel]
    return RangeResiduals(e, np.sqrt(var), sel, geo)


class LidarRangesSignal:
    name = "lidar_ranges"

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        if not ctx.has_world:
            return None
        # depends on the lidar terms and the range noise only (not on the other effects)
        key = ("lidar.sig.ranges", LidarParams.from_model(model), model.car.lidar_range_noise)
        if key not in ctx.cache:
            ctx.cache[key] = self._evaluate(ctx, model)
        out: SignalResult = ctx.cache[key]
        return out

    def _evaluate(self, ctx: Context, model: CarModel) -> SignalResult:
        zs, raws, xs = [], [], []
        for i in range(len(ctx.drives)):
            rr = range_residuals(ctx, i, model)
            g = rr.geo
            s = rr.sel
            zs.append(np.clip(rr.e / rr.sd, -Z_CAP, Z_CAP))
            raws.append(rr.e)
            xs.append(
                {
                    "range_m": g.r_cast[s],
                    "incidence_deg": g.incidence_deg[s],
                    "bin": g.bin[s].astype(np.float64),
                    "yaw_rate_dps": g.yaw_rate_dps[s],
                    "abs_yaw_rate_dps": np.abs(g.yaw_rate_dps[s]),
                    "speed_m_s": g.speed_m_s[s],
                    "boot_s": g.boot_s[s],
                }
            )
        return SignalResult(
            self.name, np.concatenate(zs), np.concatenate(raws), "m",
            {k: np.concatenate([x[k] for x in xs]) for k in xs[0]},
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# lidar_misses


def _phi(x: FloatArray) -> FloatArray:
    return np.asarray(0.5 * (1.0 + _erf(x / math.sqrt(2.0))), dtype=np.float64)


def _erf(x: FloatArray) -> FloatArray:
    # Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7)
    s = np.sign(x)
    a = np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    y = 1.0 - (
        ((((1.061405429 * t - 1.453152027) * t + 1.421413741) * t - 0.284496736) * t
         + 0.254829592) * t
    ) * np.exp(-a * a)  # fmt: skip
    return np.asarray(s * y, dtype=np.float64)


@dataclass(eq=False)
class MissData:
    """Bins that the model predicts to hit a wall: true range, incidence, missed or not."""

    r: FloatArray
    inc: FloatArray
    miss: BoolArray
    p_valid: FloatArray  #: probability that the noisy range lies inside 0.15..12 m


def miss_data(ctx: Context, i: int, model: CarModel) -> MissData:
    params = LidarParams.from_model(model)
    car = model.car
    key = ("lidar.misses", i, _geometry_key(params), car.lidar_range_noise)
    if key in ctx.cache:
        cached: MissData = ctx.cache[key]
        return cached
    geo = bin_geometry(ctx, i, params)
    sel = geo.clean & np.isfinite(geo.r_cast) & (geo.status != MISSING)
    r = geo.r_cast[sel]
    sd = np.maximum(car.lidar_range_noise * r, 1e-6)
    mu = r + params.range_bias_m
    pv = _phi((car.lidar_range_max_m - mu) / sd) - _phi((car.lidar_range_min_m - mu) / sd)
    md = MissData(r, geo.incidence_deg[sel], geo.status[sel] == NO_RETURN, pv)
    ctx.cache[key] = md
    return md


def miss_probability(
    model: CarModel, r: FloatArray, inc: FloatArray, p_valid: FloatArray
) -> FloatArray:
    terms = model.terms()
    p = np.full(r.shape, model.car.lidar_miss_probability)
    if terms.has_dropout:
        p = p + terms.extra_miss_probability(r, inc)
    p = np.minimum(1.0, p)
    return np.asarray(1.0 - (1.0 - p) * p_valid, dtype=np.float64)


class LidarMissesSignal:
    name = "lidar_misses"

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        if not ctx.has_world:
            return None
        dropouts = tuple(
            (e.name, tuple(e.params().values()))
            for e in model.effects
            if type(e).miss_probability is not Effect.miss_probability
        )
        key = ("lidar.sig.misses", LidarParams.from_model(model), dropouts, model.car)
        if key not in ctx.cache:
            ctx.cache[key] = self._evaluate(ctx, model)
        out: SignalResult = ctx.cache[key]
        return out

    def _evaluate(self, ctx: Context, model: CarModel) -> SignalResult:
        ni, nr = MISS_INC_EDGES.size - 1, MISS_RANGE_EDGES.size - 1
        n = np.zeros(ni * nr)
        k = np.zeros(ni * nr)
        ep = np.zeros(ni * nr)
        vp = np.zeros(ni * nr)
        for i in range(len(ctx.drives)):
            md = miss_data(ctx, i, model)
            p = miss_probability(model, md.r, md.inc, md.p_valid)
            ci = np.clip(np.searchsorted(MISS_INC_EDGES, md.inc, side="right") - 1, 0, ni - 1)
            cr = np.clip(np.searchsorted(MISS_RANGE_EDGES, md.r, side="right") - 1, 0, nr - 1)
            c = ci * nr + cr
            n += np.bincount(c, minlength=ni * nr)
            k += np.bincount(c, weights=md.miss.astype(np.float64), minlength=ni * nr)
            ep += np.bincount(c, weights=p, minlength=ni * nr)
            vp += np.bincount(c, weights=p * (1.0 - p), minlength=ni * nr)
        ok = (n >= MIN_CELL_BINS) & (vp > 1e-9)
        z = (k[ok] - ep[ok]) / np.sqrt(vp[ok])
        cells = np.flatnonzero(ok)
        inc_c = 0.5 * (MISS_INC_EDGES[:-1] + MISS_INC_EDGES[1:])[cells // nr]
        rng_c = 0.5 * (MISS_RANGE_EDGES[:-1] + MISS_RANGE_EDGES[1:])[cells % nr]
        raw = (k[ok] - ep[ok]) / n[ok]
        return SignalResult(
            self.name, z, raw, "miss rate",
            {"incidence_deg": inc_c, "range_m": rng_c, "bins": n[ok]},
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# scan_timing


def timing_residuals(
    ctx: Context, i: int, model: CarModel, *, shift_from: CarModel | None = None
) -> dict[str, FloatArray]:
    """The scan_timing residuals of drive ``i`` under ``model``.  ``shift_from``: take the
    localised poses of that model's reference (which differs from ``model`` only in the
    latency) and only move them in time -- what a latency does; used to search the latency
    when motion skew is modelled (the reference cannot be re-parametrised then)."""
    params = LidarParams.from_model(model)
    key = ("lidar.timing", i, params, shift_from is not None)
    if key in ctx.cache:
        cached: dict[str, FloatArray] = ctx.cache[key]
        return cached
    drive = ctx.drives[i]
    if shift_from is not None:
        p0 = LidarParams.from_model(shift_from)
        ref = dataclasses.replace(
            ctx.reference_for(i, p0),
            scan_tau_s=ctx.reference_for(i, p0).scan_tau_s + p0.latency_s - params.latency_s,
        )
        geo_params = p0
    else:
        ref = ctx.reference_for(i, params)
        geo_params = params
    dr = drive_dr(ctx, i)
    g = np.flatnonzero(ref.scan_ok)
    h = TIMING_H
    out: dict[str, FloatArray] = {}
    if g.size < 2 * h + 1:
        ctx.cache[key] = out
        return out
    tau = ref.scan_tau_s
    c, a, b = g[h:-h], g[: -2 * h], g[2 * h :]
    keep = (tau[c] - tau[a] <= TIMING_MAX_GAP_S * h) & (tau[b] - tau[c] <= TIMING_MAX_GAP_S * h)
    c, a, b = c[keep], a[keep], b[keep]
    d_tau = interp_poses(drive.t_s, dr, tau)
    P = ref.scan_pose
    fwd = compose(P[a], relative(d_tau[a], d_tau[c]))
    back = compose(P[b], relative(d_tau[b], d_tau[c]))
    q = 0.5 * (fwd + back)
    res = relative(q, P[c])
    cov = np.nan_to_num(bin_geometry(ctx, i, geo_params).scan_cov)
    var_xy = lambda j: 0.5 * (cov[j, 0, 0] + cov[j, 1, 1])  # noqa: E731
    lever = (
        np.sum((P[c, :2] - P[a, :2]) ** 2, axis=1) * cov[a, 2, 2]
        + np.sum((P[c, :2] - P[b, :2]) ** 2, axis=1) * cov[b, 2, 2]
    ) / 4.0
    vxy = var_xy(c) + (var_xy(a) + var_xy(b)) / 4.0 + lever
    vyaw = cov[c, 2, 2] + (cov[a, 2, 2] + cov[b, 2, 2]) / 4.0
    w, v = _scan_rates(ref)
    out = {
        "along": res[:, 0],
        "cross": res[:, 1],
        "yaw": res[:, 2],
        "sd_along": np.sqrt(vxy + TIMING_FLOOR_ALONG_M**2),
        "sd_cross": np.sqrt(vxy + TIMING_FLOOR_CROSS_M**2),
        "sd_yaw": np.sqrt(vyaw + TIMING_FLOOR_YAW_RAD**2),
        "yaw_rate_dps": np.degrees(w[c]),
        "speed_m_s": v[c],
        "boot_s": np.array([drive.scans[j].boot_s for j in c]),
    }
    ctx.cache[key] = out
    return out


class ScanTimingSignal:
    name = "scan_timing"

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        if not ctx.has_world:
            return None
        key = ("lidar.sig.timing", LidarParams.from_model(model))
        if key not in ctx.cache:
            ctx.cache[key] = self._evaluate(ctx, model)
        out: SignalResult | None = ctx.cache[key]
        return out

    def _evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        zs, raws, xs = [], [], []
        for i in range(len(ctx.drives)):
            t = timing_residuals(ctx, i, model)
            if not t:
                continue
            zs += [t["along"] / t["sd_along"], t["cross"] / t["sd_cross"], t["yaw"] / t["sd_yaw"]]
            raws += [t["along"], t["cross"], np.degrees(t["yaw"])]
            for comp in range(3):
                xs.append(
                    {
                        "yaw_rate_dps": t["yaw_rate_dps"],
                        "speed_m_s": t["speed_m_s"],
                        "boot_s": t["boot_s"],
                        "component": np.full(t["along"].size, float(comp)),
                    }
                )
        if not zs:
            return None
        return SignalResult(
            self.name, np.clip(np.concatenate(zs), -Z_CAP, Z_CAP), np.concatenate(raws),
            "m | deg (component 0 along, 1 cross, 2 yaw)",
            {k: np.concatenate([x[k] for x in xs]) for k in xs[0]},
        )  # fmt: skip


for _sig in (LidarRangesSignal(), LidarMissesSignal(), ScanTimingSignal()):
    register_signal(_sig)


# ---------------------------------------------------------------------------------------------
# fitters: helpers


def _current(ctx: Context, name: str) -> Effect | None:
    return next((e for e in ctx.model.effects if e.name == name), None)


def _params(model: CarModel) -> LidarParams:
    return LidarParams.from_model(model)


def _candidate(
    ctx: Context,
    effect: Effect,
    sigma: dict[str, float],
    evidence: str,
    signals: tuple[str, ...],
) -> Candidate:
    model = ctx.model.with_effects([effect])
    return Candidate(
        name=effect.name,
        effect=effect,
        parameters=dict(effect.params()),
        uncertainty=dict(sigma),
        loglik_gain=ctx.loglik_gain(model),
        n_params=len(effect.params()),
        evidence=evidence,
        signals=signals,
    )


def _weighted_mean(x: FloatArray, sd: FloatArray) -> tuple[float, float]:
    w = 1.0 / np.maximum(sd, 1e-12) ** 2
    sw = float(np.sum(w))
    if sw <= 0:
        return 0.0, math.inf
    return float(np.sum(w * x) / sw), 1.0 / math.sqrt(sw)


# ---------------------------------------------------------------------------------------------
# lidar_range_bias


def _range_fit(ctx: Context, model: CarModel) -> dict[str, float]:
    """Weighted least squares of the range residuals on 1 (bias) and on (1, range) (bias +
    scale), over every drive; chi2 values use the same capped weights."""
    sw = swx = swy = swxx = swxy = 0.0
    chi0 = 0.0
    for i in range(len(ctx.drives)):
        rr = range_residuals(ctx, i, model)
        z = rr.e / rr.sd
        ok = np.abs(z) < Z_CAP
        e, x, w = rr.e[ok], rr.geo.r_cast[rr.sel][ok], 1.0 / rr.sd[ok] ** 2
        sw += float(np.sum(w))
        swx += float(np.sum(w * x))
        swy += float(np.sum(w * e))
        swxx += float(np.sum(w * x * x))
        swxy += float(np.sum(w * x * e))
        chi0 += float(np.sum(w * e * e))
    if sw <= 0:
        return {}
    b = swy / sw
    chi_b = chi0 - swy * swy / sw
    det = sw * swxx - swx * swx
    if det <= 0:
        return {"bias": b, "sd_bias": 1 / math.sqrt(sw), "chi_b": chi_b, "gain_scale": 0.0}
    sb = (swxx * swy - swx * swxy) / det
    ss = (sw * swxy - swx * swy) / det
    chi_bs = chi0 - (sb * swy + ss * swxy)
    return {
        "bias": b,
        "sd_bias": 1.0 / math.sqrt(sw),
        "chi_b": chi_b,
        "scale": ss,
        "sd_scale": math.sqrt(sw / det),
        "gain_scale": chi_b - chi_bs,
        "mean_range": swx / sw,
    }


class RangeBiasFitter:
    name = "lidar_range_bias"
    signals = ("lidar_ranges", "lidar_misses")

    def fit(self, ctx: Context) -> Candidate | None:
        if not ctx.has_world:
            return None
        cur = _current(ctx, self.name)
        b = float(cur.params()["bias_m"]) if cur is not None else 0.0
        model = ctx.model
        first = _range_fit(ctx, model)
        if not first:
            return None
        # re-localise with the estimate (the pose absorbs a little of a bias) and correct
        sd = first["sd_bias"]
        step = first["bias"]
        if cur is None and abs(step) < BIAS_MIN_M:
            return None  # nothing to re-localise for (the workflow names 5 mm and more)
        for _ in range(3):
            if abs(step) < max(0.5 * sd, 2e-4):
                break
            b = min(max(b + step, -0.99), 0.99)
            model = ctx.with_effect(self.name, {"bias_m": b})
            fit = _range_fit(ctx, model)
            step, sd = fit["bias"], fit["sd_bias"]
        fit = _range_fit(ctx, model)
        # a range scale is not in the catalogue: a residual proportional to range is not a bias
        if fit.get("gain_scale", 0.0) > SCALE_REFUSE_CHI2 and abs(fit["scale"]) * fit[
            "mean_range"
        ] > 0.3 * abs(b):
            return None
        k = math.sqrt(max(1.0, fit["chi_b"] / max(1, _n_ranges(ctx, model))))
        effect = make_effect(self.name, {"bias_m": b})
        ev = (
            f"measured ranges exceed the ray cast at the reference pose by {b * 1000:+.1f} mm "
            f"on average, the same at every range (a range scale fitted on top: "
            f"{fit.get('scale', 0.0) * 100:+.3f} % +- {fit.get('sd_scale', 0.0) * 100:.3f} %) "
            "and incidence; localised with the bias: a pose shift cannot produce it in a "
            "closed room"
        )
        return _candidate(ctx, effect, {"bias_m": sd * k}, ev, self.signals)


def _n_ranges(ctx: Context, model: CarModel) -> int:
    return sum(range_residuals(ctx, i, model).e.size for i in range(len(ctx.drives)))


# ---------------------------------------------------------------------------------------------
# lidar_yaw_offset


def travel_heading(ctx: Context, model: CarModel, step: int = 3) -> tuple[FloatArray, FloatArray]:
    """Between good scans ``step`` apart (at most 0.25 s per interval) moving forward more
    than 0.1 m: the direction of travel in the localised heading frame (rad; the chord's
    direction minus half the yaw change: the rear-axle centre moves along its heading) and
    its sd."""
    angs, sds = [], []
    for i in range(len(ctx.drives)):
        d = ctx.drives[i]
        ref = ctx.reference_for(i, _params(model))
        geo = bin_geometry(ctx, i, _params(model))
        g = np.flatnonzero(ref.scan_ok)
        a, b = g[:-step], g[step:]
        dt = ref.scan_tau_s[b] - ref.scan_tau_s[a]
        keep = dt <= 0.25 * step
        a, b = a[keep], b[keep]
        pa, pb = ref.scan_pose[a], ref.scan_pose[b]
        rel = relative(pa, pb)
        chord = np.hypot(rel[:, 0], rel[:, 1])
        rev = d.reverse[np.clip(np.searchsorted(d.t_s, ref.scan_tau_s[a]), 0, d.t_s.size - 1)]
        ok = (rel[:, 0] > 0) & (chord > 0.1) & ~rev
        ang = np.arctan2(rel[:, 1], rel[:, 0]) - 0.5 * (pb[:, 2] - pa[:, 2])
        cov = np.nan_to_num(geo.scan_cov)
        lat = 0.25 * (cov[a, 0, 0] + cov[a, 1, 1] + cov[b, 0, 0] + cov[b, 1, 1])
        vyaw = cov[a, 2, 2] + cov[b, 2, 2]
        c = np.maximum(chord, 0.1)
        sd = np.sqrt((lat + 0.002**2) / c**2 + vyaw / 4.0)
        angs.append(ang[ok])
        sds.append(sd[ok])
    return np.concatenate(angs), np.concatenate(sds)


class YawOffsetFitter:
    name = "lidar_yaw_offset"
    signals = ("heading", "lidar_ranges", "scan_timing")

    def fit(self, ctx: Context) -> Candidate | None:
        if not ctx.has_world:
            return None
        cur = _current(ctx, self.name)
        off = math.radians(float(cur.params()["offset_deg"])) if cur is not None else 0.0
        ang, sd = travel_heading(ctx, ctx.model)
        if ang.size < 10:
            return None
        # direction of travel = true heading = localised heading - offset error: ang = -error
        mean, sem = _weighted_mean(ang, sd)
        # robust: the median is not pulled by a few bad intervals
        step = -float(np.median(ang)) if abs(mean - np.median(ang)) > 3 * sem else -mean
        off += step
        model = ctx.with_effect(self.name, {"offset_deg": math.degrees(off)})
        ang2, sd2 = travel_heading(ctx, model)
        m2, sem2 = _weighted_mean(ang2, sd2)
        off -= m2
        chi = float(np.sum(((ang2 - m2) / sd2) ** 2)) / max(ang2.size - 1, 1)
        sigma = sem2 * math.sqrt(max(1.0, chi))
        deg = math.degrees(off)
        lo, hi = make_effect(self.name).bounds()["offset_deg"]
        if not lo <= deg <= hi:
            return None
        effect = make_effect(self.name, {"offset_deg": deg})
        yr = ctx.evaluate(ctx.model).get("yaw_response")
        yr_txt = f" (yaw_response gap {yr.gap:.2f})" if yr is not None else ""
        ev = (
            f"the localised heading differs from the direction of travel by a constant "
            f"{deg:+.2f} deg over {ang.size} scan intervals, independent of speed and turn, while "
            f"the car turns as the model predicts under the recorded steering{yr_txt}: a "
            "mounting error of the lidar, not steering_offset (which makes the car really "
            "turn: gyro, pulses and poses agree)"
        )
        return _candidate(ctx, effect, {"offset_deg": math.degrees(sigma)}, ev, self.signals)


# ---------------------------------------------------------------------------------------------
# lidar_latency and motion_skew


def skew_rate_gain(ctx: Context, model: CarModel) -> tuple[float, float]:
    """Regress, per scan, the range residuals on ``J_yaw (k / n - 1/2)``: the scan's apparent
    rotation over one period (rad); then the slope of that against ``yaw rate x period``:
    1 when the bins are measured one after the other and the model says they are not, 0
    when the model's timing of the bins is right.  Returns (gain, sd)."""
    xs, ys, ws = [], [], []
    for i, d in enumerate(ctx.drives):
        rr = range_residuals(ctx, i, model)
        g = rr.geo
        s = rr.sel
        ok = np.abs(rr.e / rr.sd) < Z_CAP
        s, e, sd = s[ok], rr.e[ok], rr.sd[ok]
        frac = g.bin[s] / g.n_bins - 0.5
        a = g.jac[s, 2] * frac
        w = 1.0 / sd**2
        scan = g.scan[s]
        num = np.bincount(scan, weights=w * a * e)
        den = np.bincount(scan, weights=w * a * a)
        uniq = np.flatnonzero(den > 0)
        rot = num[uniq] / den[uniq]  # apparent rotation over the scan, rad
        var = 1.0 / den[uniq]
        period = np.array([d.scans[j].period_s for j in uniq])
        rate = np.zeros(len(d.scans))
        first = np.searchsorted(g.scan, uniq)
        rate[uniq] = np.radians(g.yaw_rate_dps[first])
        xs.append(rate[uniq] * period)
        ys.append(rot)
        ws.append(1.0 / (var + 1e-8))
    x, y, w = np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)
    sxx = float(np.sum(w * x * x))
    if sxx <= 0:
        return 0.0, math.inf
    gain = float(np.sum(w * x * y)) / sxx
    res = y - gain * x
    chi = float(np.sum(w * res * res)) / max(x.size - 1, 1)
    return gain, math.sqrt(max(chi, 1.0) / sxx)


class LatencyFitter:
    name = "lidar_latency"
    signals = ("scan_timing", "gyro", "pulses", "heading", "yaw_response", "speed_response")

    def fit(self, ctx: Context) -> Candidate | None:
        if not ctx.has_world:
            return None

        # fitted on the lidar's own timing signal, its yaw and cross-track components (the
        # along-track one carries the Hall pulses' 2 cm steps; the odometry comparisons are
        # summed in the likelihood ratio, not in the fit: their windows do not resolve ms)
        def chi2(latency: float) -> float:
            model = ctx.with_effect(self.name, {"latency_s": latency})
            tot = 0.0
            for i in range(len(ctx.drives)):
                # the search only moves the current reference's poses in time: exact without
                # motion skew (a latency moves no bin), and no localisation per step with it
                # (a latency then also moves the bins along the dead reckoning, a little)
                t = timing_residuals(ctx, i, model, shift_from=ctx.model)
                if t:
                    tot += float(np.sum((t["yaw"] / t["sd_yaw"]) ** 2))
                    tot += float(np.sum((t["cross"] / t["sd_cross"]) ** 2))
            return tot

        x, _, _ = fit_scalar(chi2, 0.0, 0.3, n_grid=7, iters=14)
        # the 1-sigma from a parabola through +-5 ms (the chi2 is smooth on that scale)
        h = 0.005
        xa = max(x, h)
        fa, fm, fb = chi2(xa - h), chi2(xa), chi2(xa + h)
        curv = (fa + fb - 2 * fm) / h**2
        sigma = math.sqrt(2.0 / curv) if curv > 0 else math.inf
        effect = make_effect(self.name, {"latency_s": max(0.0, x)})
        t0 = ctx.evaluate(ctx.model).get("scan_timing")
        t1 = ctx.evaluate(ctx.model.with_effects([effect])).get("scan_timing")
        g0 = t0.gap if t0 is not None else float("nan")
        g1 = t1.gap if t1 is not None else float("nan")
        gain, gsd = skew_rate_gain(ctx, ctx.model.with_effects([effect]))
        ev = (
            f"the localised poses lag the odometry-propagated poses by {x * 1000:.1f} ms "
            f"(v * latency along the track, w * latency in yaw; scan_timing gap {g0:.2f} -> "
            f"{g1:.2f}); the scans are not distorted: their apparent rotation along the bins "
            f"follows the yaw rate with gain {gain:.2f} +- {gsd:.2f} (0 without motion_skew)"
        )
        return _candidate(ctx, effect, {"latency_s": sigma}, ev, self.signals)


class MotionSkewFitter:
    name = "motion_skew"
    signals = ("lidar_ranges", "scan_timing", "gyro", "pulses")

    def fit(self, ctx: Context) -> Candidate | None:
        if not ctx.has_world or _params(ctx.model).motion_skew:
            return None
        gain, gsd = skew_rate_gain(ctx, ctx.model)
        # no distortion that follows the yaw rate: not worth localising every scan again
        if gain < SKEW_MIN_GAIN or gain < 5.0 * gsd:
            return None
        effect = make_effect(self.name, {})
        model = ctx.model.with_effects([effect])
        gain1, gsd1 = skew_rate_gain(ctx, model)
        ev = (
            f"each scan is distorted along its bins: its apparent rotation follows the yaw rate "
            f"times the period with gain {gain:.2f} +- {gsd:.2f} (0 when the model times the "
            f"bins right); de-skewed (bin k at T + k period / n) the gain is "
            f"{gain1:.2f} +- {gsd1:.2f}; a latency shifts the whole scan and does not distort it"
        )
        return _candidate(ctx, effect, {}, ev, self.signals)


# ---------------------------------------------------------------------------------------------
# dropouts


@dataclass(eq=False)
class MissCells:
    """Misses per fine (incidence, range) cell: counts and the cells' mean covariates."""

    n: FloatArray
    k: FloatArray
    inc: FloatArray
    r: FloatArray
    p_valid: FloatArray


def miss_cells(ctx: Context, model: CarModel) -> MissCells:
    key = ("lidar.misscells", _geometry_key(_params(model)), model.car.lidar_range_noise)
    if key in ctx.cache:
        cached: MissCells = ctx.cache[key]
        return cached
    ni, nr = 90, 125  # 1 deg x 0.1 m
    parts = [miss_data(ctx, i, model) for i in range(len(ctx.drives))]
    r = np.concatenate([p.r for p in parts])
    inc = np.concatenate([p.inc for p in parts])
    miss = np.concatenate([p.miss for p in parts]).astype(np.float64)
    pv = np.concatenate([p.p_valid for p in parts])
    c = np.clip((inc / 1.0).astype(np.int64), 0, ni - 1) * nr + np.clip(
        (r / 0.1).astype(np.int64), 0, nr - 1
    )
    n = np.bincount(c, minlength=ni * nr).astype(np.float64)
    used = n > 0
    nn = n[used]

    def mean(x: FloatArray) -> FloatArray:
        return np.asarray(np.bincount(c, weights=x, minlength=ni * nr)[used] / nn)

    k = np.asarray(np.bincount(c, weights=miss, minlength=ni * nr)[used], dtype=np.float64)
    cells = MissCells(nn, k, mean(inc), mean(r), mean(pv))
    ctx.cache[key] = cells
    return cells


DROPOUT_KINDS = {
    # name: (threshold parameter, threshold grid, the covariate's end, the other kind)
    "lidar_incidence_dropout": (
        "threshold_deg",
        np.arange(0.0, 86.0, 1.0),
        90.0,
        "lidar_range_dropout",
    ),
    "lidar_range_dropout": ("start_m", np.arange(0.0, 11.6, 0.1), 12.0, "lidar_incidence_dropout"),
}


def _term(cells: MissCells, kind: str, t: float, s: float) -> FloatArray:
    x = cells.inc if kind == "lidar_incidence_dropout" else cells.r
    end = DROPOUT_KINDS[kind][2]
    return np.asarray(s * np.maximum(0.0, x - t) / (end - t), dtype=np.float64)


def _ll_rows(cells: MissCells, q: FloatArray, h: FloatArray, s: FloatArray) -> FloatArray:
    """Binomial log-likelihood per row of p = 1 - (1 - min(1, q + s h)) p_valid."""
    pre = np.minimum(1.0, q[None, :] + s[:, None] * h)
    p = np.clip(1.0 - (1.0 - pre) * cells.p_valid, 1e-12, 1.0 - 1e-12)
    return np.asarray(np.sum(cells.k * np.log(p) + (cells.n - cells.k) * np.log1p(-p), axis=1))


def fit_dropout(
    cells: MissCells, base: float, kind: str, fixed: dict[str, tuple[float, float]]
) -> tuple[float, float, float]:
    """Fit one dropout kind's (threshold, slope) by profile likelihood (every threshold of a
    grid at once, the slope by golden section, then a finer grid around the best) with the
    other kind's (threshold, slope) fixed (``fixed[other]``; absent: no such term).
    Returns (threshold, slope, log-likelihood)."""
    _, grid, end, other = DROPOUT_KINDS[kind]
    q = np.full(cells.n.shape, base)
    if other in fixed:
        q = q + _term(cells, other, fixed[other][0], fixed[other][1])
    x = cells.inc if kind == "lidar_incidence_dropout" else cells.r
    ll0 = float(_ll_rows(cells, q, np.zeros((1, x.size)), np.zeros(1))[0])

    def profile(ts: FloatArray) -> tuple[FloatArray, FloatArray]:
        h = np.maximum(0.0, x[None, :] - ts[:, None]) / (end - ts[:, None])
        a = np.zeros(ts.size)
        b = np.full(ts.size, 3.0)
        g = (math.sqrt(5) - 1) / 2
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = _ll_rows(cells, q, h, c), _ll_rows(cells, q, h, d)
        for _ in range(32):
            left = fc > fd  # the maximum is in [a, d]
            b = np.where(left, d, b)
            a = np.where(left, a, c)
            nc = np.where(left, b - g * (b - a), d)
            nd = np.where(left, c, a + g * (b - a))
            fnew = _ll_rows(cells, q, h, np.where(left, nc, nd))
            fc, fd = np.where(left, fnew, fd), np.where(left, fc, fnew)
            c, d = nc, nd
        s = 0.5 * (a + b)
        return s, _ll_rows(cells, q, h, s)

    s1, f1 = profile(grid)
    k = int(np.argmax(f1))
    step = float(grid[1] - grid[0])
    fine = np.linspace(max(0.0, grid[k] - step), min(end - 1.0, grid[k] + step), 21)
    s2, f2 = profile(fine)
    j = int(np.argmax(f2))
    if f2[j] >= f1[k]:
        t, s, f = float(fine[j]), float(s2[j]), float(f2[j])
    else:
        t, s, f = float(grid[k]), float(s1[k]), float(f1[k])
    if f <= ll0:
        return 0.0, 0.0, ll0
    return t, s, f


def dropout_ll(cells: MissCells, base: float, terms: dict[str, tuple[float, float]]) -> float:
    q = np.full(cells.n.shape, base)
    for kind, (t, s) in terms.items():
        q = q + _term(cells, kind, t, s)
    return float(_ll_rows(cells, q, np.zeros((1, q.size)), np.zeros(1))[0])


def joint_dropout(
    ctx: Context, cells: MissCells, base: float
) -> dict[str, tuple[float, float, float]]:
    """Both kinds regressed jointly (alternating profile fits): {kind: (threshold, slope,
    log-likelihood)}; cached per cell table."""
    key = ("lidar.joint_dropout", id(cells))
    if key in ctx.cache:
        cached: dict[str, tuple[float, float, float]] = ctx.cache[key]
        return cached
    fixed: dict[str, tuple[float, float]] = {}
    out: dict[str, tuple[float, float, float]] = {}
    for _ in range(2):
        for kind in DROPOUT_KINDS:
            t, s, f = fit_dropout(cells, base, kind, fixed)
            if s > 0:
                fixed[kind] = (t, s)
            else:
                fixed.pop(kind, None)
            out[kind] = (t, s, f)
    ctx.cache[key] = out
    return out


def _curvature_sd(f: Any, x: float, h: float) -> float:
    f0, f1, f2 = f(x), f(x - h), f(x + h)
    curv = -(f1 + f2 - 2.0 * f0) / (h * h)
    return 1.0 / math.sqrt(curv) if curv > 0 else math.inf


class DropoutFitter:
    signals = ("lidar_misses",)

    def __init__(self, name: str) -> None:
        self.name = name

    def fit(self, ctx: Context) -> Candidate | None:
        if not ctx.has_world:
            return None
        cells = miss_cells(ctx, ctx.model)
        base = ctx.model.car.lidar_miss_probability
        tname, _, _, other = DROPOUT_KINDS[self.name]
        fixed: dict[str, tuple[float, float]] = {}
        for e in ctx.model.effects:
            if e.name == other:
                pv = e.params()
                fixed[other] = (float(pv[DROPOUT_KINDS[other][0]]), float(pv["slope"]))
        t, s, _ = fit_dropout(cells, base, self.name, fixed)
        if s <= 0.0:
            return None

        def ll(tt: float, ss: float) -> float:
            return dropout_ll(cells, base, {**fixed, self.name: (tt, ss)})

        sd_s = _curvature_sd(lambda v: ll(t, v), s, 0.01 * max(s, 0.05))
        ht = 0.5 if self.name == "lidar_incidence_dropout" else 0.05
        sd_t = _curvature_sd(lambda v: ll(v, s), t, ht)
        effect = make_effect(self.name, {tname: t, "slope": s})
        joint = joint_dropout(ctx, cells, base)
        ji, jr = joint["lidar_incidence_dropout"], joint["lidar_range_dropout"]
        rate = float(np.sum(cells.k) / max(float(np.sum(cells.n)), 1.0))
        what = "incidence" if self.name == "lidar_incidence_dropout" else "range"
        unit = "deg" if what == "incidence" else "m"
        ev = (
            f"the miss rate ({rate * 100:.1f} % of {int(np.sum(cells.n))} bins; the model: "
            f"{base * 100:.0f} %) rises with {what} above {t:.2f} {unit} (slope {s:.3f}); "
            f"misses regressed on incidence and range jointly: incidence from "
            f"{ji[0]:.1f} deg slope {ji[1]:.3f}, range from {jr[0]:.2f} m slope {jr[1]:.3f}"
        )
        return _candidate(ctx, effect, {tname: sd_t, "slope": sd_s}, ev, self.signals)


for _f in (
    YawOffsetFitter(),
    RangeBiasFitter(),
    LatencyFitter(),
    MotionSkewFitter(),
    DropoutFitter("lidar_incidence_dropout"),
    DropoutFitter("lidar_range_dropout"),
):
    register_fitter(_f)  # type: ignore[arg-type]
