"""Effect terms and model files: registry, parsing, TOML round trips, errors."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from carslam.errors import InputError, SimulationError
from carslam.sim.effects import EFFECTS, Effect, Terms, make_effect, parse_effect
from carslam.sim.model import (
    CarModel,
    CarParams,
    load_model,
    model_from_mapping,
    profile_params,
    resolve_model,
)

CATALOGUE = {
    "gyro_bias": {"bias_dps"},
    "gyro_scale": {"scale"},
    "gyro_bias_drift": {"drift_dps_per_min"},
    "encoder_scale": {"scale"},
    "wheel_slip": {"slip_s"},
    "velocity_lag": {"tau_s"},
    "steering_offset": {"offset_deg"},
    "steering_lag": {"tau_s"},
    "lidar_yaw_offset": {"offset_deg"},
    "lidar_range_bias": {"bias_m"},
    "lidar_latency": {"latency_s"},
    "lidar_incidence_dropout": {"threshold_deg", "slope"},
    "lidar_range_dropout": {"start_m", "slope"},
    "motion_skew": set(),
}


def test_registry_is_the_catalogue() -> None:
    assert list(EFFECTS) == list(CATALOGUE)
    for name, params in CATALOGUE.items():
        cls = EFFECTS[name]
        assert cls.name == name
        assert {f.name for f in dataclasses.fields(cls)} == params
        assert cls.summary


def test_reference_values_are_the_noisy_profile() -> None:
    car = profile_params("noisy")
    assert car.wheelbase_m == 0.26 and car.rear_track_m == 0.16
    assert car.pulse_m == pytest.approx(0.0204)
    assert car.lidar_mount == (0.10, 0.0, 0.0)
    assert car.throttle_table_pct == (0.0, 5.0, 10.0, 15.0, 20.0, 100.0)
    assert car.throttle_table_m_s == (0.0, 0.0982, 0.233, 0.36, 0.49, 2.45)
    assert car.speed_tau_s == 0.35 and car.steering_tau_s == 0.12
    assert car.max_steering_deg == 45.0
    assert car.gyro_noise_dps == 0.1 and car.gyro_lsb_per_dps == 131.0
    assert car.gyro_range_dps == 250.0 and car.wheel_speed_noise_cm_s == 1.0
    assert car.lidar_rate_hz == 5.5 and car.lidar_range_noise == 0.01
    assert (car.lidar_range_min_m, car.lidar_range_max_m) == (0.15, 12.0)
    assert car.lidar_miss_probability == 0.01
    ideal = profile_params("ideal")
    assert ideal.gyro_noise_dps == ideal.wheel_speed_noise_cm_s == 0.0
    assert ideal.lidar_range_noise == ideal.lidar_miss_probability == 0.0
    assert ideal.wheelbase_m == car.wheelbase_m


def test_throttle_table_interpolates_symmetrically() -> None:
    car = CarParams()
    assert car.throttle_to_speed_m_s(15) == pytest.approx(0.36)
    assert car.throttle_to_speed_m_s(-15) == pytest.approx(-0.36)
    assert car.throttle_to_speed_m_s(12.5) == pytest.approx((0.233 + 0.36) / 2)
    assert car.throttle_to_speed_m_s(100) == pytest.approx(2.45)
    assert car.throttle_to_speed_m_s(0) == 0.0
    for pct in np.linspace(-100, 100, 41):
        assert car.speed_to_throttle_pct(car.throttle_to_speed_m_s(pct)) == pytest.approx(pct)
    assert car.steering_to_wheel_deg(100) == 45.0 and car.steering_to_wheel_deg(-10) == -4.5


def test_parse_effect_forms() -> None:
    e = parse_effect("gyro_bias:bias_dps=0.25")
    assert e.name == "gyro_bias" and e.params() == {"bias_dps": 0.25}
    e = parse_effect(" lidar_incidence_dropout : threshold_deg=30, slope=0.2 ")
    assert e.params() == {"threshold_deg": 30.0, "slope": 0.2}
    assert parse_effect("motion_skew").params() == {}
    assert parse_effect("velocity_lag").params() == EFFECTS["velocity_lag"]().params()
    for e in (parse_effect(n) for n in EFFECTS):
        assert parse_effect(e.spec()) == e


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("gyro_bais:bias_dps=1", "unknown effect 'gyro_bais'"),
        ("gyro_bias:bias=1", "unknown key gyro_bias.bias"),
        ("gyro_bias:bias_dps=x", "bias_dps must be a number"),
        ("gyro_bias:bias_dps", "expected k=v"),
        ("velocity_lag:tau_s=-1", "below the minimum"),
        ("lidar_incidence_dropout:threshold_deg=95", "above the maximum"),
    ],
)
def test_parse_effect_errors(text: str, needle: str) -> None:
    with pytest.raises(SimulationError, match=needle.replace("[", r"\[").replace(".", r"\.")):
        parse_effect(text)


def test_terms_fold_and_refuse_duplicates() -> None:
    t = Terms(
        [
            make_effect("gyro_bias", {"bias_dps": 0.5}),
            make_effect("gyro_bias_drift", {"drift_dps_per_min": 0.6}),
            make_effect("gyro_scale", {"scale": 1.1}),
        ]
    )
    assert t.gyro_scale == pytest.approx(1.1)
    assert t.gyro_offset_dps(60.0) == pytest.approx(0.5 + 0.6)
    assert t.speed_tau_s(0.35) == 0.35
    assert not t.has_dropout and not t.lidar_motion_skew
    with pytest.raises(SimulationError, match="more than once"):
        Terms([make_effect("gyro_bias"), make_effect("gyro_bias", {"bias_dps": 1.0})])
    assert Terms([]).gyro_scale == 1.0 and Terms([]).wheel_speed_scale == 1.0


def _random_model(rng: np.random.Generator) -> CarModel:
    names = rng.choice(list(EFFECTS), size=int(rng.integers(0, 8)), replace=False)
    effects: list[Effect] = []
    for name in names:
        cls = EFFECTS[str(name)]
        params = {}
        for f in dataclasses.fields(cls):
            lo, hi = f.metadata["min"], f.metadata["max"]
            params[f.name] = float(rng.uniform(lo, hi))
        effects.append(make_effect(str(name), params))
    profile = str(rng.choice(["ideal", "noisy"]))
    car: dict[str, Any] = {}
    if rng.random() < 0.5:
        car["wheelbase_m"] = float(rng.uniform(0.2, 0.3))
    if rng.random() < 0.5:
        car["lidar_mount"] = (0.12, 0.01, 0.02)
    return CarModel.from_profile(profile, effects, **car)


def test_model_toml_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    for i in range(30):
        model = _random_model(rng)
        path = tmp_path / f"m{i}.toml"
        model.save(path)
        again = load_model(path)
        assert again == model, path.read_text()
        assert again.to_toml() == model.to_toml()


def test_model_file_example() -> None:
    text = """
model_version = 1
profile = "ideal"
[car]
wheelbase_m = 0.27
[effects.gyro_bias]
bias_dps = 0.42
[effects.motion_skew]
"""
    m = model_from_mapping(tomllib.loads(text), "x.toml")
    assert m.profile == "ideal" and m.car.wheelbase_m == 0.27 and m.car.gyro_noise_dps == 0.0
    assert [e.name for e in m.effects] == ["gyro_bias", "motion_skew"]
    assert m.car_overrides() == {"wheelbase_m": 0.27}


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('profile = "wild"', "profile 'wild'"),
        ("model_version = 7", "model_version 7"),
        ("colour = 1", "unknown key 'colour'"),
        ("[car]\nwheelbase = 0.3", "unknown key car.wheelbase"),
        ("[car]\nwheelbase_m = -1.0", "car.wheelbase_m"),
        ("[effects.gyro_bais]\nbias_dps = 1.0", "unknown effect 'gyro_bais'"),
        ("[effects.gyro_bias]\nbias_dps = 'x'", "gyro_bias.bias_dps"),
        ("effects = 3", "[effects] must be tables"),
        ("[car", "not valid TOML"),
    ],
)
def test_model_file_errors_name_file_and_key(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "car.toml"
    path.write_text(text)
    with pytest.raises(InputError) as exc:
        load_model(path)
    assert str(path) in str(exc.value) and needle in str(exc.value)


def test_missing_model_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such model file"):
        load_model(tmp_path / "nope.toml")


def test_resolve_model_precedence(tmp_path: Path) -> None:
    path = tmp_path / "m.toml"
    CarModel.from_profile(
        "ideal", [make_effect("gyro_bias", {"bias_dps": 1.0})], wheelbase_m=0.3
    ).save(path)
    m = resolve_model(model_path=path, effect_specs=["gyro_bias:bias_dps=2", "motion_skew"])
    assert m.profile == "ideal" and m.car.wheelbase_m == 0.3
    assert {e.name: e.params() for e in m.effects} == {
        "gyro_bias": {"bias_dps": 2.0},
        "motion_skew": {},
    }
    m = resolve_model(profile="noisy", model_path=path)
    assert m.profile == "noisy" and m.car.gyro_noise_dps == 0.1 and m.car.wheelbase_m == 0.3
    assert resolve_model() == CarModel()


def test_terms_support_fitting() -> None:
    e = make_effect("lidar_incidence_dropout")
    assert type(e).bounds() == {"threshold_deg": (0.0, 89.0), "slope": (0.0, 100.0)}
    f = e.replace(slope=0.25)
    assert f.params() == {"threshold_deg": 40.0, "slope": 0.25} and e.params()["slope"] == 0.5
    with pytest.raises(SimulationError, match="above the maximum"):
        e.replace(threshold_deg=120.0)
    assert EFFECTS["motion_skew"].bounds() == {}
