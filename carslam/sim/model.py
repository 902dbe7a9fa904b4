"""The car model: reference parameters, the ``ideal`` / ``noisy`` profiles, effect terms, files.

:class:`CarParams` holds every number of docs/reference-car.md (the ``noisy`` profile *is* the
reference car); ``ideal`` is the same car with every noise term and the base miss probability
set to 0 (quantisation stays: it is the wire format).  A :class:`CarModel` is a profile, any
overridden reference parameters, and a tuple of effect terms (:mod:`carslam.sim.effects`).

Model file (TOML; docs/simulator.md) -- what ``--model`` reads and the model-discrepancy
workflow writes::

    model_version = 1
    profile = "noisy"            # ideal | noisy: the starting point

    [car]                        # optional: reference parameters that differ from the profile
    wheelbase_m = 0.262

    [effects.gyro_bias]          # one table per term, keys are the catalogue's parameters
    bias_dps = 0.42

    [effects.motion_skew]        # a term without parameters: an empty table

Unknown keys, out-of-range values and unknown effects are refused with the file and key named.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from carslam import reference_car as car
from carslam.config import build, setting
from carslam.errors import ConfigError, InputError, SimulationError
from carslam.sim.effects import Effect, Terms, make_effect, parse_effect

MODEL_VERSION = 1
PROFILES = ("ideal", "noisy")


@dataclass(frozen=True)
class CarParams:
    """The reference car (docs/reference-car.md); units in the names.  Its geometry and drive
    defaults are :mod:`carslam.reference_car`'s (shared with ``[odometry]`` and ``[explore]``)."""

    wheelbase_m: float = setting(car.WHEELBASE_M, min=0.05, max=2.0, doc="wheelbase l")
    rear_track_m: float = setting(car.REAR_TRACK_M, min=0.01, max=2.0, doc="rear track")
    wheel_circumference_m: float = setting(
        car.WHEEL_CIRCUMFERENCE_M, min=0.01, max=5.0, doc="rear wheel"
    )
    magnets_per_wheel: int = setting(
        car.MAGNETS_PER_WHEEL, min=1, max=255, doc="Hall magnets per wheel"
    )
    lidar_mount: tuple[float, float, float] = setting(
        car.LIDAR_MOUNT, doc="lidar x_m, y_m, yaw_rad relative to the rear-axle centre"
    )
    throttle_table_pct: tuple[float, ...] = setting(
        car.THROTTLE_TABLE_PCT, doc="throttle instruction points (thesis Tab. 6.3)"
    )
    throttle_table_m_s: tuple[float, ...] = setting(
        car.THROTTLE_TABLE_M_S, doc="speed at those points, m/s"
    )
    speed_tau_s: float = setting(0.35, min=0.0, max=10.0, doc="speed first-order lag")
    max_steering_deg: float = setting(
        car.MAX_STEERING_DEG, min=1.0, max=80.0, doc="wheel angle at +-100 %"
    )
    steering_tau_s: float = setting(0.12, min=0.0, max=10.0, doc="servo first-order lag")
    gyro_noise_dps: float = setting(0.1, min=0.0, max=100.0, doc="gyro sigma per sample")
    gyro_lsb_per_dps: float = setting(131.0, min=1.0, max=1000.0, doc="gyro sensitivity")
    gyro_range_dps: float = setting(250.0, min=1.0, max=2000.0, doc="gyro full scale")
    wheel_speed_noise_cm_s: float = setting(1.0, min=0.0, max=100.0, doc="sigma, cm/s")
    lidar_rate_hz: float = setting(
        5.5,
        min=1.53,
        max=20.0,
        doc="revolutions per second (the header's period, 10 us units, must fit 16 bits)",
    )
    lidar_range_noise: float = setting(0.01, min=0.0, max=1.0, doc="range sigma / range")
    lidar_range_min_m: float = setting(0.15, min=0.0, max=100.0, doc="shortest return")
    lidar_range_max_m: float = setting(12.0, min=0.1, max=100.0, doc="longest return")
    lidar_miss_probability: float = setting(0.01, min=0.0, max=1.0, doc="per-bin miss")
    body_rear_m: float = setting(car.BODY_REAR_M, min=0.0, max=2.0, doc="body behind the rear axle")
    body_front_m: float = setting(
        car.BODY_FRONT_M, min=0.0, max=3.0, doc="body ahead of the rear axle"
    )
    body_half_width_m: float = setting(
        car.BODY_HALF_WIDTH_M, min=0.01, max=1.0, doc="half the body width"
    )
    battery_mv: float = setting(8200.0, min=0.0, max=65535.0, doc="battery at boot, mV")
    battery_drain_mv_per_s: float = setting(0.5, min=0.0, max=1000.0, doc="discharge")
    battery_empty_mv: float = setting(6000.0, min=0.0, max=65535.0, doc="discharge stops here")
    low_voltage_mv: float = setting(6600.0, min=0.0, max=65535.0, doc="low_voltage flag below")
    imu_temp_degc: float = setting(32.0, min=-40.0, max=85.0, doc="MPU-9250 die temperature")

    def __post_init__(self) -> None:
        pct, speed = self.throttle_table_pct, self.throttle_table_m_s
        if len(pct) != len(speed) or len(pct) < 2:
            raise ConfigError("throttle_table_pct and throttle_table_m_s need equal lengths >= 2")
        if any(b <= a for a, b in itertools.pairwise(pct)) or pct[0] != 0.0:
            raise ConfigError("throttle_table_pct must start at 0 and increase")
        if any(b < a for a, b in itertools.pairwise(speed)):
            raise ConfigError("throttle_table_m_s must not decrease")
        if self.lidar_range_min_m >= self.lidar_range_max_m:
            raise ConfigError("lidar_range_min_m must be below lidar_range_max_m")

    @property
    def pulse_m(self) -> float:
        """Wheel path per Hall pulse (0.0204 m)."""
        return self.wheel_circumference_m / self.magnets_per_wheel

    def throttle_to_speed_m_s(self, throttle_pct: float) -> float:
        """Target speed of an instruction, by linear interpolation, symmetric for reverse."""
        a = min(abs(float(throttle_pct)), self.throttle_table_pct[-1])
        pts, vals = self.throttle_table_pct, self.throttle_table_m_s
        for i in range(1, len(pts)):
            if a <= pts[i]:
                f = (a - pts[i - 1]) / (pts[i] - pts[i - 1])
                speed = vals[i - 1] + f * (vals[i] - vals[i - 1])
                return -speed if throttle_pct < 0 else speed
        return -vals[-1] if throttle_pct < 0 else vals[-1]

    def speed_to_throttle_pct(self, speed_m_s: float) -> float:
        """Inverse of :meth:`throttle_to_speed_m_s` (the first instruction reaching a speed)."""
        a = min(abs(float(speed_m_s)), self.throttle_table_m_s[-1])
        pts, vals = self.throttle_table_m_s, self.throttle_table_pct
        for i in range(1, len(pts)):
            if a <= pts[i] and pts[i] > pts[i - 1]:
                f = (a - pts[i - 1]) / (pts[i] - pts[i - 1])
                pct = vals[i - 1] + f * (vals[i] - vals[i - 1])
                return -pct if speed_m_s < 0 else pct
        return -vals[-1] if speed_m_s < 0 else vals[-1]

    def steering_to_wheel_deg(self, steering_pct: float) -> float:
        """Instruction -100..100 -> wheel angle, linear (0.45 deg per percent)."""
        return self.max_steering_deg * float(steering_pct) / 100.0


def profile_params(profile: str) -> CarParams:
    """The car of a profile: ``noisy`` = the reference, ``ideal`` = no noise, no misses."""
    if profile == "noisy":
        return CarParams()
    if profile == "ideal":
        return dataclasses.replace(
            CarParams(),
            gyro_noise_dps=0.0,
            wheel_speed_noise_cm_s=0.0,
            lidar_range_noise=0.0,
            lidar_miss_probability=0.0,
        )
    raise SimulationError(f"unknown profile {profile!r} (known: {', '.join(PROFILES)})")


@dataclass(frozen=True)
class CarModel:
    """A profile, reference parameters that differ from it, and effect terms."""

    profile: str = "noisy"
    car: CarParams = field(default_factory=CarParams)
    effects: tuple[Effect, ...] = ()

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise SimulationError(
                f"unknown profile {self.profile!r} (known: {', '.join(PROFILES)})"
            )
        Terms(self.effects)  # refuses duplicates

    @classmethod
    def from_profile(
        cls, profile: str = "noisy", effects: Iterable[Effect] = (), /, **car: Any
    ) -> CarModel:
        """The profile's car with ``car`` overrides (keyword: parameter name) and effects."""
        base = profile_params(profile)
        params = build(CarParams, {**_as_mapping(base), **car}, "car") if car else base
        return cls(profile=profile, car=params, effects=tuple(effects))

    def terms(self) -> Terms:
        return Terms(self.effects)

    def car_overrides(self) -> dict[str, Any]:
        """Reference parameters that differ from the profile's."""
        base = _as_mapping(profile_params(self.profile))
        mine = _as_mapping(self.car)
        return {k: v for k, v in mine.items() if base[k] != v}

    def with_effects(self, effects: Iterable[Effect]) -> CarModel:
        """This model with ``effects`` added; a term already present is replaced."""
        new = list(effects)
        names = {e.name for e in new}
        kept = [e for e in self.effects if e.name not in names]
        return dataclasses.replace(self, effects=tuple(kept + new))

    def describe(self) -> dict[str, Any]:
        """For meta.json: profile, car overrides, effects with parameters."""
        return {
            "profile": self.profile,
            "car": {
                k: list(v) if isinstance(v, tuple) else v for k, v in self.car_overrides().items()
            },
            "effects": [{"name": e.name, **e.params()} for e in self.effects],
        }

    # -- files --------------------------------------------------------------------------------
    def to_toml(self) -> str:
        lines = [
            "# carslam car model (docs/simulator.md): profile + reference overrides + effects",
            f"model_version = {MODEL_VERSION}",
            f"profile = {_toml_value(self.profile)}",
        ]
        overrides = self.car_overrides()
        if overrides:
            lines += ["", "[car]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in overrides.items()]
        for e in self.effects:
            lines += ["", f"[effects.{e.name}]"]
            if e.summary:
                lines.insert(len(lines) - 1, f"# {e.summary}")
            lines += [f"{k} = {_toml_value(v)}" for k, v in e.params().items()]
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml(), encoding="utf-8")


def model_from_mapping(doc: Mapping[str, Any], source: str) -> CarModel:
    """Validate a parsed model file; errors name ``source`` and the key."""
    known = {"model_version", "profile", "car", "effects"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise InputError(
            f"{source}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})"
        )
    version = doc.get("model_version", MODEL_VERSION)
    if version != MODEL_VERSION:
        raise InputError(f"{source}: model_version {version!r} is not supported ({MODEL_VERSION})")
    profile = doc.get("profile", "noisy")
    if profile not in PROFILES:
        raise InputError(f"{source}: profile {profile!r} is not one of {', '.join(PROFILES)}")
    car = doc.get("car", {})
    if not isinstance(car, Mapping):
        raise InputError(f"{source}: [car] must be a table")
    try:
        params = build(CarParams, {**_as_mapping(profile_params(profile)), **car}, "car")
    except ConfigError as exc:
        raise InputError(f"{source}: {exc}") from None
    effects_doc = doc.get("effects", {})
    if not isinstance(effects_doc, Mapping):
        raise InputError(f"{source}: [effects] must be tables [effects.NAME]")
    effects = []
    for name, params_doc in effects_doc.items():
        if not isinstance(params_doc, Mapping):
            raise InputError(f"{source}: [effects.{name}] must be a table")
        try:
            effects.append(make_effect(name, params_doc, f"effects.{name}"))
        except SimulationError as exc:
            raise InputError(f"{source}: {exc}") from None
    return CarModel(profile=profile, car=params, effects=tuple(effects))


def load_model(path: str | Path) -> CarModel:
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{p}: no such model file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: not valid TOML: {exc}") from None
    return model_from_mapping(doc, str(p))


def resolve_model(
    *,
    profile: str | None = None,
    model_path: str | Path | None = None,
    effect_specs: Iterable[str] = (),
) -> CarModel:
    """The model the command line asks for: ``--model`` (or the profile), then ``--effect``s.

    ``--profile`` given together with ``--model`` replaces the file's profile (its [car]
    overrides and effects stay); ``--effect`` adds a term or replaces the file's term of the
    same name.
    """
    if model_path is not None:
        model = load_model(model_path)
        if profile is not None and profile != model.profile:
            overrides = model.car_overrides()
            model = CarModel.from_profile(profile, model.effects, **overrides)
    else:
        model = CarModel.from_profile(profile or "noisy")
    return model.with_effects(parse_effect(s) for s in effect_specs)


def _as_mapping(params: CarParams) -> dict[str, Any]:
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise SimulationError(f"cannot write {value!r} to a model file")
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise SimulationError(f"cannot write {type(value).__name__} to a model file")
