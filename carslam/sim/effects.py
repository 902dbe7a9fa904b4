"""The catalogue of effects the reference car model leaves out, as composable model terms.

docs/reference-car.md ("Effects that the reference model leaves out") names 14 effects; each is
one frozen dataclass here with the catalogue's canonical ``name`` and parameter names as fields.
The simulator adds them to the reference car; the model-discrepancy workflow instantiates the
same classes with fitted parameters and writes them to a model file (:mod:`carslam.sim.model`).

Each term overrides only the hooks at the points its formula enters the model; the defaults
are the identity, so a term changes its own signal and no other.  The simulator folds all
terms into one :class:`Terms` object:

==========================  ================================================================
hook                        where it enters (t = s since boot, w = true yaw rate, v = speed)
==========================  ================================================================
``gyro_scale()``            gyro = prod(scale) * w + sum(offsets) + noise
``gyro_offset_dps(t_s)``    (gyro_bias: bias_dps; gyro_bias_drift: drift_dps_per_min * t / 60)
``wheel_speed_scale()``     wheel_speed = trunc(abs(scale * 100 * v_seen + noise))
``slip_per_accel_s()``      v_seen = abs(v) + slip_s * abs(a), for wheel_speed and both pulses
``speed_tau_s(tau)``        first-order speed time constant
``steering_offset_deg()``   wheel-angle target = 0.45 deg * instruction + offset
``steering_tau_s(tau)``     servo time constant
``lidar_yaw_offset_rad()``  beam of bin k at yaw + offset + k * 2 pi / n_bins
``lidar_range_bias_m()``    range = true + bias + noise (before the 0.15..12 m check)
``lidar_latency_s()``       a scan stamped T was measured at T - latency
``lidar_motion_skew()``     bin k measured at T + k * period / n_bins
``miss_probability(r, i)``  added to the 0.01 base miss probability (then min(1, .))
==========================  ================================================================

A term is written ``NAME:k=v,...`` on the command line (:func:`parse_effect`) and as a
``[effects.NAME]`` table in a model file.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from carslam.config import build, setting
from carslam.errors import ConfigError, SimulationError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Effect:
    """Base class of a model term: every hook is the identity."""

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""

    def gyro_scale(self) -> float:
        return 1.0

    def gyro_offset_dps(self, t_s: float) -> float:
        return 0.0

    def wheel_speed_scale(self) -> float:
        return 1.0

    def slip_per_accel_s(self) -> float:
        return 0.0

    def speed_tau_s(self, tau_s: float) -> float:
        return tau_s

    def steering_offset_deg(self) -> float:
        return 0.0

    def steering_tau_s(self, tau_s: float) -> float:
        return tau_s

    def lidar_yaw_offset_rad(self) -> float:
        return 0.0

    def lidar_range_bias_m(self) -> float:
        return 0.0

    def lidar_latency_s(self) -> float:
        return 0.0

    def lidar_motion_skew(self) -> bool:
        return False

    def miss_probability(self, range_m: FloatArray, incidence_deg: FloatArray) -> FloatArray | None:
        """Extra miss probability per bin (None: none)."""
        return None

    # -- parameters -----------------------------------------------------------------------
    def params(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def bounds(cls) -> dict[str, tuple[float, float]]:
        """Each parameter's valid range (e.g. the box a fitter searches in)."""
        return {
            f.name: (float(f.metadata["min"]), float(f.metadata["max"]))
            for f in dataclasses.fields(cls)
        }

    def replace(self, **params: float) -> Effect:
        """This term with some parameters changed (validated like a model file)."""
        return make_effect(self.name, {**self.params(), **params})

    def spec(self) -> str:
        """The ``NAME:k=v,...`` form (:func:`parse_effect` reads it back)."""
        args = ",".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{self.name}:{args}" if args else self.name


@dataclass(frozen=True)
class GyroBias(Effect):
    name: ClassVar[str] = "gyro_bias"
    summary: ClassVar[str] = "gyro = w + bias_dps + noise"
    bias_dps: float = setting(0.5, min=-250.0, max=250.0, doc="constant gyro bias, deg/s")

    def gyro_offset_dps(self, t_s: float) -> float:
        return self.bias_dps


@dataclass(frozen=True)
class GyroScale(Effect):
    name: ClassVar[str] = "gyro_scale"
    summary: ClassVar[str] = "gyro = scale * w + noise"
    scale: float = setting(1.02, min=0.0, max=10.0, doc="gyro scale factor")

    def gyro_scale(self) -> float:
        return self.scale


@dataclass(frozen=True)
class GyroBiasDrift(Effect):
    name: ClassVar[str] = "gyro_bias_drift"
    summary: ClassVar[str] = "gyro = w + drift_dps_per_min * t / 60 + noise"
    drift_dps_per_min: float = setting(0.1, min=-100.0, max=100.0, doc="bias drift, deg/s/min")

    def gyro_offset_dps(self, t_s: float) -> float:
        return self.drift_dps_per_min * t_s / 60.0


@dataclass(frozen=True)
class EncoderScale(Effect):
    name: ClassVar[str] = "encoder_scale"
    summary: ClassVar[str] = "wheel_speed = trunc(abs(scale * 100 * |v| + noise)); pulses unscaled"
    scale: float = setting(0.43, min=0.0, max=10.0, doc="firmware speed constant error")

    def wheel_speed_scale(self) -> float:
        return self.scale


@dataclass(frozen=True)
class WheelSlip(Effect):
    name: ClassVar[str] = "wheel_slip"
    summary: ClassVar[str] = "speed seen by wheel_speed and pulses = |v| + slip_s * |a|"
    slip_s: float = setting(0.05, min=0.0, max=10.0, doc="slip per acceleration, s")

    def slip_per_accel_s(self) -> float:
        return self.slip_s


@dataclass(frozen=True)
class VelocityLag(Effect):
    name: ClassVar[str] = "velocity_lag"
    summary: ClassVar[str] = "speed time constant tau_s instead of 0.35 s"
    tau_s: float = setting(0.6, min=0.0, max=10.0, doc="speed time constant, s")

    def speed_tau_s(self, tau_s: float) -> float:
        return self.tau_s


@dataclass(frozen=True)
class SteeringOffset(Effect):
    name: ClassVar[str] = "steering_offset"
    summary: ClassVar[str] = "wheel-angle target = 0.45 deg * instruction + offset_deg"
    offset_deg: float = setting(2.0, min=-45.0, max=45.0, doc="steering trim error, deg (left +)")

    def steering_offset_deg(self) -> float:
        return self.offset_deg


@dataclass(frozen=True)
class SteeringLag(Effect):
    name: ClassVar[str] = "steering_lag"
    summary: ClassVar[str] = "servo time constant tau_s instead of 0.12 s"
    tau_s: float = setting(0.25, min=0.0, max=10.0, doc="servo time constant, s")

    def steering_tau_s(self, tau_s: float) -> float:
        return self.tau_s


@dataclass(frozen=True)
class LidarYawOffset(Effect):
    name: ClassVar[str] = "lidar_yaw_offset"
    summary: ClassVar[str] = "beam k at yaw + offset_deg + k * 360 / n_bins"
    offset_deg: float = setting(1.0, min=-180.0, max=180.0, doc="lidar mounting yaw error, deg")

    def lidar_yaw_offset_rad(self) -> float:
        return math.radians(self.offset_deg)


@dataclass(frozen=True)
class LidarRangeBias(Effect):
    name: ClassVar[str] = "lidar_range_bias"
    summary: ClassVar[str] = "range = true range + bias_m + noise"
    bias_m: float = setting(0.02, min=-1.0, max=1.0, doc="range offset, m")

    def lidar_range_bias_m(self) -> float:
        return self.bias_m


@dataclass(frozen=True)
class LidarLatency(Effect):
    name: ClassVar[str] = "lidar_latency"
    summary: ClassVar[str] = "a scan stamped T was measured at the poses of T - latency_s"
    latency_s: float = setting(0.05, min=0.0, max=2.0, doc="scan time stamp error, s (>= 0)")

    def lidar_latency_s(self) -> float:
        return self.latency_s


@dataclass(frozen=True)
class LidarIncidenceDropout(Effect):
    name: ClassVar[str] = "lidar_incidence_dropout"
    summary: ClassVar[str] = "miss += slope * max(0, incidence - threshold_deg) / (90 - threshold)"
    threshold_deg: float = setting(40.0, min=0.0, max=89.0, doc="incidence where misses start")
    slope: float = setting(0.5, min=0.0, max=100.0, doc="extra miss probability at 90 deg")

    def miss_probability(self, range_m: FloatArray, incidence_deg: FloatArray) -> FloatArray:
        excess = np.maximum(0.0, incidence_deg - self.threshold_deg)
        return np.asarray(self.slope * excess / (90.0 - self.threshold_deg), dtype=np.float64)


@dataclass(frozen=True)
class LidarRangeDropout(Effect):
    name: ClassVar[str] = "lidar_range_dropout"
    summary: ClassVar[str] = "miss += slope * max(0, range - start_m) / (12 - start_m)"
    start_m: float = setting(6.0, min=0.0, max=11.9, doc="range where misses start, m")
    slope: float = setting(0.3, min=0.0, max=100.0, doc="extra miss probability at 12 m")

    def miss_probability(self, range_m: FloatArray, incidence_deg: FloatArray) -> FloatArray:
        excess = np.maximum(0.0, np.where(np.isfinite(range_m), range_m, 0.0) - self.start_m)
        return np.asarray(self.slope * excess / (12.0 - self.start_m), dtype=np.float64)


@dataclass(frozen=True)
class MotionSkew(Effect):
    name: ClassVar[str] = "motion_skew"
    summary: ClassVar[str] = "bin k measured at T + k * period / n_bins (not all at T)"

    def lidar_motion_skew(self) -> bool:
        return True


#: canonical name -> class, in the catalogue's order
EFFECTS: dict[str, type[Effect]] = {
    cls.name: cls
    for cls in (
        GyroBias,
        GyroScale,
        GyroBiasDrift,
        EncoderScale,
        WheelSlip,
        VelocityLag,
        SteeringOffset,
        SteeringLag,
        LidarYawOffset,
        LidarRangeBias,
        LidarLatency,
        LidarIncidenceDropout,
        LidarRangeDropout,
        MotionSkew,
    )
}


def make_effect(name: str, params: Mapping[str, Any] | None = None, where: str = "") -> Effect:
    """Instantiate the term ``name`` with ``params`` (validated; errors name ``where``)."""
    cls = EFFECTS.get(name)
    if cls is None:
        raise SimulationError(
            f"{where + ': ' if where else ''}unknown effect {name!r} (known: {', '.join(EFFECTS)})"
        )
    try:
        return build(cls, params or {}, where or name)
    except ConfigError as exc:
        raise SimulationError(str(exc)) from None


def parse_effect(text: str) -> Effect:
    """``NAME`` or ``NAME:k=v,k=v`` -> the term (values are numbers)."""
    name, _, args = text.strip().partition(":")
    params: dict[str, float] = {}
    for item in filter(None, (a.strip() for a in args.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise SimulationError(f"effect {text!r}: expected k=v, got {item!r}")
        try:
            params[key.strip()] = float(value)
        except ValueError:
            raise SimulationError(
                f"effect {text!r}: {key.strip()} must be a number, got {value!r}"
            ) from None
    return make_effect(name.strip(), params)


class Terms:
    """All terms of a model folded into the quantities the simulator uses."""

    def __init__(self, effects: Iterable[Effect] = ()) -> None:
        self.effects = tuple(effects)
        names = [e.name for e in self.effects]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SimulationError(f"effect {dup[0]} given more than once")
        self.gyro_scale = float(np.prod([e.gyro_scale() for e in self.effects]))
        self.wheel_speed_scale = float(np.prod([e.wheel_speed_scale() for e in self.effects]))
        self.slip_s = float(sum(e.slip_per_accel_s() for e in self.effects))
        self.steering_offset_deg = float(sum(e.steering_offset_deg() for e in self.effects))
        self.lidar_yaw_offset_rad = float(sum(e.lidar_yaw_offset_rad() for e in self.effects))
        self.lidar_range_bias_m = float(sum(e.lidar_range_bias_m() for e in self.effects))
        self.lidar_latency_s = float(sum(e.lidar_latency_s() for e in self.effects))
        self.lidar_motion_skew = any(e.lidar_motion_skew() for e in self.effects)
        self._dropouts = [
            e for e in self.effects if type(e).miss_probability is not Effect.miss_probability
        ]
        self._gyro_offsets = [
            e for e in self.effects if type(e).gyro_offset_dps is not Effect.gyro_offset_dps
        ]

    def speed_tau_s(self, tau_s: float) -> float:
        for e in self.effects:
            tau_s = e.speed_tau_s(tau_s)
        return tau_s

    def steering_tau_s(self, tau_s: float) -> float:
        for e in self.effects:
            tau_s = e.steering_tau_s(tau_s)
        return tau_s

    def gyro_offset_dps(self, t_s: float) -> float:
        return float(sum(e.gyro_offset_dps(t_s) for e in self._gyro_offsets))

    @property
    def has_dropout(self) -> bool:
        return bool(self._dropouts)

    def extra_miss_probability(self, range_m: FloatArray, incidence_deg: FloatArray) -> FloatArray:
        extra = np.zeros(range_m.shape, dtype=np.float64)
        for e in self._dropouts:
            p = e.miss_probability(range_m, incidence_deg)
            if p is not None:
                extra += p
        return extra
