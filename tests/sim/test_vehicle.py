"""Kinematics against closed forms; step independence; lags; enable; collisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam.sim.effects import Terms, make_effect
from carslam.sim.model import CarModel, CarParams
from carslam.sim.source import SimSource
from carslam.sim.vehicle import Vehicle

from .helpers import box_world, run_source


def _fit_circle(xy: np.ndarray) -> tuple[float, float, float]:
    """Least-squares circle (Kasa fit): centre x, centre y, radius."""
    x, y = xy[:, 0], xy[:, 1]
    a = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    b = x**2 + y**2
    cx, cy, c = np.linalg.lstsq(a, b, rcond=None)[0]
    return float(cx), float(cy), float(math.sqrt(c + cx**2 + cy**2))


@pytest.mark.parametrize(("steering", "throttle"), [(40, 15), (-70, 10), (100, 20), (15, -15)])
def test_constant_steering_drives_a_circle_of_radius_l_over_tan_delta(
    steering: int, throttle: int
) -> None:
    world = box_world(40.0, 40.0, (20.0, 20.0, 0.3))
    sig, _ = run_source(
        world, "ideal", commands=lambda t: (throttle, steering, True), duration_s=12.0, lidar=False
    )
    xy = np.array(sig.truth)[400:, :2]  # after 4 s: the lags have settled (to 1e-5)
    _, _, radius = _fit_circle(xy)
    car = CarParams()
    expected = car.wheelbase_m / math.tan(math.radians(0.45 * abs(steering)))
    assert radius == pytest.approx(expected, rel=1e-4)
    # yaw rate = v tan(delta) / l, the sign from steering and direction
    yaw = np.unwrap(np.array(sig.truth)[400:, 2])
    rate = np.polyfit(np.array(sig.t_s)[400:], yaw, 1)[0]
    v = car.throttle_to_speed_m_s(throttle)
    assert rate == pytest.approx(v * math.tan(math.radians(0.45 * steering)) / 0.26, rel=1e-4)


def test_speed_follows_the_table_through_a_first_order_lag() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.0))
    sig, _ = run_source(
        world, "ideal", commands=lambda t: (15, 0, t >= 1.0), duration_s=4.0, lidar=False
    )
    t, v = np.array(sig.t_s), np.array(sig.v)
    # the command takes effect at t = 1.0 s; v(t) = 0.36 (1 - exp(-(t - 1) / 0.35))
    for dt in (0.1, 0.35, 1.0, 2.5):
        i = int(np.argmin(abs(t - (1.0 + dt))))
        assert v[i] == pytest.approx(0.36 * (1 - math.exp(-(t[i] - 1.0) / 0.35)), rel=1e-6)
    # distance driven = integral of v
    x = np.array(sig.truth)[:, 0] - 2.0
    tt = t[-1] - 1.0
    expected = 0.36 * (tt - 0.35 * (1 - math.exp(-tt / 0.35)))
    assert x[-1] == pytest.approx(expected, rel=1e-5)


def test_velocity_lag_effect_replaces_the_time_constant() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.0))
    sig, _ = run_source(
        world,
        "ideal",
        [make_effect("velocity_lag", {"tau_s": 0.8})],
        commands=lambda t: (20, 0, True),
        duration_s=2.0,
        lidar=False,
    )
    i = 100  # t = 1.0 s, command applied at t = 0
    assert sig.v[i] == pytest.approx(0.49 * (1 - math.exp(-1.0 / 0.8)), rel=1e-6)


def test_steering_lag_and_offset() -> None:
    car = CarParams()
    world = box_world()
    v = Vehicle(car, Terms([make_effect("steering_offset", {"offset_deg": 2.0})]), world)
    v.apply_command(0, 50, True)
    v.advance_to(0.12)
    target = math.radians(22.5 + 2.0)
    assert v.delta_rad == pytest.approx(target * (1 - math.exp(-1.0)), rel=1e-9)
    # disabled: instruction 0, the offset stays
    v.apply_command(50, 50, False)
    v.advance_to(5.0)
    assert v.delta_rad == pytest.approx(math.radians(2.0), rel=1e-6)
    assert v.v_target_m_s == 0.0
    v2 = Vehicle(car, Terms([make_effect("steering_lag", {"tau_s": 0.3})]), world)
    v2.apply_command(0, 50, True)
    v2.advance_to(0.3)
    assert v2.delta_rad == pytest.approx(math.radians(22.5) * (1 - math.exp(-1.0)), rel=1e-9)


def test_disable_brings_the_car_to_a_stop() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.0))
    sig, _ = run_source(
        world, "ideal", commands=lambda t: (20, 0, t < 2.0), duration_s=6.0, lidar=False
    )
    assert sig.v[199] > 0.4
    assert abs(sig.v[-1]) < 0.49 * math.exp(-3.9 / 0.35) + 1e-9
    assert sig.wheel[-1] == 0


def test_result_does_not_depend_on_the_callers_step() -> None:
    world = box_world(20.0, 20.0, (10.0, 10.0, 0.0))
    model = CarModel.from_profile("ideal")

    def drive(times: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float]]:
        src = SimSource(world, model, seed=1)
        applied = None
        for t in times:
            src.step(float(t))
            cmd = (15, 40, True) if t < 3.0 else (-10, -80, True)
            if cmd != applied:
                src.apply_command(*cmd)
                applied = cmd
        src.step(6.0)
        return src.pose(), src.vehicle.wheel_paths_m()

    coarse = drive(np.arange(0, 6.0, 0.05))
    fine = drive(np.arange(0, 6.0, 0.001))
    rng = np.random.default_rng(0)
    irregular = np.concatenate([[0.0], np.sort(rng.uniform(0, 6.0, 400)), [3.0]])
    # the command changes in the same millisecond in all three: identical results
    irregular = np.sort(np.unique(np.concatenate([irregular, [3.0]])))
    assert coarse == fine
    assert drive(irregular) == fine


def test_a_wall_stops_the_car_and_is_reported() -> None:
    world = box_world(4.0, 4.0, (1.0, 2.0, 0.0))
    sig, src = run_source(
        world, "ideal", commands=lambda t: (20, 0, True), duration_s=10.0, lidar=False
    )
    x = np.array(sig.truth)[:, 0]
    assert x.max() + 0.34 < 4.0 - 0.095 + 1e-9  # the nose never enters the wall
    assert x.max() + 0.34 > 4.0 - 0.095 - 0.002
    assert len(src.collisions) == 1
    c = src.collisions[0]
    assert 5.0 < c.t_s < 7.5 and c.x_m == pytest.approx(x.max(), abs=1e-3)
    assert sig.v[-1] == 0.0 and sig.wheel[-1] <= 3
    # reversing away works
    src.apply_command(-15, 0, True)
    src.step(12.0)
    assert src.pose()[0] < x.max() - 0.3


def test_start_inside_a_wall_is_refused() -> None:
    from carslam.errors import SimulationError

    with pytest.raises(SimulationError, match="into a wall"):
        SimSource(box_world(4.0, 4.0, (3.8, 2.0, 0.0)))
