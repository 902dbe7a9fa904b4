"""Each effect term changes the signal it should and no other, bit-exactly, as its formula says."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from carslam.sim.effects import EFFECTS, Effect, make_effect
from carslam.sim.model import CarModel
from carslam.sim.source import SimSource
from carslam.sim.world import World, box_walls

from .helpers import PERIOD_S, box_world, run_source

MOTION = {"truth", "gyro", "wheel", "pulses", "lidar"}
STEERING = {"truth", "gyro", "pulses", "lidar"}  # the speed (wheel_speed) does not depend on it

#: effect -> (parameters, the signals it changes)
EXPECTED: dict[str, tuple[dict[str, float], set[str]]] = {
    "gyro_bias": ({"bias_dps": 0.7}, {"gyro"}),
    "gyro_scale": ({"scale": 1.05}, {"gyro"}),
    "gyro_bias_drift": ({"drift_dps_per_min": 3.0}, {"gyro"}),
    "encoder_scale": ({"scale": 0.43}, {"wheel"}),
    "wheel_slip": ({"slip_s": 0.1}, {"wheel", "pulses"}),
    "velocity_lag": ({"tau_s": 0.6}, MOTION),
    "steering_offset": ({"offset_deg": 3.0}, STEERING),
    "steering_lag": ({"tau_s": 0.3}, STEERING),
    "lidar_yaw_offset": ({"offset_deg": 1.5}, {"lidar"}),
    "lidar_range_bias": ({"bias_m": 0.03}, {"lidar"}),
    "lidar_latency": ({"latency_s": 0.05}, {"lidar"}),
    "lidar_incidence_dropout": ({"threshold_deg": 30.0, "slope": 0.6}, {"lidar"}),
    "lidar_range_dropout": ({"start_m": 2.0, "slope": 0.5}, {"lidar"}),
    "motion_skew": ({}, {"lidar"}),
}


def _world() -> World:
    walls = box_walls(0.0, 0.0, 8.0, 6.0) + box_walls(4.0, 3.5, 4.6, 4.1)
    return World("fx", (8.0, 6.0), np.array(walls, dtype=float), (1.5, 1.5, 0.2))


def _commands(t: float) -> tuple[float, float, bool]:
    if t < 0.5:
        return (0, 0, False)
    if t < 2.0:
        return (20, 30, True)
    if t < 3.0:
        return (15, -40, True)
    return (0, 0, True)


def _signals(effects: list[Effect]) -> dict[str, np.ndarray]:
    sig, _ = run_source(_world(), "noisy", effects, commands=_commands, duration_s=4.0, seed=3)
    return sig.arrays()


@pytest.fixture(scope="module")
def baseline() -> dict[str, np.ndarray]:
    return _signals([])


def test_catalogue_is_covered() -> None:
    assert set(EXPECTED) == set(EFFECTS)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_effect_changes_its_signal_and_no_other(name: str, baseline: dict[str, np.ndarray]) -> None:
    params, changes = EXPECTED[name]
    got = _signals([make_effect(name, params)])
    changed = {k for k in baseline if not np.array_equal(baseline[k], got[k])}
    assert changed == changes
    if name.endswith("dropout"):
        # dropouts only add misses: each bin is unchanged or became 0
        diff = baseline["lidar"] != got["lidar"]
        assert np.all(got["lidar"][diff] == 0) and diff.sum() > 50


def test_same_seed_same_signals_other_seed_different(baseline: dict[str, np.ndarray]) -> None:
    again = _signals([])
    for k in baseline:
        np.testing.assert_array_equal(baseline[k], again[k])
    other, _ = run_source(_world(), "noisy", commands=_commands, duration_s=4.0, seed=4)
    assert not np.array_equal(other.arrays()["gyro"], baseline["gyro"])
    np.testing.assert_array_equal(other.arrays()["truth"], baseline["truth"])


# -- the formulas, on the ideal (noise-free) profile -------------------------------------------


def _ideal(effects: list[Effect], **kw: Any) -> dict[str, np.ndarray]:
    sig, _ = run_source(_world(), "ideal", effects, commands=_commands, duration_s=4.0, **kw)
    return sig.arrays() | {"v": np.array(sig.v), "t": np.array(sig.t_s)}


@pytest.fixture(scope="module")
def ideal() -> dict[str, np.ndarray]:
    return _ideal([])


def test_gyro_terms(ideal: dict[str, np.ndarray]) -> None:
    bias = _ideal([make_effect("gyro_bias", {"bias_dps": 0.7})])
    assert np.all(np.abs(bias["gyro"] - ideal["gyro"] - 0.7 * 131) <= 1)
    drift = _ideal([make_effect("gyro_bias_drift", {"drift_dps_per_min": 3.0})])
    expected = 3.0 * ideal["t"] / 60.0 * 131
    assert np.all(np.abs(drift["gyro"] - ideal["gyro"] - expected) <= 1)
    both = _ideal(
        [
            make_effect("gyro_bias", {"bias_dps": 0.7}),
            make_effect("gyro_bias_drift", {"drift_dps_per_min": 3.0}),
        ]
    )
    assert np.all(np.abs(both["gyro"] - ideal["gyro"] - 0.7 * 131 - expected) <= 1)
    scale = _ideal([make_effect("gyro_scale", {"scale": 1.05})])
    assert np.all(np.abs(scale["gyro"] - 1.05 * ideal["gyro"]) <= 0.5 * 1.05 + 0.5)


def test_encoder_scale_scales_wheel_speed_not_pulses(ideal: dict[str, np.ndarray]) -> None:
    got = _ideal([make_effect("encoder_scale", {"scale": 0.43})])
    np.testing.assert_array_equal(got["wheel"], np.floor(0.43 * 100 * np.abs(ideal["v"])))
    np.testing.assert_array_equal(got["pulses"], ideal["pulses"])


def test_wheel_slip_adds_slip_times_acceleration() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.0))
    src = SimSource(
        world, CarModel.from_profile("ideal", [make_effect("wheel_slip", {"slip_s": 0.2})])
    )
    src.apply_command(20, 0, True)
    src.step(0.2)
    v, a = src.vehicle.v_m_s, src.vehicle.accel_m_s2
    assert a == pytest.approx((0.49 - v) / 0.35, rel=2e-3)
    assert src.odometry().wheel_speed_cm_s == math.floor(100 * (abs(v) + 0.2 * abs(a)))
    base = SimSource(world, CarModel.from_profile("ideal"))
    base.apply_command(20, 0, True)
    base.step(0.2)
    assert src.odometry().pulses_left > base.odometry().pulses_left


def test_lidar_range_bias_adds_to_every_return(ideal: dict[str, np.ndarray]) -> None:
    got = _ideal([make_effect("lidar_range_bias", {"bias_m": 0.03})])
    ok = (ideal["lidar"] > 0) & (got["lidar"] > 0)
    assert np.all(np.abs(got["lidar"][ok].astype(int) - ideal["lidar"][ok] - 30) <= 1)


def _standing(effects: list[Effect], seconds: float = 1.0) -> np.ndarray:
    sig, _ = run_source(box_world(6.0, 4.0, (1.3, 1.7, 0.4)), "ideal", effects, duration_s=seconds)
    return np.array(sig.scans)


def test_lidar_yaw_offset_rotates_the_beams() -> None:
    base = _standing([])
    got = _standing([make_effect("lidar_yaw_offset", {"offset_deg": 1.0})])  # one bin
    rolled = np.roll(base, -1, axis=1)
    assert np.max(np.abs(got.astype(int) - rolled)) <= 1
    assert np.mean(got == rolled) > 0.99


def test_motion_skew_changes_nothing_for_a_standing_car_and_uses_bin_times() -> None:
    base = _standing([])
    np.testing.assert_array_equal(_standing([make_effect("motion_skew")]), base)
    world = _world()
    model = CarModel.from_profile("ideal", [make_effect("motion_skew")])
    src = SimSource(world, model)
    src.lidar.period_s = PERIOD_S
    src.apply_command(20, 40, True)
    src.step(1.0)
    reading = src.lidar_revolution(1.0, 360)
    assert reading.ranges_mm[0] > 0 and np.all(reading.ranges_mm[1:] == 0)  # not measured yet
    for k in range(1, 361):
        src.step(1.0 + k * PERIOD_S / 360)
    snap = src.last_scan()
    assert snap is not None and np.count_nonzero(snap.ranges_mm) > 300
    for k in (0, 90, 359):
        expected = src.pose_at(1.0 + k * PERIOD_S / 360)
        x, y, yaw = snap.poses[k]
        assert (x, y, math.atan2(math.sin(yaw), math.cos(yaw))) == pytest.approx(expected, abs=1e-9)


def test_lidar_latency_of_one_period_gives_the_previous_scan() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.1))
    cmd = lambda t: (15, 10, True)  # noqa: E731
    base, _ = run_source(world, "ideal", commands=cmd, duration_s=3.0)
    late, _ = run_source(
        world,
        "ideal",
        [make_effect("lidar_latency", {"latency_s": PERIOD_S})],
        commands=cmd,
        duration_s=3.0,
    )
    b, g = np.array(base.scans), np.array(late.scans)
    assert np.max(np.abs(g[1:].astype(int) - b[:-1])) <= 1
    assert not np.array_equal(g[1:], b[1:])


def _miss_fraction(
    effect: dict[str, float], name: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standing noisy car, 30 s: observed miss fraction per bin, analytic range and incidence."""
    from .test_sensors import box_ranges

    sig, _ = run_source(
        box_world(8.0, 5.0, (1.0, 1.5, 0.3)), "noisy", [make_effect(name, effect)], duration_s=30.0
    )
    scans = np.array(sig.scans)
    r, inc = box_ranges((1.0 + 0.1 * math.cos(0.3), 1.5 + 0.1 * math.sin(0.3)), 0.3, 8.0, 5.0)
    return np.mean(scans == 0, axis=0), r, inc


@pytest.mark.parametrize(
    ("name", "params"),
    [
        ("lidar_range_dropout", {"start_m": 2.0, "slope": 0.8}),
        ("lidar_incidence_dropout", {"threshold_deg": 30.0, "slope": 0.7}),
    ],
)
def test_dropout_probability_follows_the_formula(name: str, params: dict[str, float]) -> None:
    observed, r, inc = _miss_fraction(params, name)
    n_scans = 30 * 5.5
    if name == "lidar_range_dropout":
        p = 0.01 + params["slope"] * np.maximum(0, r - params["start_m"]) / (12 - params["start_m"])
    else:
        p = 0.01 + params["slope"] * np.maximum(0, inc - params["threshold_deg"]) / (
            90 - params["threshold_deg"]
        )
    p = np.minimum(1.0, p)
    # all bins together, and the high and low halves separately, within 4 sigma
    for sel in (np.ones_like(p, bool), p > np.median(p), p <= np.median(p)):
        expected = p[sel].sum()
        sigma = math.sqrt(np.sum(p[sel] * (1 - p[sel])) / n_scans)
        assert observed[sel].sum() == pytest.approx(expected, abs=4 * sigma + 0.1)


def test_gyro_bias_drift_runs_on_seconds_since_the_stm32_booted() -> None:
    model = CarModel.from_profile(
        "ideal", [make_effect("gyro_bias_drift", {"drift_dps_per_min": 60.0})]
    )
    src = SimSource(box_world(), model)
    lsb_per_dps = model.car.gyro_lsb_per_dps
    src.step(10.0)
    assert src.odometry().gyro_z_lsb == round(10.0 * lsb_per_dps)  # 1 deg/s per s since boot
    src.reset()  # as the emulator does at an STM32 reset: step(t), then reset()
    assert src.boot_s == 10.0
    assert src.odometry().gyro_z_lsb == 0
    src.step(14.0)
    assert src.odometry().gyro_z_lsb == round(4.0 * lsb_per_dps)
