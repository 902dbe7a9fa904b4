"""CanSource: ODOMETRY / STATUS / scans -> host-time samples; pulse unwrapping; restarts."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from carslam.config import build
from carslam.errors import ConfigError
from carslam.sensor.can_source import CanSource
from carslam.sensor.config import CanConfig
from carslam.sensor.types import BinStatus


def _odo(src: CanSource, i: int, pl: int, pr: int, host0: float = 100.0, **kw: object):
    args = dict(
        tick_ms=(i * 10) % 2048,
        gyro_z_lsb=131,
        wheel_speed_cm_s=50,
        pulses_left=pl % 256,
        pulses_right=pr % 256,
        reverse=False,
        host_rx_s=host0 + i * 0.01 + 0.0005,
    )
    args.update(kw)
    return src.odometry(**args)  # type: ignore[arg-type]


def test_units_and_pulse_unwrap_across_256() -> None:
    src = CanSource(build(CanConfig, {}))
    samples = [_odo(src, i, 250 + i, 250 + 2 * i) for i in range(20)]
    assert all(s is not None for s in samples)
    first = samples[0]
    assert first is not None
    assert first.pulses_left_delta == 0 and first.dt_s == 0.0
    assert first.gyro_z_rad_s == pytest.approx(math.radians(1.0))
    assert first.wheel_speed_m_s == pytest.approx(0.5)
    rest = [s for s in samples[1:] if s is not None]
    assert [s.pulses_left_delta for s in rest] == [1] * 19  # through the wrap at 256
    assert [s.pulses_right_delta for s in rest] == [2] * 19
    assert all(s.dt_s == pytest.approx(0.01) for s in rest)
    ts = [s.t_s for s in rest]
    assert all(b > a for a, b in itertools.pairwise(ts))


def test_out_of_order_odometry_dropped_and_counted() -> None:
    src = CanSource(build(CanConfig, {}))
    _odo(src, 0, 0, 0)
    _odo(src, 2, 0, 0)
    assert _odo(src, 1, 0, 0, host_rx_s=100.0205) is None
    assert src.counters.odometry_out_of_order == 1


def test_boot_status_resets_pulses_and_clock() -> None:
    src = CanSource(build(CanConfig, {}))
    st = dict(fault_flags=0, battery_mv=7400, imu_temp_degc=30, protocol_version=1)
    assert src.status(state=0, host_rx_s=99.9, **st)  # first BOOT seen: a start
    assert not src.status(state=1, host_rx_s=100.0, **st)
    for i in range(50):
        _odo(src, i, 100 + i, 100 + i)
    assert src.stm32.state_name == "IDLE"
    # the STM32 restarts: BOOT, tick and pulse counters from 0
    assert src.status(
        state=0,
        host_rx_s=100.6,
        fault_flags=64,
        battery_mv=7400,
        imu_temp_degc=30,
        protocol_version=1,
    )
    assert src.stm32.resets == 2 and src.stm32.fault_names == ("watchdog_reset",)
    s = src.odometry(
        tick_ms=3,
        gyro_z_lsb=0,
        wheel_speed_cm_s=0,
        pulses_left=0,
        pulses_right=0,
        reverse=False,
        host_rx_s=100.603,
    )
    assert s is not None
    assert s.pulses_left_delta == 0 and s.dt_s == 0.0  # no bogus 156-pulse jump
    assert s.t_s == pytest.approx(100.603)
    s2 = src.odometry(
        tick_ms=13,
        gyro_z_lsb=0,
        wheel_speed_cm_s=0,
        pulses_left=1,
        pulses_right=1,
        reverse=False,
        host_rx_s=100.613,
    )
    assert s2 is not None and s2.pulses_left_delta == 1 and s2.epoch == s.epoch


def test_scan_statuses_mount_and_time() -> None:
    cfg = build(CanConfig, {"lidar_mount_x_m": 0.1, "range_min_m": 0.15, "range_max_m": 10.0})
    src = CanSource(cfg)
    for i in range(10):
        _odo(src, i, 0, 0)
    ranges = np.full(360, 2000, dtype=np.uint16)
    ranges[5] = 0  # no return
    ranges[6] = 100  # shorter than range_min: unusable
    ranges[7] = 11000  # beyond range_max: no return
    missing = np.zeros(360, dtype=bool)
    missing[30:33] = True
    scan = src.scan(
        scan_id=7,
        tick_ms=50,
        period_s=0.18182,
        ranges_mm=ranges,
        missing=missing,
        complete=False,
        host_rx_s=100.25,
    )
    assert scan.t_s == pytest.approx(100.0505, abs=1e-6)  # tick 50 -> header time
    assert scan.status[5] == BinStatus.NO_RETURN and scan.ranges_m[5] == 0.0
    assert scan.status[6] == BinStatus.MISSING
    assert scan.status[7] == BinStatus.NO_RETURN
    assert list(scan.status[30:33]) == [BinStatus.MISSING] * 3
    assert scan.ranges_m[0] == pytest.approx(2.0) and scan.status[0] == BinStatus.HIT
    assert scan.mount == (0.1, 0.0, 0.0)
    assert scan.angle_increment_rad == pytest.approx(2 * math.pi / 360)
    assert scan.bin_dt_s == 0.0 and scan.scan_id == 7 and scan.source_index == 0
    assert scan.meta["complete"] == 0.0 and scan.meta["missing_bins"] == 3.0
    assert src.counters.bins_missing == 3 and src.counters.bins_out_of_range == 2


def test_config_refuses_bad_values_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"can\.min_scan_fraction"):
        build(CanConfig, {"min_scan_fraction": 1.5}, "can")
    with pytest.raises(ConfigError, match=r"unknown key can\.chanel"):
        build(CanConfig, {"chanel": "can0"}, "can")
    with pytest.raises(ConfigError, match="range_max_m"):
        build(CanConfig, {"range_min_m": 3.0, "range_max_m": 2.0}, "can")
    with pytest.raises(ConfigError, match=r"can\.interface"):
        build(CanConfig, {"interface": "carrier-pigeon"}, "can")
