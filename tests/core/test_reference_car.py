"""One home for the reference car: the sections that describe the car agree with the simulator's
car, so what the explorer plans is what the simulated car drives."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from carslam import reference_car as car
from carslam.explore.config import ExploreConfig
from carslam.explore.follower import steering_pct
from carslam.odometry.config import OdometryConfig
from carslam.sensor.config import CanConfig
from carslam.sim.model import CarParams


@pytest.mark.parametrize("curvature_1_m", [-3.0, -1.2, -0.4, 0.0, 0.25, 1.0, 3.5])
def test_explorer_steering_drives_the_simulated_car_on_the_planned_curve(
    curvature_1_m: float,
) -> None:
    """The follower's steering instruction for a curvature, through the simulator's servo
    model, gives that curvature (within the steering limit, which both take from the car)."""
    cfg, sim_car = ExploreConfig(), CarParams()
    assert 1.0 / cfg.min_turn_radius_m > 3.5  # every curvature above is within the limit
    delta_deg = sim_car.steering_to_wheel_deg(steering_pct(cfg, curvature_1_m))
    got = math.tan(math.radians(delta_deg)) / sim_car.wheelbase_m
    assert got == pytest.approx(curvature_1_m, abs=1e-12)


@pytest.mark.parametrize("speed_m_s", [-0.4, -0.1, 0.05, 0.2, 0.36, 0.45, 1.0])
def test_explorer_throttle_gives_the_simulated_cars_speed(speed_m_s: float) -> None:
    throttle = ExploreConfig().speed_to_throttle_pct(speed_m_s)
    assert CarParams().throttle_to_speed_m_s(throttle) == pytest.approx(speed_m_s, abs=1e-12)


def test_every_section_describing_the_car_defaults_to_the_reference_car() -> None:
    sim, explore, odo, can = CarParams(), ExploreConfig(), OdometryConfig(), CanConfig()
    assert sim.wheelbase_m == explore.wheelbase_m == car.WHEELBASE_M
    assert sim.rear_track_m == odo.track_m == car.REAR_TRACK_M
    assert sim.wheel_circumference_m == odo.wheel_circumference_m == car.WHEEL_CIRCUMFERENCE_M
    assert sim.magnets_per_wheel == odo.pulses_per_revolution == car.MAGNETS_PER_WHEEL
    assert sim.lidar_mount == can.lidar_mount == car.LIDAR_MOUNT
    assert sim.max_steering_deg == explore.max_steering_deg == car.MAX_STEERING_DEG
    for section in (sim, explore):
        assert section.throttle_table_pct == car.THROTTLE_TABLE_PCT
        assert section.throttle_table_m_s == car.THROTTLE_TABLE_M_S
        assert section.body_rear_m == car.BODY_REAR_M
        assert section.body_front_m == car.BODY_FRONT_M
        assert section.body_half_width_m == car.BODY_HALF_WIDTH_M


def test_firmware_protocols_built_in_car_is_the_reference_car() -> None:
    """firmware_protocol imports nothing from carslam, so its fake STM32 keeps its own copy."""
    from firmware_protocol import source

    assert source.WHEELBASE_M == car.WHEELBASE_M
    assert source.REAR_TRACK_M == car.REAR_TRACK_M
    assert car.LIDAR_MOUNT == (source.LIDAR_MOUNT_X_M, 0.0, 0.0)
    assert math.isclose(source.PULSE_M, car.WHEEL_CIRCUMFERENCE_M / car.MAGNETS_PER_WHEEL)


def test_reading_the_explore_section_stays_cheap() -> None:
    """The sections import the reference car, nothing heavier (no numpy, no simulator)."""
    code = (
        "import sys, carslam.explore.config, carslam.odometry.config\n"
        "print(sorted(m for m in sys.modules if m.startswith(('carslam', 'numpy'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    loaded = set(eval(out))
    assert loaded == {
        "carslam",
        "carslam.config",
        "carslam.errors",
        "carslam.explore",
        "carslam.explore.config",
        "carslam.odometry",
        "carslam.odometry.config",
        "carslam.reference_car",
    }


def test_no_car_number_is_set_in_two_config_sections() -> None:
    """A car that differs from the reference sets each number once."""
    import dataclasses

    from carslam.config import SECTIONS, section_class

    car_keys = {"wheelbase_m", "track_m", "wheel_circumference_m", "pulses_per_revolution",
                "lidar_mount_x_m", "lidar_mount_y_m", "lidar_mount_yaw_rad", "max_steering_deg",
                "throttle_table_pct", "throttle_table_m_s",
                "body_rear_m", "body_front_m", "body_half_width_m"}  # fmt: skip
    where: dict[str, list[str]] = {}
    for name in SECTIONS:
        for f in dataclasses.fields(section_class(name)):
            if f.name in car_keys:
                where.setdefault(f.name, []).append(name)
    assert where.keys() == car_keys
    assert {k: v for k, v in where.items() if len(v) > 1} == {}
