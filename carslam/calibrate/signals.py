"""The odometry and motion signals, and the fitters of the eight non-lidar effects.

Every comparison is made over **windows** of the reference: ``WINDOW_SCANS`` consecutive
intervals between localised scans (about 0.7 s), snapped to the odometry samples nearest the
scans' times.  Over a window the reference gives the yaw change and the path length of the
rear-axle centre (from the localised poses, no odometry sensor involved) and, from the 100 Hz
reference, the speed profile and the total variation of the speed (``int |a| dt``).  Standstill
samples (no Hall pulse on either wheel for 0.5 s around them) are where the car cannot turn.

=====================  =====================================================================
signal                 measured vs. the model's prediction (its own noise in the sigma)
=====================  =====================================================================
``gyro``               standstill samples: gyro vs ``offsets(t)`` (sigma 0.1 deg/s); moving
                       windows: mean gyro vs ``scale * dyaw_ref / T + offsets(t_mid)`` (sigma:
                       gyro noise / sqrt(n) and the reference's yaw uncertainty / T)
``wheel_speed``        mean over the window of ``E[trunc(|s 100 v_seen + N(0, 1)|)]`` with
                       ``v_seen = |v_ref| + slip |a_ref|`` (the truncation toward zero is in the
                       prediction: 0.37 cm/s at standstill, -0.5 cm/s when moving)
``pulses``             mean of both wheels' pulse distance vs reference path + ``slip int|a|``
                       (sigma: the floor quantisation, 0.29 pulse, and the reference's path error)
``wheel_speed_steps``  the 100 Hz wheel_speed around each throttle step vs
                       ``c0 + c1 E[trunc(...)]`` of the model's ``|v| + slip |a|`` under the
                       recorded commands (``c0``, ``c1`` fitted per segment: only the shape;
                       slip makes the reading jump at the step, see
                       :class:`WheelSpeedStepsSignal`)
``speed_response``     reference mean speed vs the model's speed under the recorded DRIVE_CMDs
                       (throttle table -> target, first-order lag ``speed_tau_s``; enable = 0 ->
                       0)
``yaw_response``       reference yaw rate vs ``v_ref tan(delta) / l`` with ``delta`` the model's
                       wheel angle under the recorded steering (0.45 deg/% + offset, lag
                       ``steering_tau_s``)
``heading``            direction of travel in the reference's (lidar's) heading frame vs half the
                       yaw change (the rear-axle centre moves along its heading): 0 unless the
                       lidar's yaw is wrong
=====================  =====================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.calibrate.drive import Drive
from carslam.calibrate.fitters import (
    Candidate,
    Context,
    Fitter,
    SignalResult,
    fit_linear,
    fit_scalar,
    register_fitter,
    register_signal,
)
from carslam.calibrate.reference import LidarParams, Reference, standstill_mask
from carslam.sim.effects import make_effect
from carslam.sim.model import CarModel, CarParams

FloatArray = npt.NDArray[np.float64]

WINDOW_SCANS = 4  #: scan intervals per comparison window
#: the wheel signals' windows are longer: their reference is the path length, whose error
#: does not grow with the window, while slip's excess grows with a whole acceleration phase
WHEEL_WINDOW_SCANS = 8
STILL_HOLD_S = 0.5
#: the wheel_speed_steps segments: from STEP_PRE_S before a throttle step to STEP_POST_S
#: after it (about 3 speed lags: the rise's shape pins the reading's scale); steps of the
#: model's |acceleration| smaller than STEP_MIN_M_S2 are not used
STEP_PRE_S = 0.3
STEP_POST_S = 1.0
STEP_MIN_M_S2 = 0.2
ODOMETRY_PERIOD_S = 0.01
#: the reference's path error per window end beyond its covariance (interpolation between
#: the scan and the odometry sample it is snapped to), m
PATH_FLOOR_M = 0.002
YAW_FLOOR_RAD = math.radians(0.03)
#: the lateral error of a localised position beyond its covariance (heading signal), m
LATERAL_FLOOR_M = 0.003


# ---------------------------------------------------------------------------------------------
# per-drive quantities (depend on the reference, i.e. on the lidar terms)


@dataclass
class Windows:
    """Comparison windows of one drive (see the module docstring)."""

    a: npt.NDArray[np.int64]  #: odometry index of the window start
    b: npt.NDArray[np.int64]  #: ... end
    t0: FloatArray
    t1: FloatArray
    dyaw: FloatArray  #: reference yaw change, rad
    path: FloatArray  #: reference path length, m
    dx: FloatArray  #: displacement in the start pose's frame
    dy: FloatArray
    sd_yaw: FloatArray
    sd_path: FloatArray
    tv_speed: FloatArray  #: int |a_ref| dt over the window
    # per 100 Hz sample
    v_ref: FloatArray  #: signed reference speed
    a_ref: FloatArray
    still: npt.NDArray[np.bool_]


def _smooth(x: FloatArray, n: int) -> FloatArray:
    if n <= 1:
        return x
    k = np.ones(n) / n
    pad = np.concatenate([np.full(n // 2, x[0]), x, np.full(n - 1 - n // 2, x[-1])])
    return np.convolve(pad, k, mode="valid")


def still_mask(drive: Drive, hold_s: float = STILL_HOLD_S) -> npt.NDArray[np.bool_]:
    """No Hall pulse on either wheel within hold_s on both sides of the sample."""
    return standstill_mask(drive, hold_s)


def windows(drive: Drive, ref: Reference, n_scans: int = WINDOW_SCANS) -> Windows:
    t = drive.t_s
    good = np.flatnonzero(ref.scan_ok)
    tau = ref.scan_tau_s[good]
    sp = ref.scan_pose[good]
    chord = np.hypot(np.diff(sp[:, 0]), np.diff(sp[:, 1]))
    # a chord between two noisy positions is too long on average by var / (2 chord): remove
    # the covariances' share (it would read as the wheels under-reading)
    # (localised scans only: a SLAM reference's poses are not independent per scan)
    if ref.source == "world":
        cv = ref.scan_cov[good]
        var = 0.5 * (cv[:-1, 0, 0] + cv[:-1, 1, 1] + cv[1:, 0, 0] + cv[1:, 1, 1])
        chord = np.sqrt(np.maximum(chord**2 - var, 0.0))
    dtau = np.maximum(np.diff(tau), 1e-6)
    # the reference speed: each scan interval's chord speed, signed by the reverse bit
    j = np.clip(np.searchsorted(tau, t, side="right") - 1, 0, max(chord.size - 1, 0))
    v = (chord / dtau)[j] * np.where(drive.reverse, -1.0, 1.0)
    v[(t < tau[0]) | (t > tau[-1])] = 0.0
    still = still_mask(drive)
    v[still] = 0.0
    v = _smooth(v, 9)
    a = _smooth(np.gradient(v, t), 5)
    a[still] = 0.0
    cum_chord = np.concatenate([[0.0], np.cumsum(chord)])
    # consecutive good scans less than 0.4 s apart, grouped WINDOW_SCANS at a time
    starts: list[int] = []
    i = 0
    while i + n_scans < good.size:
        if np.all(dtau[i : i + n_scans] < 0.4):
            starts.append(i)
            i += n_scans
        else:
            i += 1
    s_idx = np.array(starts, dtype=np.int64)
    e_idx = s_idx + n_scans
    t0, t1 = tau[s_idx], tau[e_idx]
    ia = np.clip(np.searchsorted(t, t0), 0, t.size - 1)
    ib = np.clip(np.searchsorted(t, t1), 0, t.size - 1)
    pa, pb = sp[s_idx], sp[e_idx]
    c, s = np.cos(pa[:, 2]), np.sin(pa[:, 2])
    ddx, ddy = pb[:, 0] - pa[:, 0], pb[:, 1] - pa[:, 1]
    ga, gb = good[s_idx], good[e_idx]
    cov = ref.scan_cov
    sd_yaw = np.sqrt(cov[ga, 2, 2] + cov[gb, 2, 2] + 2 * YAW_FLOOR_RAD**2)
    sd_path = np.sqrt(
        0.5 * (cov[ga, 0, 0] + cov[ga, 1, 1] + cov[gb, 0, 0] + cov[gb, 1, 1]) + 2 * PATH_FLOOR_M**2
    )
    dt = np.concatenate([[0.0], np.diff(t)])
    cum_tv = np.cumsum(np.abs(a) * dt)
    return Windows(
        a=ia,
        b=ib,
        t0=t0,
        t1=t1,
        dyaw=pb[:, 2] - pa[:, 2],
        path=cum_chord[e_idx] - cum_chord[s_idx],
        dx=c * ddx + s * ddy,
        dy=-s * ddx + c * ddy,
        sd_yaw=sd_yaw,
        sd_path=sd_path,
        tv_speed=np.interp(t1, t, cum_tv) - np.interp(t0, t, cum_tv),
        v_ref=v,
        a_ref=a,
        still=still,
    )


def drive_windows(
    ctx: Context, i: int, model: CarModel, n_scans: int = WINDOW_SCANS
) -> tuple[Reference, Windows]:
    params = LidarParams.from_model(model)
    key = ("windows", i, params, n_scans)
    if key not in ctx.cache:
        ref = ctx.reference_for(i, params)
        ctx.cache[key] = (ref, windows(ctx.drives[i], ref, n_scans))
    out: tuple[Reference, Windows] = ctx.cache[key]
    return out


def _cum(t: FloatArray, x: FloatArray, dt: FloatArray) -> FloatArray:
    """Cumulative integral of the samples x at times t (trapezoid; a sample is the value at
    its instant: a rectangle rule would shift everything by half a sample, 5 ms)."""
    step = np.diff(t)
    inc = 0.5 * (x[1:] + x[:-1]) * step
    inc[dt[1:] <= 0] = 0.0  # across an epoch start (reset): no integral
    return np.concatenate([[0.0], np.cumsum(inc)])


def _window_mean(cum: FloatArray, w: Windows, t: FloatArray) -> FloatArray:
    """Mean over each window of the quantity whose cumulative integral at ``t`` is ``cum``."""
    return (np.interp(w.t1, t, cum) - np.interp(w.t0, t, cum)) / np.maximum(w.t1 - w.t0, 1e-9)


def _xvars(drive: Drive, w: Windows) -> dict[str, FloatArray]:
    T = np.maximum(w.t1 - w.t0, 1e-9)
    return {
        "speed_m_s": w.path / T,
        "yaw_rate_dps": np.degrees(w.dyaw / T),
        "abs_yaw_rate_dps": np.abs(np.degrees(w.dyaw / T)),
        "accel_m_s2": w.tv_speed / T,
        "boot_s": 0.5 * (drive.boot_s[w.a] + drive.boot_s[w.b]),
    }


# ---------------------------------------------------------------------------------------------
# the model's predictions


def trunc_abs_mean(mu: FloatArray, sigma: float) -> FloatArray:
    """E[floor(|mu + N(0, sigma)|)] (the firmware's truncation toward zero), elementwise."""
    mu = np.abs(np.asarray(mu, dtype=np.float64))
    if sigma <= 0:
        return np.floor(mu)
    out = mu - 0.5
    small = mu < 6.0 * sigma + 1.0
    if np.any(small):
        m = mu[small][:, None]
        k = np.arange(1, int(6 * sigma + 8))[None, :]
        # P(|X| >= k) = P(X >= k) + P(X <= -k)
        p = 0.5 * (
            _erfc((k - m) / (sigma * math.sqrt(2))) + _erfc((k + m) / (sigma * math.sqrt(2)))
        )
        out[small] = p.sum(axis=1)
    return out


def trunc_abs_var(mu: FloatArray, sigma: float) -> FloatArray:
    """Var[floor(|mu + N(0, sigma)|)], elementwise: ``sigma^2 + 1/12`` when moving, much less
    at standstill (0.33 for sigma 1: the reading is 0 two thirds of the time)."""
    mu = np.abs(np.asarray(mu, dtype=np.float64))
    out = np.full(mu.shape, sigma**2 + 1.0 / 12.0)
    if sigma <= 0:
        return np.full(mu.shape, 1.0 / 12.0)
    small = mu < 6.0 * sigma + 1.0
    if np.any(small):
        m = mu[small][:, None]
        k = np.arange(1, int(12 * sigma + 14))[None, :]
        p = 0.5 * (
            _erfc((k - m) / (sigma * math.sqrt(2))) + _erfc((k + m) / (sigma * math.sqrt(2)))
        )
        # X >= 0 integer: E[X] = sum P(X >= k), E[X^2] = sum (2k - 1) P(X >= k)
        e1 = p.sum(axis=1)
        out[small] = np.maximum(((2 * k - 1) * p).sum(axis=1) - e1**2, 1e-3)
    return out


def _erfc(x: FloatArray) -> FloatArray:
    """Complementary error function (W. J. Cody's rational approximation via math.erfc)."""
    return np.vectorize(math.erfc, otypes=[np.float64])(x)


def lag_response(
    t_cmd: FloatArray,
    target: FloatArray,
    tau_s: float,
    t_query: FloatArray,
    x0: float = 0.0,
    *,
    variation: bool = False,
) -> FloatArray:
    """A first-order lag with time constant ``tau_s`` following a piecewise-constant target
    (``target[i]`` from ``t_cmd[i]`` on), evaluated at ``t_query``.

    ``variation``: instead, the total variation ``int |dx/dt| dt`` from the start to each
    query time, exact (within a segment the lag moves monotonically toward its target, so the
    variation is the sum of the segments' |changes|, whatever the sampling)."""
    if t_cmd.size == 0:
        return np.zeros(t_query.size) if variation else np.full(t_query.size, x0)
    change = np.concatenate([[True], np.diff(target) != 0])
    tc, u = t_cmd[change], target[change]
    x_start = np.empty(tc.size)
    x = x0
    for k in range(tc.size):
        x_start[k] = x
        if k + 1 < tc.size:
            d = tc[k + 1] - tc[k]
            x = u[k] + (x - u[k]) * (math.exp(-d / tau_s) if tau_s > 0 else 0.0)
    j = np.searchsorted(tc, t_query, side="right") - 1
    out = np.full(t_query.size, x0)
    ok = j >= 0
    jj = j[ok]
    d = t_query[ok] - tc[jj]
    decay = np.exp(-d / tau_s) if tau_s > 0 else np.zeros(d.size)
    out[ok] = u[jj] + (x_start[jj] - u[jj]) * decay
    if not variation:
        return out
    cum = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(x_start)))])
    tv = np.zeros(t_query.size)
    tv[ok] = cum[jj] + np.abs(out[ok] - x_start[jj])
    return tv


def _throttle_speed(car: CarParams, throttle: FloatArray) -> FloatArray:
    a = np.minimum(np.abs(throttle), car.throttle_table_pct[-1])
    v = np.interp(a, car.throttle_table_pct, car.throttle_table_m_s)
    return np.where(throttle < 0, -v, v)


def _command_times(drive: Drive) -> FloatArray:
    """When a DRIVE_CMD acts: the next 1 ms of the STM32's control loop."""
    return np.ceil(drive.commands_t_s * 1000.0 - 1e-6) / 1000.0


def _speed_target(drive: Drive, model: CarModel) -> tuple[FloatArray, FloatArray, float]:
    """The command times, the model's target speed from each on, and its lag ``tau_s``."""
    car, terms = model.car, model.terms()
    cmd = drive.commands
    target = np.where(cmd[:, 3] > 0, _throttle_speed(car, cmd[:, 1]), 0.0)
    return _command_times(drive), target, terms.speed_tau_s(car.speed_tau_s)


def predicted_speed(drive: Drive, model: CarModel) -> FloatArray:
    """The model's signed speed at the odometry times under the recorded DRIVE_CMDs."""
    tc, target, tau_s = _speed_target(drive, model)
    return lag_response(tc, target, tau_s, drive.t_s)


def predicted_motion(drive: Drive, model: CarModel) -> tuple[FloatArray, FloatArray]:
    """The model's signed speed and its acceleration at the odometry times, exact: the
    acceleration is ``(target - v) / tau`` of the command in force (it jumps at a throttle
    step; a finite difference of the 100 Hz speed would spread that jump over two samples at
    half its height)."""
    tc, target, tau_s = _speed_target(drive, model)
    v = lag_response(tc, target, tau_s, drive.t_s)
    if tc.size == 0 or tau_s <= 0:
        return v, np.zeros(drive.t_s.size)
    j = np.searchsorted(tc, drive.t_s, side="right") - 1
    u = np.where(j >= 0, target[np.maximum(j, 0)], 0.0)
    a: FloatArray = (u - v) / tau_s
    return v, a


def predicted_acceleration(drive: Drive, model: CarModel) -> FloatArray:
    """The model's acceleration at the odometry times (:func:`predicted_motion`)."""
    return predicted_motion(drive, model)[1]


def acceleration_steps(drive: Drive, model: CarModel, min_step_m_s2: float) -> FloatArray:
    """Times at which the model's |acceleration| jumps by at least ``min_step_m_s2`` (a
    throttle step: the speed is continuous there, its rate of change is not)."""
    tc, target, tau_s = _speed_target(drive, model)
    if tc.size < 2 or tau_s <= 0:
        return np.zeros(0)
    ch = np.flatnonzero(np.diff(target) != 0) + 1
    v = lag_response(tc, target, tau_s, tc[ch])
    step = np.abs(np.abs(target[ch] - v) - np.abs(target[ch - 1] - v)) / tau_s
    out: FloatArray = tc[ch][step >= min_step_m_s2]
    return out


def predicted_speed_variation(drive: Drive, model: CarModel) -> FloatArray:
    """``int |a| dt`` of the model's speed from the start to each odometry time (exact)."""
    car, terms = model.car, model.terms()
    cmd = drive.commands
    target = np.where(cmd[:, 3] > 0, _throttle_speed(car, cmd[:, 1]), 0.0)
    tau_s = terms.speed_tau_s(car.speed_tau_s)
    return lag_response(_command_times(drive), target, tau_s, drive.t_s, variation=True)


def predicted_wheel_angle(drive: Drive, model: CarModel) -> FloatArray:
    """The model's wheel angle (rad) at the odometry times under the recorded steering."""
    car, terms = model.car, model.terms()
    cmd = drive.commands
    instr = np.where(cmd[:, 3] > 0, cmd[:, 2], 0.0)
    target = np.radians(car.max_steering_deg * instr / 100.0 + terms.steering_offset_deg)
    x0 = math.radians(terms.steering_offset_deg)
    return lag_response(
        _command_times(drive), target, terms.steering_tau_s(car.steering_tau_s), drive.t_s, x0
    )


def gyro_offsets_dps(terms: Any, boot_s: FloatArray) -> FloatArray:
    """The model's gyro offset at each time since boot (the catalogue's offsets are affine in
    t: bias + drift t / 60)."""
    o0 = terms.gyro_offset_dps(0.0)
    return o0 + (terms.gyro_offset_dps(60.0) - o0) * boot_s / 60.0


# ---------------------------------------------------------------------------------------------
# signals

#: the effects that move the localised poses (every window-based signal depends on them)
POSE_EFFECTS = ("lidar_yaw_offset", "lidar_range_bias", "lidar_latency", "motion_skew")


def _concat(parts: list[dict[str, FloatArray]]) -> dict[str, FloatArray]:
    keys = set.intersection(*(set(p) for p in parts)) if parts else set()
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


class GyroSignal:
    name = "gyro"
    depends_on = ("gyro_bias", "gyro_scale", "gyro_bias_drift", *POSE_EFFECTS)

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        car, terms = model.car, model.terms()
        sigma_g = math.hypot(car.gyro_noise_dps, 1.0 / car.gyro_lsb_per_dps / math.sqrt(12))
        zs, raws, xs = [], [], []
        for i, d in enumerate(ctx.drives):
            _, w = drive_windows(ctx, i, model)
            off = gyro_offsets_dps(terms, d.boot_s)
            # standstill samples
            st = np.flatnonzero(w.still)
            r_st = d.gyro_dps[st] - off[st]
            # moving windows (those not entirely standing)
            cg = _cum(d.t_s, d.gyro_dps, d.dt_s)
            T = np.maximum(w.t1 - w.t0, 1e-9)
            mean_g = _window_mean(cg, w, d.t_s)
            co = _cum(d.t_s, off, d.dt_s)
            pred = terms.gyro_scale * np.degrees(w.dyaw) / T + _window_mean(co, w, d.t_s)
            n = np.maximum(w.b - w.a, 1)
            # (the sigma does not depend on the model's terms: a fitted parameter cannot buy a
            # larger sigma)
            sd = np.sqrt(sigma_g**2 / n + (np.degrees(w.sd_yaw) / T) ** 2)
            moving = ~(w.still[w.a] & w.still[w.b])
            r_mv = (mean_g - pred)[moving]
            zs += [r_st / sigma_g, r_mv / sd[moving]]
            raws += [r_st, r_mv]
            xw = _xvars(d, w)
            xs.append(
                {
                    k: np.concatenate(
                        [
                            np.zeros(st.size) if k != "boot_s" else d.boot_s[st],
                            v[moving],
                        ]
                    )
                    for k, v in xw.items()
                }
            )
        return SignalResult(
            self.name, np.concatenate(zs), np.concatenate(raws), "deg/s", _concat(xs)
        )


def _wheel_parts(
    ctx: Context, i: int, model: CarModel
) -> tuple[Drive, Windows, FloatArray, FloatArray]:
    """The speed the wheel sensors see, ``|v_ref| + slip |a|``, per sample, and ``int |a| dt``
    per window.  ``a`` is the acceleration of the model's speed under the recorded commands
    (differentiating the localised positions twice is far too noisy); the speed itself is the
    reference's."""
    d = ctx.drives[i]
    _, w = drive_windows(ctx, i, model, WHEEL_WINDOW_SCANS)
    slip = model.terms().slip_s
    tau_s = model.terms().speed_tau_s(model.car.speed_tau_s)
    key = ("accel", i, LidarParams.from_model(model), tau_s, WHEEL_WINDOW_SCANS)
    if key not in ctx.cache:
        if d.commands.shape[0]:
            a = np.abs(predicted_acceleration(d, model))
            cum = predicted_speed_variation(d, model)
        else:
            a = np.abs(w.a_ref)
            dt = np.concatenate([[0.0], np.diff(d.t_s)])
            cum = np.cumsum(a * dt)
        ctx.cache[key] = (a, np.interp(w.t1, d.t_s, cum) - np.interp(w.t0, d.t_s, cum))
    a, tv = ctx.cache[key]
    return d, w, np.abs(w.v_ref) + slip * a, tv


class WheelSpeedSignal:
    name = "wheel_speed"
    depends_on = ("encoder_scale", "wheel_slip", "velocity_lag", *POSE_EFFECTS)

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        car, terms = model.car, model.terms()
        sig = car.wheel_speed_noise_cm_s
        zs, raws, xs = [], [], []
        for i in range(len(ctx.drives)):
            d, w, v_seen, _ = _wheel_parts(ctx, i, model)
            mu = terms.wheel_speed_scale * 100.0 * v_seen
            expect = np.minimum(trunc_abs_mean(mu, sig), 255.0)
            cm = _cum(d.t_s, d.wheel_speed_cm_s, d.dt_s)
            ce = _cum(d.t_s, expect, d.dt_s)
            T = np.maximum(w.t1 - w.t0, 1e-9)
            r = _window_mean(cm, w, d.t_s) - _window_mean(ce, w, d.t_s)
            n = np.maximum(w.b - w.a, 1)
            # the reference's path error seen at the measured ratio of wheel_speed to path
            # (not the model's scale: a fitted parameter cannot buy a larger sigma)
            ratio = float(np.sum(d.wheel_speed_cm_s * d.dt_s)) / max(
                100.0 * float(np.sum(w.path)) * float(np.sum(d.dt_s)) / float(np.sum(T)), 1e-9
            )
            sd = np.sqrt((sig**2 + 1.0 / 12.0) / n + (ratio * 100.0 * w.sd_path / T) ** 2)
            zs.append(r / sd)
            raws.append(r)
            xs.append(_xvars(d, w))
        return SignalResult(
            self.name, np.concatenate(zs), np.concatenate(raws), "cm/s", _concat(xs)
        )


class PulsesSignal:
    name = "pulses"
    depends_on = ("wheel_slip", "velocity_lag", *POSE_EFFECTS)

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        terms = model.terms()
        zs, raws, xs = [], [], []
        for i in range(len(ctx.drives)):
            d, w, _, tv = _wheel_parts(ctx, i, model)
            pulses = 0.5 * (d.pulses_left + d.pulses_right) * d.pulse_m
            meas = np.interp(w.t1, d.t_s, pulses) - np.interp(w.t0, d.t_s, pulses)
            pred = w.path + terms.slip_s * tv
            sd = np.sqrt((d.pulse_m**2) / 12.0 + w.sd_path**2)
            r = meas - pred
            zs.append(r / sd)
            raws.append(r)
            xs.append(_xvars(d, w))
        return SignalResult(self.name, np.concatenate(zs), np.concatenate(raws), "m", _concat(xs))


class WheelSpeedStepsSignal:
    """wheel_speed sample by sample around every throttle step.

    At a step the car's speed is continuous but its acceleration jumps, so a slipping wheel's
    reading jumps by ``s slip |delta a|`` (7 cm/s for slip 0.05 s at 1.4 m/s^2) while the
    speed itself only starts to move: the 100 Hz readings, 1 cm/s of noise each, see the jump
    directly, where the window signals see slip only through the path's few mm of error over
    a whole acceleration phase (a tour at constant speed has two: the start and the stop).

    Segment: ``STEP_PRE_S`` before to ``STEP_POST_S`` after each step of the model's |a| by at
    least ``STEP_MIN_M_S2`` (overlapping ones merged, none across an STM32 reset).  Fitted per
    segment with two free nuisance terms, ``c0 + c1 E[trunc(|s 100 (|v| + slip |a|) + N|)]``
    (``v``, ``a``: the model's speed and acceleration under the recorded commands; the
    weighted least squares under the truncated reading's own variance): the reading's level
    and scale are the path signals' business (encoder_scale, the throttle table), only the
    *shape* is compared -- a jump at the step for slip, the rise's time constant for
    velocity_lag.  The residuals are scaled by ``sqrt(n / (n - 2))`` so that their chi2 has
    expectation n under the model."""

    name = "wheel_speed_steps"
    depends_on = ("encoder_scale", "wheel_slip", "velocity_lag")

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        car, terms = model.car, model.terms()
        sig = car.wheel_speed_noise_cm_s
        zs, raws, xs = [], [], []
        for i, d in enumerate(ctx.drives):
            if d.commands.shape[0] == 0:
                continue
            segs = self._segments(ctx, i, model)
            if not segs:
                continue
            v_signed, a_signed = predicted_motion(d, model)
            v, a = np.abs(v_signed), np.abs(a_signed)
            mu = terms.wheel_speed_scale * 100.0 * (v + terms.slip_s * a)
            for lo, hi in segs:
                m = mu[lo:hi]
                g = np.minimum(trunc_abs_mean(m, sig), 255.0)
                wgt = 1.0 / np.sqrt(trunc_abs_var(m, sig))
                meas = d.wheel_speed_cm_s[lo:hi]
                X = np.stack([np.ones(g.size), g], axis=1) * wgt[:, None]
                beta, *_ = np.linalg.lstsq(X, meas * wgt, rcond=None)
                n = g.size
                zn = (meas * wgt - X @ beta) * math.sqrt(n / (n - 2.0))
                zs.append(zn)
                raws.append(zn / wgt)
                xs.append(
                    {
                        "speed_m_s": v[lo:hi],
                        "accel_m_s2": a[lo:hi],
                        "boot_s": d.boot_s[lo:hi],
                    }
                )
        if not zs:
            return None
        return SignalResult(
            self.name, np.concatenate(zs), np.concatenate(raws), "cm/s", _concat(xs)
        )

    @staticmethod
    def _segments(ctx: Context, i: int, model: CarModel) -> list[tuple[int, int]]:
        """Index ranges [lo, hi) of the drive's odometry samples around the throttle steps
        (they depend on the model's speed lag only: cached per it)."""
        d = ctx.drives[i]
        tau_s = model.terms().speed_tau_s(model.car.speed_tau_s)
        key = ("steps", i, tau_s)
        if key not in ctx.cache:
            steps = acceleration_steps(d, model, STEP_MIN_M_S2)
            spans: list[list[float]] = []
            for tc in steps:
                if spans and tc - STEP_PRE_S <= spans[-1][1]:
                    spans[-1][1] = tc + STEP_POST_S
                else:
                    spans.append([tc - STEP_PRE_S, tc + STEP_POST_S])
            out = []
            for t0, t1 in spans:
                lo, hi = (int(k) for k in np.searchsorted(d.t_s, [t0, t1]))
                expected = (t1 - t0) / ODOMETRY_PERIOD_S
                # a reset inside (its samples' dt_s = 0) breaks the speed's continuity; a
                # segment with most samples lost says too little
                if hi - lo >= max(20, 0.8 * expected) and np.all(d.dt_s[lo + 1 : hi] > 0):
                    out.append((lo, hi))
            ctx.cache[key] = out
        segs: list[tuple[int, int]] = ctx.cache[key]
        return segs


class SpeedResponseSignal:
    name = "speed_response"
    depends_on = ("velocity_lag", *POSE_EFFECTS)

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        zs, raws, xs = [], [], []
        for i, d in enumerate(ctx.drives):
            if d.commands.shape[0] == 0:
                continue
            _, w = drive_windows(ctx, i, model)
            vp = np.abs(predicted_speed(d, model))
            cp = _cum(d.t_s, vp, d.dt_s)
            T = np.maximum(w.t1 - w.t0, 1e-9)
            r = w.path / T - _window_mean(cp, w, d.t_s)
            sd = w.sd_path / T
            zs.append(r / sd)
            raws.append(r)
            xs.append(_xvars(d, w))
        if not zs:
            return None
        return SignalResult(self.name, np.concatenate(zs), np.concatenate(raws), "m/s", _concat(xs))


class YawResponseSignal:
    name = "yaw_response"
    depends_on = ("steering_offset", "steering_lag", *POSE_EFFECTS)

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        zs, raws, xs = [], [], []
        for i, d in enumerate(ctx.drives):
            if d.commands.shape[0] == 0:
                continue
            _, w = drive_windows(ctx, i, model)
            delta = predicted_wheel_angle(d, model)
            rate = w.v_ref * np.tan(delta) / model.car.wheelbase_m
            cr = _cum(d.t_s, rate, d.dt_s)
            T = np.maximum(w.t1 - w.t0, 1e-9)
            moving = w.path > 0.02
            r = (w.dyaw / T - _window_mean(cr, w, d.t_s))[moving]
            # the prediction uses the reference speed: its error enters through the rate
            sd = np.sqrt(
                (w.sd_yaw / T) ** 2
                + (np.abs(_window_mean(cr, w, d.t_s)) * w.sd_path / np.maximum(w.path, 0.02)) ** 2
            )[moving]
            zs.append(r / sd)
            raws.append(np.degrees(r))
            xs.append({k: v[moving] for k, v in _xvars(d, w).items()})
        if not zs:
            return None
        return SignalResult(
            self.name, np.concatenate(zs), np.concatenate(raws), "deg/s", _concat(xs)
        )


class HeadingSignal:
    """The direction of travel in the lidar's heading frame vs. the direction the path shape
    predicts (the rear-axle centre moves along its heading: the displacement over a window is
    the integral of the Hall distance increments along the reference yaw relative to the
    window's start); a wrong lidar yaw turns every displacement by the offset."""

    name = "heading"
    depends_on = POSE_EFFECTS

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        zs, raws, xs = [], [], []
        for i, d in enumerate(ctx.drives):
            ref, w = drive_windows(ctx, i, model)
            ds = 0.5 * (d.dpulses_left + d.dpulses_right) * d.pulse_m
            ds = np.where(d.reverse, -ds, ds)
            yaw = ref.pose[:, 2]
            px = np.empty(w.a.size)
            py = np.empty(w.a.size)
            for k, (a, b) in enumerate(zip(w.a, w.b)):
                rel = yaw[a + 1 : b + 1] - 0.5 * np.diff(yaw[a : b + 1]) - yaw[a]
                px[k] = float(np.sum(ds[a + 1 : b + 1] * np.cos(rel)))
                py[k] = float(np.sum(ds[a + 1 : b + 1] * np.sin(rel)))
            chord = np.hypot(w.dx, w.dy)
            ok = (chord > 0.15) & (w.dx > 0) & (px > 0.1)
            ang = np.arctan2(w.dy, w.dx) - np.arctan2(py, px)
            ang = (ang + math.pi) % (2 * math.pi) - math.pi
            lateral = np.sqrt(w.sd_path**2 + 2 * LATERAL_FLOOR_M**2)
            sd = np.sqrt((lateral / np.maximum(chord, 0.15)) ** 2 + w.sd_yaw**2)
            zs.append(ang[ok] / sd[ok])
            raws.append(np.degrees(ang[ok]))
            xs.append({k: v[ok] for k, v in _xvars(d, w).items()})
        return SignalResult(self.name, np.concatenate(zs), np.concatenate(raws), "deg", _concat(xs))


for _sig in (
    GyroSignal(),
    WheelSpeedSignal(),
    PulsesSignal(),
    WheelSpeedStepsSignal(),
    SpeedResponseSignal(),
    YawResponseSignal(),
    HeadingSignal(),
):
    register_signal(_sig)


# ---------------------------------------------------------------------------------------------
# fitters


def _current(ctx: Context, name: str, param: str, default: float) -> float:
    for e in ctx.model.effects:
        if e.name == name:
            return float(e.params()[param])
    return default


def _inflate(ctx: Context, model: CarModel, signals: tuple[str, ...]) -> float:
    res = ctx.evaluate(model, signals)
    chi2 = sum(res[s].chi2 for s in signals if s in res)
    dof = sum(res[s].dof for s in signals if s in res)
    return math.sqrt(max(1.0, chi2 / dof)) if dof else 1.0


def _candidate(
    ctx: Context, name: str, params: dict[str, float], sigma: dict[str, float],
    signals: tuple[str, ...], evidence: str,
) -> Candidate:  # fmt: skip
    effect = make_effect(name, params)
    model = ctx.model.with_effects([effect])
    k = _inflate(ctx, model, signals)
    return Candidate(
        name=name,
        effect=effect,
        parameters=dict(params),
        uncertainty={p: s * k for p, s in sigma.items()},
        loglik_gain=ctx.loglik_gain(model),
        n_params=len(params),
        evidence=evidence,
        signals=signals,
    )


def _still_offsets(ctx: Context) -> list[tuple[float, float, int]]:
    """(time since boot, mean gyro, samples) of each standstill of every drive."""
    out = []
    for d in ctx.drives:
        still = still_mask(d)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a >= 20:
                out.append((float(np.mean(d.boot_s[a:b])), float(np.mean(d.gyro_dps[a:b])), b - a))
    return out


class LinearGyroFitter:
    signals: tuple[str, ...] = ("gyro",)

    def __init__(self, name: str, param: str, zero: float) -> None:
        self.name, self.param, self.zero = name, param, zero

    def fit(self, ctx: Context) -> Candidate | None:
        value, sigma = fit_linear(ctx, self.name, self.param, self.signals, self.zero)
        lo, hi = make_effect(self.name).bounds()[self.param]
        if not math.isfinite(value) or not lo <= value <= hi:
            return None
        st = _still_offsets(ctx)
        txt = ", ".join(f"{g:+.3f} deg/s at t = {t:.0f} s" for t, g, _ in st[:4])
        if self.name == "gyro_bias":
            ev = (
                f"gyro minus reference yaw rate is a constant {value:+.3f} deg/s; standstill "
                f"means: {txt or 'no standstill in the drives'}"
            )
        elif self.name == "gyro_bias_drift":
            ev = (
                f"gyro offset grows with time since boot by {value:+.3f} deg/s per minute; "
                f"standstill means: {txt or 'no standstill in the drives'}"
            )
        else:
            ev = (
                f"gyro minus reference yaw rate is proportional to the yaw rate "
                f"(scale {value:.4f}); zero at standstill"
            )
        return _candidate(ctx, self.name, {self.param: value}, {self.param: sigma},
                          self.signals, ev)  # fmt: skip


class ScalarFitter:
    """One parameter found by a bounded 1-D search on the chi2 of its signals."""

    def __init__(
        self, name: str, param: str, lo: float, hi: float, signals: tuple[str, ...],
        evidence: Any,
    ) -> None:  # fmt: skip
        self.name, self.param, self.lo, self.hi = name, param, lo, hi
        self.signals = signals
        self._evidence = evidence

    def fit(self, ctx: Context) -> Candidate | None:
        res = ctx.evaluate(ctx.model, self.signals)
        if not any(s in res for s in self.signals):
            return None

        def chi2(v: float) -> float:
            return ctx.chi2(ctx.with_effect(self.name, {self.param: v}), self.signals)

        x, _, sigma = fit_scalar(chi2, self.lo, self.hi)
        x = min(max(x, self.lo), self.hi)
        return _candidate(ctx, self.name, {self.param: x}, {self.param: sigma}, self.signals,
                          self._evidence(ctx, x))  # fmt: skip


def _ratio_evidence(ctx: Context, x: float) -> str:
    ws = pd = path = 0.0
    for i, d in enumerate(ctx.drives):
        _, w = drive_windows(ctx, i, ctx.model)
        cw = _cum(d.t_s, d.wheel_speed_cm_s / 100.0, d.dt_s)
        pulses = 0.5 * (d.pulses_left + d.pulses_right) * d.pulse_m
        ws += float(np.sum(np.interp(w.t1, d.t_s, cw) - np.interp(w.t0, d.t_s, cw)))
        pd += float(np.sum(np.interp(w.t1, d.t_s, pulses) - np.interp(w.t0, d.t_s, pulses)))
        path += float(np.sum(w.path))
    return (
        f"wheel_speed reads {ws / max(path, 1e-9):.3f} of the reference distance while the Hall "
        f"pulses read {pd / max(path, 1e-9):.3f} (not scaled) and the ratio does not depend on "
        f"acceleration: the firmware's speed constant (scale {x:.4f}), not slip"
    )


def _slip_evidence(ctx: Context, x: float) -> str:
    n_steps = sum(
        len(WheelSpeedStepsSignal._segments(ctx, i, ctx.model)) for i in range(len(ctx.drives))
    )
    return (
        f"both wheel_speed and the Hall pulses over-read the reference distance in proportion "
        f"to |acceleration| (slip_s {x:.3f} s), and around {n_steps} throttle step(s) "
        "wheel_speed jumps with the acceleration while the speed itself rises smoothly; their "
        "ratio stays 1: not encoder_scale; the car's speed follows the commands as the model "
        "predicts: not velocity_lag"
    )


def _vlag_evidence(ctx: Context, x: float) -> str:
    return (
        f"the reference speed follows throttle steps with a time constant of {x:.3f} s instead "
        "of the model's; wheel_speed and pulses agree with the reference speed: a dynamics "
        "effect, not a sensor one (not slip, not encoder_scale)"
    )


def _steer_off_evidence(ctx: Context, x: float) -> str:
    res = ctx.evaluate(ctx.model, ("gyro", "heading", "yaw_response"))
    head = res.get("heading")
    gyro = res.get("gyro")
    head_txt = (
        f"the lidar's heading agrees with the direction of travel (mean {np.mean(head.raw):+.2f}"
        " deg): not lidar_yaw_offset"
        if head is not None
        else "no world: the lidar's heading could not be compared"
    )
    gyro_txt = (
        f"the gyro agrees with the localised yaw rate (gap {gyro.gap:.2f})"
        if gyro is not None
        else "the gyro agrees with the localised yaw rate"
    )
    return (
        f"with steering instruction 0 the car turns: {gyro_txt}, and the model predicts a "
        f"straight line unless the wheel angle is offset by {x:+.2f} deg; {head_txt}"
    )


def _steer_lag_evidence(ctx: Context, x: float) -> str:
    return (
        f"the yaw rate follows steering steps with a time constant of {x:.3f} s (the servo), "
        "while the speed response matches: not velocity_lag"
    )


_FITTERS: list[Fitter] = [
    LinearGyroFitter("gyro_bias", "bias_dps", 0.0),
    LinearGyroFitter("gyro_scale", "scale", 1.0),
    LinearGyroFitter("gyro_bias_drift", "drift_dps_per_min", 0.0),
    ScalarFitter("encoder_scale", "scale", 0.05, 3.0, ("wheel_speed",), _ratio_evidence),
    ScalarFitter("wheel_slip", "slip_s", 0.0, 0.6,
                 ("wheel_speed", "pulses", "wheel_speed_steps"), _slip_evidence),
    ScalarFitter("velocity_lag", "tau_s", 0.02, 4.0, ("speed_response",), _vlag_evidence),
    ScalarFitter("steering_offset", "offset_deg", -12.0, 12.0, ("yaw_response",),
                 _steer_off_evidence),
    ScalarFitter("steering_lag", "tau_s", 0.01, 2.0, ("yaw_response",), _steer_lag_evidence),
]  # fmt: skip
for _f in _FITTERS:
    register_fitter(_f)
