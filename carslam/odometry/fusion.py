"""Gyro + Hall-encoder dead reckoning of the rear-axle centre (the SLAM motion prior).

Per ODOMETRY sample (100 Hz, :class:`carslam.sensor.can_source.OdometrySample`):

1. **Gyro bias at standstill.**  The MPU-9250's zero-rate offset is learnt whenever the car
   stands: no Hall pulses on either wheel and ``wheel_speed == 0`` for ``standstill_s``.  Then
   an exponential average with time constant ``bias_time_constant_s`` tracks it (a slow drift
   with temperature is followed at every stop).  A reading that is clearly rotation
   (``standstill_max_rate_dps`` above the bias) is not a standstill: someone turned the car.
   This is the zero-velocity detector of pedestrian/vehicle inertial navigation (Skog et al.,
   "Zero-velocity detection - an algorithm evaluation", IEEE TBME 2010), reduced to the case
   where the wheels tell us the truth.
2. **Yaw from the gyro**: ``yaw += (gyro - bias) / scale * dt``; ``dt`` comes from the STM32's
   own tick (not the host's jittery receive times), and gaps from lost frames are integrated at
   the last rate up to ``max_gap_s``.  At standstill the rate is zero (a car cannot rotate in
   place) when ``zero_rate_at_standstill``.
3. **Distance from the Hall pulse counters**: the mean of the left and right deltas times
   ``wheel_circumference / magnets``; the direction from the reverse bit (Hall sensors cannot
   sense it).  Implausible deltas (faster than ``max_speed_m_s``) fall back to the firmware's
   ``wheel_speed`` and are counted; ``distance_source = "wheel_speed"`` uses it throughout.  The
   two are cross-checked over ``crosscheck_window_s``: a persistent disagreement (a wrong
   firmware constant, a slipping wheel) is counted for the diagnostics.
4. **Kinematic model**: the reference point moves along its heading; over one step the chord
   of the arc is taken at the mid-step heading (exact for a constant-curvature arc to second
   order, the unicycle form of the kinematic bicycle of docs/reference-car.md).

The fused pose is kept in a history so that :meth:`OdometryFusion.pose_at` can answer for any
recent time (scans are released after odometry has passed them, see carslam.sensor.collate).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

from carslam.odometry.config import OdometryConfig
from carslam.sensor.can_source import OdometrySample
from carslam.sensor.types import OdometryPose
from carslam.transform import interpolate_pose, wrap_angle


@dataclass
class OdometryCounters:
    """What the fusion noticed (reported in diag / stats.json)."""

    samples: int = 0
    standstill_samples: int = 0
    bias_updates: int = 0
    bias_rejected: int = 0
    pulse_fallbacks: int = 0  #: implausible pulse deltas replaced by wheel_speed
    crosscheck_windows: int = 0
    crosscheck_mismatches: int = 0
    gaps: int = 0  #: gaps between samples longer than one period (lost frames)
    long_gaps: int = 0  #: gaps longer than max_gap_s (yaw not integrated)
    epochs: int = 0  #: STM32 clock epochs seen (resets)
    out_of_order: int = 0  #: samples older than the newest one (ignored)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class OdometryFusion:
    """Fuse :class:`OdometrySample` s into :class:`OdometryPose` s (see the module docstring)."""

    def __init__(self, config: OdometryConfig, *, nominal_period_s: float = 0.01) -> None:
        self.config = config
        self.nominal_period_s = nominal_period_s
        self.counters = OdometryCounters()
        self._deg = math.pi / 180.0
        self.bias_rad_s = config.initial_gyro_bias_dps * self._deg
        self.bias_learnt = False
        self._x_m = 0.0
        self._y_m = 0.0
        self._yaw_rad = 0.0  # unwrapped
        self._distance_m = 0.0
        self._v_m_s = 0.0
        self._rate_rad_s = 0.0
        self._still_s = 0.0
        self._last: OdometrySample | None = None
        self._epoch: int | None = None
        n = max(16, int(config.history_s / nominal_period_s) + 1)
        self._hist_t: deque[float] = deque(maxlen=n)
        self._hist: deque[OdometryPose] = deque(maxlen=n)
        # cross-check window: (distance by pulses, distance by wheel_speed, duration)
        self._cc_pulses_m = 0.0
        self._cc_speed_m = 0.0
        self._cc_s = 0.0

    # -- state ----------------------------------------------------------------------------
    @property
    def standstill(self) -> bool:
        return self._still_s >= self.config.standstill_s

    @property
    def distance_m(self) -> float:
        """Signed distance travelled by the reference point."""
        return self._distance_m

    @property
    def latest(self) -> OdometryPose | None:
        return self._hist[-1] if self._hist else None

    # -- update ---------------------------------------------------------------------------
    def update(self, sample: OdometrySample) -> OdometryPose:
        """Integrate one sample; return the pose at ``sample.t_s``."""
        cfg = self.config
        c = self.counters
        c.samples += 1
        if self._hist_t and sample.t_s < self._hist_t[-1]:
            c.out_of_order += 1
            return self._hist[-1]
        new_epoch = sample.epoch != self._epoch
        if new_epoch:
            c.epochs += 1
            self._epoch = sample.epoch
        dt_s = 0.0 if (new_epoch or self._last is None) else max(0.0, sample.dt_s)
        if dt_s > 1.5 * self.nominal_period_s:
            c.gaps += 1
        integrate_yaw_s = dt_s
        if dt_s > cfg.max_gap_s:
            c.long_gaps += 1
            integrate_yaw_s = 0.0

        gyro_rad_s = sample.gyro_z_rad_s
        corrected = (gyro_rad_s - self.bias_rad_s) / cfg.gyro_scale
        wheels_still = (
            sample.pulses_left_delta == 0
            and sample.pulses_right_delta == 0
            and sample.wheel_speed_m_s == 0.0
        )
        # before any bias is learnt, the bias may be anywhere up to max_bias_dps
        rate_limit_dps = cfg.standstill_max_rate_dps if self.bias_learnt else cfg.max_bias_dps
        rotating = abs(corrected) > rate_limit_dps * self._deg
        if wheels_still and not rotating:
            self._still_s += dt_s
        else:
            self._still_s = 0.0
        if self.standstill:
            c.standstill_samples += 1
            self._learn_bias(gyro_rad_s, dt_s)
            corrected = (gyro_rad_s - self.bias_rad_s) / cfg.gyro_scale
        if cfg.zero_rate_at_standstill and wheels_still and not rotating:
            corrected = 0.0

        ds_m = self._distance_step(sample, dt_s)
        dyaw = corrected * integrate_yaw_s
        heading = self._yaw_rad + 0.5 * dyaw
        self._x_m += ds_m * math.cos(heading)
        self._y_m += ds_m * math.sin(heading)
        self._yaw_rad += dyaw
        self._distance_m += ds_m
        self._rate_rad_s = corrected
        if dt_s > 0:
            self._v_m_s = ds_m / dt_s
        elif wheels_still:
            self._v_m_s = 0.0
        self._last = sample
        pose = OdometryPose(
            sample.t_s,
            self._x_m,
            self._y_m,
            wrap_angle(self._yaw_rad),
            self._v_m_s,
            self._rate_rad_s,
        )
        self._hist_t.append(sample.t_s)
        self._hist.append(pose)
        return pose

    def _learn_bias(self, gyro_rad_s: float, dt_s: float) -> None:
        cfg = self.config
        if abs(gyro_rad_s) > cfg.max_bias_dps * self._deg:
            self.counters.bias_rejected += 1
            return
        if not self.bias_learnt:
            self.bias_rad_s = gyro_rad_s
            self.bias_learnt = True
        else:
            alpha = min(1.0, dt_s / cfg.bias_time_constant_s)
            self.bias_rad_s += alpha * (gyro_rad_s - self.bias_rad_s)
        self.counters.bias_updates += 1

    def _distance_step(self, sample: OdometrySample, dt_s: float) -> float:
        cfg = self.config
        sign = -1.0 if sample.reverse else 1.0
        speed_m = sample.wheel_speed_m_s * dt_s
        m_per_pulse = cfg.metres_per_pulse
        limit_pulses = cfg.max_speed_m_s * max(dt_s, self.nominal_period_s) / m_per_pulse + 1.0
        left, right = sample.pulses_left_delta, sample.pulses_right_delta
        ok_l = 0 <= left <= limit_pulses
        ok_r = 0 <= right <= limit_pulses
        if ok_l and ok_r:
            pulse_m = 0.5 * (left + right) * m_per_pulse
        elif ok_l or ok_r:
            pulse_m = (left if ok_l else right) * m_per_pulse
            self.counters.pulse_fallbacks += 1
        else:
            pulse_m = speed_m
            self.counters.pulse_fallbacks += 1
        self._crosscheck(pulse_m, speed_m, dt_s)
        magnitude = pulse_m if cfg.distance_source == "pulses" else speed_m
        return sign * magnitude

    def _crosscheck(self, pulse_m: float, speed_m: float, dt_s: float) -> None:
        cfg = self.config
        self._cc_pulses_m += pulse_m
        self._cc_speed_m += speed_m
        self._cc_s += dt_s
        if self._cc_s < cfg.crosscheck_window_s:
            return
        if self._cc_pulses_m >= cfg.crosscheck_min_distance_m:
            self.counters.crosscheck_windows += 1
            rel = abs(self._cc_pulses_m - self._cc_speed_m) / self._cc_pulses_m
            if rel > cfg.crosscheck_tolerance:
                self.counters.crosscheck_mismatches += 1
        self._cc_pulses_m = self._cc_speed_m = self._cc_s = 0.0

    # -- lookup ---------------------------------------------------------------------------
    def pose_at(self, t_s: float) -> OdometryPose:
        """The pose at ``t_s``: interpolated in the history, extrapolated a little beyond."""
        if not self._hist:
            return OdometryPose(t_s, 0.0, 0.0, 0.0)
        ts = self._hist_t
        if t_s <= ts[0]:
            p = self._hist[0]
            return OdometryPose(t_s, p.x_m, p.y_m, p.yaw_rad, p.v_m_s, p.yaw_rate_rad_s)
        if t_s >= ts[-1]:
            p = self._hist[-1]
            dt = min(t_s - p.t_s, self.config.max_extrapolation_s)
            yaw = p.yaw_rad + p.yaw_rate_rad_s * dt
            heading = p.yaw_rad + 0.5 * p.yaw_rate_rad_s * dt
            return OdometryPose(
                t_s,
                p.x_m + p.v_m_s * dt * math.cos(heading),
                p.y_m + p.v_m_s * dt * math.sin(heading),
                wrap_angle(yaw),
                p.v_m_s,
                p.yaw_rate_rad_s,
            )
        i = bisect.bisect_right(ts, t_s)  # ts[i-1] <= t_s < ts[i]
        a, b = self._hist[i - 1], self._hist[i]
        span = b.t_s - a.t_s
        f = 0.0 if span <= 0 else (t_s - a.t_s) / span
        x, y, yaw = interpolate_pose((a.x_m, a.y_m, a.yaw_rad), (b.x_m, b.y_m, b.yaw_rad), f)
        return OdometryPose(t_s, x, y, yaw, a.v_m_s + f * (b.v_m_s - a.v_m_s), b.yaw_rate_rad_s)
