"""OdometryFusion: bias at standstill, yaw from gyro, distance from pulses, kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam.config import build
from carslam.odometry import OdometryConfig, OdometryFusion
from carslam.sensor.can_source import OdometrySample

M_PER_PULSE = 0.0204


class Car:
    """Synthesises OdometrySamples of a car with speed v and yaw rate w (+ gyro bias)."""

    def __init__(self, bias_dps: float = 0.0, seed: int = 0, noise_dps: float = 0.0) -> None:
        self.t = 0.0
        self.path_m = 0.0
        self.pulses = 0
        self.bias = math.radians(bias_dps)
        self.noise = math.radians(noise_dps)
        self.rng = np.random.default_rng(seed)
        self.first = True

    def step(self, v: float, w: float, dt: float = 0.01, reverse: bool = False, **kw: float):
        self.t += dt
        self.path_m += abs(v) * dt
        new = int(self.path_m / M_PER_PULSE)
        d = new - self.pulses
        self.pulses = new
        gyro = w + self.bias + (self.rng.normal(0, self.noise) if self.noise else 0.0)
        s = OdometrySample(
            t_s=self.t,
            stm_s=self.t,
            dt_s=0.0 if self.first else dt,
            gyro_z_rad_s=gyro,
            wheel_speed_m_s=kw.get("speed", math.floor(abs(v) * 100) / 100),
            pulses_left_delta=int(kw.get("dl", d)),
            pulses_right_delta=int(kw.get("dr", d)),
            reverse=reverse,
            epoch=int(kw.get("epoch", 0)),
        )
        self.first = False
        return s


def _fusion(**over: object) -> OdometryFusion:
    return OdometryFusion(build(OdometryConfig, dict(over)))


def test_bias_learnt_at_standstill_then_no_drift() -> None:
    fus = _fusion(standstill_s=0.5, bias_time_constant_s=0.5)
    car = Car(bias_dps=2.0, noise_dps=0.1, seed=3)
    for _ in range(300):  # 3 s standing
        fus.update(car.step(0.0, 0.0))
    assert fus.standstill and fus.bias_learnt
    assert math.degrees(fus.bias_rad_s) == pytest.approx(2.0, abs=0.05)
    assert fus.latest is not None and fus.latest.yaw_rad == 0.0  # zero rate at standstill
    for _ in range(500):  # 5 s straight at 0.5 m/s
        pose = fus.update(car.step(0.5, 0.0))
    assert abs(math.degrees(pose.yaw_rad)) < 0.3  # 2 deg/s bias would give 10 deg
    assert pose.x_m == pytest.approx(2.5, abs=2 * M_PER_PULSE)
    assert abs(pose.y_m) < 0.03


def test_unlearnt_bias_drifts_as_expected() -> None:
    fus = _fusion(zero_rate_at_standstill=False)
    car = Car(bias_dps=1.0)
    for _ in range(200):
        pose = fus.update(car.step(0.5, 0.0))
    assert math.degrees(pose.yaw_rad) == pytest.approx(1.99, abs=0.02)


def test_circle_matches_the_arc() -> None:
    fus = _fusion()
    car = Car()
    v, w = 0.5, 0.5  # radius 1 m
    n = round(math.pi / w / 0.01)  # half a circle
    for _ in range(n + 1):
        pose = fus.update(car.step(v, w))
    # half circle from (0,0) heading +x, turning left: ends at (0, 2) heading -x
    assert pose.x_m == pytest.approx(0.0, abs=0.03)
    assert pose.y_m == pytest.approx(2.0, abs=0.03)
    assert abs(abs(pose.yaw_rad) - math.pi) < 0.01


def test_reverse_bit_gives_negative_distance() -> None:
    fus = _fusion()
    car = Car()
    for _ in range(101):
        pose = fus.update(car.step(0.4, 0.0, reverse=True))
    assert pose.x_m == pytest.approx(-0.4, abs=M_PER_PULSE)
    assert fus.distance_m < 0 and pose.v_m_s <= 0


def test_implausible_pulses_fall_back_to_wheel_speed() -> None:
    fus = _fusion()
    car = Car()
    fus.update(car.step(1.0, 0.0))
    fus.update(car.step(1.0, 0.0, dl=200, dr=200, speed=1.0))  # a counter glitch
    assert fus.counters.pulse_fallbacks == 1
    assert fus.distance_m < 0.05  # not 200 pulses = 4 m
    fus.update(car.step(1.0, 0.0, dl=200, speed=1.0))  # one wheel bad: the other one counts
    assert fus.counters.pulse_fallbacks == 2


def test_crosscheck_counts_wrong_firmware_speed_constant() -> None:
    fus = _fusion(crosscheck_window_s=1.0)
    car = Car()
    for _ in range(400):
        fus.update(car.step(1.0, 0.0, speed=0.43))  # the thesis car's wrong constant
    assert fus.counters.crosscheck_windows >= 3
    assert fus.counters.crosscheck_mismatches == fus.counters.crosscheck_windows
    fus2 = _fusion()
    car2 = Car()
    for _ in range(400):
        fus2.update(car2.step(1.0, 0.0))
    assert fus2.counters.crosscheck_mismatches == 0


def test_gaps_integrate_and_long_gaps_do_not() -> None:
    fus = _fusion(max_gap_s=0.5)
    car = Car()
    fus.update(car.step(0.0, 0.0))
    fus.update(car.step(0.2, 1.0, dt=0.05))  # 4 frames lost
    assert fus.counters.gaps == 1
    assert fus.latest is not None and fus.latest.yaw_rad == pytest.approx(0.05)
    fus.update(car.step(0.2, 1.0, dt=1.0))
    assert fus.counters.long_gaps == 1
    assert fus.latest.yaw_rad == pytest.approx(0.05)


def test_new_epoch_is_not_integrated_across() -> None:
    fus = _fusion()
    car = Car()
    for _ in range(10):
        fus.update(car.step(0.5, 0.5))
    before = fus.latest
    pose = fus.update(car.step(0.5, 0.5, epoch=1))
    assert before is not None and pose.yaw_rad == before.yaw_rad
    assert fus.counters.epochs == 2


def test_pose_at_interpolates_and_extrapolates() -> None:
    fus = _fusion(max_extrapolation_s=0.1)
    car = Car()
    for _ in range(101):
        fus.update(car.step(1.0, 0.0))
    p = fus.pose_at(0.505)
    assert p.t_s == 0.505 and p.x_m == pytest.approx(0.495, abs=M_PER_PULSE)
    last = fus.latest
    assert last is not None
    far = fus.pose_at(last.t_s + 5.0)  # capped at 0.1 s
    assert far.x_m - last.x_m == pytest.approx(0.1 * last.v_m_s, abs=1e-9)
    early = fus.pose_at(-1.0)
    assert early.x_m == 0.0


def test_out_of_order_sample_ignored() -> None:
    fus = _fusion()
    car = Car()
    for _ in range(5):
        fus.update(car.step(0.5, 0.0))
    old = OdometrySample(0.001, 0.001, 0.01, 0.0, 0.0, 0, 0, False)
    before = fus.latest
    assert fus.update(old) is before
    assert fus.counters.out_of_order == 1


def test_rotation_by_hand_is_not_standstill() -> None:
    fus = _fusion(standstill_s=0.2)
    car = Car()
    for _ in range(100):
        fus.update(car.step(0.0, 0.0))
    assert fus.bias_learnt
    for _ in range(50):
        pose = fus.update(car.step(0.0, math.radians(30.0)))
    assert math.degrees(pose.yaw_rad) == pytest.approx(15.0, abs=0.7)
    assert math.degrees(fus.bias_rad_s) == pytest.approx(0.0, abs=1e-9)
