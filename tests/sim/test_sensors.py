"""Sensor statistics against the reference model over many samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam.sim.model import CarModel, CarParams
from carslam.sim.source import SimSource
from carslam.sim.world import World, box_walls

from .helpers import PERIOD_S, box_world, run_source


def box_ranges(
    origin: tuple[float, float], yaw: float, width: float, height: float, n: int = 360
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic range and incidence (deg) of every bin in an axis-aligned box."""
    a = yaw + 2 * np.pi * np.arange(n) / n
    c, s = np.cos(a), np.sin(a)
    ox, oy = origin
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 1e-12, (width - ox) / c, np.where(c < -1e-12, -ox / c, np.inf))
        ty = np.where(s > 1e-12, (height - oy) / s, np.where(s < -1e-12, -oy / s, np.inf))
    r = np.minimum(tx, ty)
    inc = np.where(tx < ty, np.degrees(np.arccos(np.abs(c))), np.degrees(np.arccos(np.abs(s))))
    return r, inc


def test_gyro_noise_sigma_and_no_bias_at_standstill() -> None:
    sig, _ = run_source(box_world(), "noisy", duration_s=30.0, lidar=False)
    g = np.array(sig.gyro, dtype=float)
    assert g.size == 3001
    assert g.std() == pytest.approx(0.1 * 131, rel=0.05)
    assert abs(g.mean()) < 4 * 13.1 / math.sqrt(g.size)
    assert np.all(g == np.round(g))  # integers (int16 LSB)


def test_gyro_is_the_rounded_true_rate_and_saturates() -> None:
    world = box_world(40.0, 40.0, (20.0, 20.0, 0.0))
    sig, src = run_source(
        world, "ideal", commands=lambda t: (15, 60, True), duration_s=3.0, lidar=False
    )
    # one more sample, compared with the state's yaw rate
    lsb = src.odometry().gyro_z_lsb
    assert lsb == round(math.degrees(src.vehicle.yaw_rate_rad_s) * 131)
    assert max(sig.gyro) > 0
    fast, _ = run_source(
        world, "ideal", commands=lambda t: (100, 100, True), duration_s=3.0, lidar=False
    )
    # 2.45 m/s * tan(45 deg) / 0.26 m = 540 deg/s > 250 deg/s full scale
    assert max(fast.gyro) == 250 * 131
    assert max(fast.gyro) <= 32767


def test_wheel_speed_is_truncated_absolute_speed() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.0))
    sig, _ = run_source(
        world, "ideal", commands=lambda t: (15, 0, True), duration_s=5.0, lidar=False
    )
    expected = np.floor(100.0 * np.abs(np.array(sig.v)))
    np.testing.assert_array_equal(np.array(sig.wheel), expected)
    rev, _ = run_source(
        world, "ideal", commands=lambda t: (-15, 0, True), duration_s=3.0, lidar=False
    )
    assert max(rev.wheel) >= 35 and min(rev.wheel) >= 0  # no sign


def _expected_truncated(mu: float, sigma: float) -> float:
    """E[trunc(|X|)] for X ~ N(mu, sigma), by summing over the integer cells."""
    k = np.arange(0, int(mu + 10 * sigma) + 2)
    cdf = np.vectorize(lambda x: 0.5 * (1 + math.erf((x - mu) / (sigma * math.sqrt(2)))))
    # P(k <= |X| < k + 1) = P(k <= X < k+1) + P(-k-1 < X <= -k)
    p = cdf(k + 1) - cdf(k) + cdf(-k) - cdf(-k - 1)
    return float(np.sum(k * p))


def test_wheel_speed_noise_statistics() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.0))
    sig, _ = run_source(
        world, "noisy", commands=lambda t: (15, 0, True), duration_s=40.0, lidar=False
    )
    v = np.array(sig.v)
    steady = np.abs(v - 0.36) < 1e-9  # after ~7 s
    w = np.array(sig.wheel)[steady]
    assert w.size > 2500
    assert w.mean() == pytest.approx(_expected_truncated(36.0, 1.0), abs=0.08)
    assert w.std() == pytest.approx(1.04, rel=0.1)  # N(0,1) plus the truncation's own spread
    standing, _ = run_source(world, "noisy", duration_s=20.0, lidar=False)
    s = np.array(standing.wheel)
    # |N(0, 1)| truncated: 0 with probability 0.683, 1 with 0.271, 2 with 0.043
    assert np.mean(s == 0) == pytest.approx(0.6827, abs=0.04)
    assert np.mean(s == 1) == pytest.approx(0.2718, abs=0.04)


def test_pulses_are_exact_wheel_paths() -> None:
    world = box_world(60.0, 10.0, (2.0, 5.0, 0.0))
    sig, src = run_source(
        world, "noisy", commands=lambda t: (20, 0, True), duration_s=6.0, lidar=False
    )
    dx = np.array(sig.truth)[:, 0] - 2.0
    left, right = np.array(sig.pulses).T
    np.testing.assert_array_equal(left, right)
    np.testing.assert_array_equal(left, np.floor(dx / 0.0204 + 1e-9))
    # on a circle the wheels' ratio is (R - b/2) / (R + b/2)
    big = box_world(40.0, 40.0, (20.0, 20.0, 0.0))
    sig, src = run_source(
        big, "noisy", commands=lambda t: (15, 50, True), duration_s=20.0, lidar=False
    )
    left, right = np.array(sig.pulses[-1], dtype=float)
    radius = 0.26 / math.tan(math.radians(22.5))
    assert left / right == pytest.approx((radius - 0.08) / (radius + 0.08), rel=0.005)
    # a reset restarts the counters, the car keeps going
    src.reset()
    od = src.odometry()
    assert od.pulses_left == 0 and od.pulses_right == 0
    src.step(21.0)
    assert src.odometry().pulses_right > 10


def test_lidar_in_a_box_is_analytic_ideal() -> None:
    sig, _ = run_source(box_world(6.0, 4.0, (1.0, 2.0, 0.3)), "ideal", duration_s=1.0)
    r, _ = box_ranges((1.0 + 0.1 * math.cos(0.3), 2.0 + 0.1 * math.sin(0.3)), 0.3, 6.0, 4.0)
    expected = np.round(r * 1000)
    for scan in sig.scans:
        assert np.max(np.abs(scan.astype(float) - expected)) <= 1
        assert np.mean(scan == expected) > 0.99


def test_lidar_noise_and_miss_rate() -> None:
    sig, _ = run_source(box_world(6.0, 4.0, (1.0, 2.0, 0.0)), "noisy", duration_s=20.0)
    scans = np.array(sig.scans, dtype=float)
    assert scans.shape == (len(sig.scans), 360) and len(sig.scans) >= 100
    r, _ = box_ranges((1.1, 2.0), 0.0, 6.0, 4.0)
    missed = scans == 0
    n = missed.size
    assert missed.sum() == pytest.approx(0.01 * n, abs=4 * math.sqrt(0.01 * 0.99 * n))
    rel = (scans / 1000.0 - r) / r
    rel = rel[~missed]
    assert rel.std() == pytest.approx(0.01, rel=0.05)
    assert abs(rel.mean()) < 4 * 0.01 / math.sqrt(rel.size) + 1e-4


def test_lidar_range_limits_read_zero() -> None:
    # beyond 12 m: the long axis of a 30 m hall
    sig, _ = run_source(box_world(30.0, 4.0, (2.0, 2.0, 0.0)), "ideal", duration_s=0.5)
    scan = sig.scans[0]
    r, _ = box_ranges((2.1, 2.0), 0.0, 30.0, 4.0)
    np.testing.assert_array_equal(scan[r > 12.0005], 0)
    assert np.all(scan[r < 11.99] > 0)
    # closer than 0.15 m: a thin post right in front of a car with a small body
    walls = np.array(box_walls(0.0, 0.0, 4.0, 4.0) + box_walls(2.2, 1.99, 2.21, 2.01))
    world = World("post", (4.0, 4.0), walls, (2.0, 2.0, 0.0))
    car = {"body_front_m": 0.05, "body_rear_m": 0.05, "body_half_width_m": 0.02}
    src = SimSource(world, CarModel.from_profile("ideal", **car), seed=1)
    reading = src.lidar_revolution(0.0, 360)
    assert reading.ranges_mm[0] == 0  # the post is 0.10 m from the lidar
    assert reading.ranges_mm[180] == 2100


def test_lidar_scan_rate_and_timing_in_the_runner_helper() -> None:
    sig, _ = run_source(box_world(), "ideal", duration_s=2.0)
    assert np.allclose(np.diff(sig.scan_t_s), PERIOD_S)
    assert CarParams().lidar_rate_hz == 5.5


def test_status_battery_drains_and_flags_low_voltage() -> None:
    from firmware_protocol.frames import FaultFlag

    model = CarModel.from_profile("noisy", battery_mv=6700.0, battery_drain_mv_per_s=10.0)
    src = SimSource(box_world(), model)
    st = src.status()
    assert st.battery_mv == 6700 and st.fault_flags == 0 and st.imu_temp_degc == 32
    src.step(20.0)
    st = src.status()
    assert st.battery_mv == 6500 and st.fault_flags == FaultFlag.LOW_VOLTAGE
    src.step(200.0)
    assert src.status().battery_mv == 6000  # empty: it stops there


def test_scan_points_lie_on_the_walls() -> None:
    from carslam.sim.plot import scan_points_world
    from carslam.sim.world import load_world

    world = load_world("office")
    src = SimSource(world, CarModel.from_profile("ideal"))
    src.lidar.period_s = PERIOD_S
    src.apply_command(15, 30, True)
    for k in range(1, 400):
        src.step(k * 0.005)
    reading = src.lidar_revolution(2.0, 360)
    for k in range(1, 40):
        src.step(2.0 + k * 0.005)
    snap = src.last_scan()
    assert snap is not None and np.array_equal(snap.ranges_mm, reading.ranges_mm)
    pts = scan_points_world(snap, CarParams().lidar_mount)
    assert len(pts) > 300
    d = [world.distance_to_walls(x, y) for x, y in pts]
    assert max(d) < 0.002  # mm rounding
