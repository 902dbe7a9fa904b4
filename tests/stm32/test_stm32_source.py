"""CircleSource: kinematics, sensor model, ray cast, determinism; SensorSource conformance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_protocol.source import (
    GYRO_LSB_PER_DPS,
    PULSE_M,
    WALL_CLEARANCE_M,
    WHEELBASE_M,
    CircleSource,
    SensorSource,
    circle_pillar_clearance_m,
    ray_cast,
    room_walls,
    speed_to_throttle_pct,
    throttle_to_speed_m_s,
)


def drive(src: CircleSource, throttle: float, steering: float, seconds: float, dt: float = 0.01):
    src.apply_command(throttle, steering, True)
    n0 = round(src.t_s / dt)
    for k in range(n0 + 1, n0 + round(seconds / dt) + 1):
        src.step(k * dt)


def test_is_a_sensor_source() -> None:
    assert isinstance(CircleSource(), SensorSource)


def test_throttle_table() -> None:
    assert throttle_to_speed_m_s(0) == 0.0
    assert throttle_to_speed_m_s(15) == pytest.approx(0.36)
    assert throttle_to_speed_m_s(-20) == pytest.approx(-0.49)
    assert throttle_to_speed_m_s(60) == pytest.approx(0.49 + (2.45 - 0.49) * 0.5)
    for pct in (3.0, 12.0, 50.0, -70.0):
        assert speed_to_throttle_pct(throttle_to_speed_m_s(pct)) == pytest.approx(pct)


def test_constant_command_drives_a_circle_of_radius_l_over_tan_delta() -> None:
    src = CircleSource(noise=False)
    throttle, steering = src.circle_command()
    delta = math.radians(45.0 * steering / 100)
    radius = WHEELBASE_M / math.tan(delta)
    assert radius == pytest.approx(1.0, abs=0.05)
    cx, cy = src.x_m, src.y_m + radius  # centre to the left of the start pose
    v = throttle_to_speed_m_s(throttle)
    period_s = 2 * math.pi * radius / v
    for _ in range(8):
        drive(src, throttle, steering, period_s / 8)
        assert math.hypot(src.x_m - cx, src.y_m - cy) == pytest.approx(radius, abs=1e-9)
    # one full lap: back at the start, heading the same
    assert (src.x_m, src.y_m) == pytest.approx((3.0, 1.0), abs=0.01)
    assert not src.collided


def test_gyro_speed_and_pulses_without_noise() -> None:
    src = CircleSource(noise=False)
    drive(src, 15, 32, 5.0)
    od = src.odometry()
    w_dps = math.degrees(src.yaw_rate_rad_s)
    assert od.gyro_z_lsb == round(w_dps * GYRO_LSB_PER_DPS)
    assert od.wheel_speed_cm_s == int(36.0)
    # rear wheels at +-0.08 m: the outer (right) wheel travels further on a left turn
    path = 0.36 * 5.0
    w = src.yaw_rate_rad_s
    assert od.pulses_left == int((0.36 - w * 0.08) * 5.0 / PULSE_M + 1e-9)
    assert od.pulses_right == int((0.36 + w * 0.08) * 5.0 / PULSE_M + 1e-9)
    assert od.pulses_left < path / PULSE_M < od.pulses_right
    src.reset()
    assert src.odometry().pulses_left == 0 and src.pose()[0] != 3.0


def test_disabled_and_stand_mode_do_not_move() -> None:
    src = CircleSource(noise=False)
    src.apply_command(50, 0, False)
    src.step(1.0)
    assert src.pose() == (3.0, 1.0, 0.0)
    stand = CircleSource(mode="stand", noise=False)
    drive(stand, 50, 10, 1.0)
    assert stand.pose() == (3.0, 2.0, 0.0) and stand.odometry().wheel_speed_cm_s == 0


def test_reverse_flag_and_wall_stop() -> None:
    src = CircleSource(noise=False)
    drive(src, -40, 0, 0.1)
    assert src.odometry().reverse
    drive(src, 100, 0, 5.0)  # straight at 2.45 m/s into the right wall
    assert src.collided and src.x_m <= 6.0 - 0.15 and src.v_m_s == 0.0


def test_circle_pillar_clearance_geometry() -> None:
    # 6 x 4 m: pillar centre (4.5, 2.88); the circle's closest point is on its upper right
    assert circle_pillar_clearance_m(6.0, 4.0, (3.0, 2.0), 1.0) == pytest.approx(0.354, abs=2e-3)
    # a circle through the pillar's centre crosses it
    assert circle_pillar_clearance_m(4.0, 4.0, (2.0, 2.88), 1.0) == 0.0
    # far from the pillar: the x gap alone (circle's right end at 3.5, pillar side at 7.3)
    assert circle_pillar_clearance_m(10.0, 4.0, (2.5, 2.88), 1.0) == pytest.approx(3.8, abs=1e-3)


@pytest.mark.parametrize(
    "room_m", [(3, 3), (4, 3), (3, 4), (4, 4), (5, 3), (3, 5), (4, 5), (5, 4), (6, 4), (5, 5)]
)
def test_pillar_clearance_predicts_whether_the_circle_car_collides(room_m: tuple) -> None:
    src = CircleSource(room_m=room_m, noise=False)
    drive(src, *src.circle_command(), seconds=20.0)  # about one and a half laps
    assert src.collided == (src.pillar_clearance_m() < WALL_CLEARANCE_M)
    if not src.collided:
        w, h = room_m
        assert math.hypot(src.x_m - w / 2, src.y_m - h / 2) == pytest.approx(1.0, abs=0.03)


def test_ray_cast_in_a_box_matches_geometry() -> None:
    walls = room_walls(6.0, 4.0)[:4]
    angles = np.radians([0.0, 90.0, 180.0, 270.0, 45.0])
    d = ray_cast((3.0, 1.0), angles, walls)
    assert d[:4] == pytest.approx([3.0, 3.0, 3.0, 1.0])
    assert d[4] == pytest.approx(3.0 * math.sqrt(2))


def test_lidar_without_noise_sees_the_room() -> None:
    src = CircleSource(noise=False)
    r = src.lidar_revolution(0.0, 360)
    assert r.ranges_mm.dtype == np.uint16 and r.ranges_mm.shape == (360,)
    # the lidar sits 0.10 m ahead of the rear axle: (3.1, 1.0) heading +x
    assert r.ranges_mm[0] == round((6.0 - 3.1) * 1000)
    assert r.ranges_mm[270] == 1000 and r.ranges_mm[180] == 3100
    assert r.invalid_samples == 0


def test_noise_statistics_match_the_reference_model() -> None:
    src = CircleSource(seed=5)
    gyro = np.array([src.odometry().gyro_z_lsb for _ in range(4000)]) / GYRO_LSB_PER_DPS
    assert gyro.std() == pytest.approx(0.1, rel=0.1) and abs(gyro.mean()) < 0.01
    rs = [src.lidar_revolution(0.0, 360) for _ in range(40)]
    missing = sum(int((r.ranges_mm == 0).sum()) for r in rs) / (40 * 360)
    assert missing == pytest.approx(0.01, abs=0.004)
    d = np.array([r.ranges_mm[270] for r in rs if r.ranges_mm[270]], dtype=float)
    assert d.std() == pytest.approx(10.0, rel=0.35)  # 1 % of 1 m


def test_same_seed_same_readings() -> None:
    a, b = CircleSource(seed=9), CircleSource(seed=9)
    for src in (a, b):
        drive(src, 15, 32, 1.0)
    assert a.odometry() == b.odometry()
    assert np.array_equal(
        a.lidar_revolution(1.0, 360).ranges_mm, b.lidar_revolution(1.0, 360).ranges_mm
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "fly"}, "mode must be 'circle' or 'stand'"),
        ({"radius_m": 5.0}, "does not fit"),
        ({"room_m": (0.5, 4.0)}, "larger than 1 x 1 m"),
    ],
)
def test_bad_parameters(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CircleSource(**kwargs)


def test_step_back_in_time_is_an_error() -> None:
    src = CircleSource()
    src.step(1.0)
    with pytest.raises(ValueError, match="back in time"):
        src.step(0.5)
