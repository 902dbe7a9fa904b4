"""Gateway: the daemon's receive path, offline on fake-STM32 drives, with faults."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import itertools

from emulate import T0, drive

from carslam.config import build
from carslam.odometry.config import OdometryConfig
from carslam.odometry.gateway import decode_pairs
from carslam.sensor.config import CanConfig
from carslam.sensor.types import BinStatus

CAN = build(CanConfig, {"interface": "virtual"})
ODO = build(OdometryConfig, {})


def test_clean_drive_gives_every_scan_with_odometry() -> None:
    msgs, emu, _, src = drive(6.0, jitter_s=0.0005)
    pairs, gw = decode_pairs(msgs, CAN, ODO)
    st = gw.receiver.stats
    n_rev = emu.frames_sent["LIDAR_SCAN_HEADER"]
    assert st.scans_complete == len(pairs) and len(pairs) >= n_rev - 1
    assert st.crc_errors == st.lost_frames == st.duplicates == 0
    assert gw.counters.scans_forced == 0
    # each scan's odometry pose is the fused pose at its time: time-ordered, increasing
    ts = [s.t_s for s, _ in pairs]
    assert all(b > a for a, b in itertools.pairwise(ts))
    assert all(abs(o.t_s - s.t_s) < 1e-9 for s, o in pairs)
    # the car drove a circle of radius 1 m: the fused path is close to the truth
    _last_scan, last_odom = pairs[-1]
    assert gw.fusion.distance_m == pytest.approx(src.speed_m_s * 5.5, rel=0.25)
    radius = math.hypot(last_odom.x_m, last_odom.y_m - 1.0)
    assert radius == pytest.approx(1.0, abs=0.15)
    # scan times on the host clock = header tick mapped (receive latency <= 1 ms min)
    assert pairs[0][0].t_s - T0 == pytest.approx(0.0, abs=0.01)
    assert all(s.status.dtype == np.uint8 and s.n_bins == 360 for s, _ in pairs)


@pytest.mark.parametrize(
    "spec",
    [
        "drop=0.3",
        "crc=0.05,dup=0.05,dlc=0.03",
        "reorder=0.1,unknown=0.02",
        "drop=0.1,crc=0.05,dup=0.05,dlc=0.02,reorder=0.05,unknown=0.01",
    ],
)
def test_injected_faults_equal_reported_counts(spec: str) -> None:
    msgs, _, inj, _ = drive(8.0, faults=spec, seed=7)
    assert inj is not None
    pairs, gw = decode_pairs(msgs, CAN, ODO)
    rep = inj.report()
    exp = rep["expected"]
    got = gw.receiver.stats.as_dict()
    for key in ("crc_errors", "dlc_errors", "duplicates", "unknown_ids", "stm32_resets"):
        assert got[key] == exp[key], (key, got[key], exp[key])
    if rep["ambiguous_gaps"] == 0:
        assert got["counter_values_missing"] == exp["counter_values_missing"]
        assert got["lost_frames"] == exp["lost_frames"]
    # every delivered scan has its missing bins marked MISSING, never NO_RETURN
    for scan, _ in pairs:
        n_missing = int(scan.meta["missing_bins"])
        assert np.count_nonzero(scan.status == BinStatus.MISSING) >= n_missing
    sc = gw.receiver.stats
    assert sc.scans_complete + sc.scans_partial == len(pairs)
    # the fused odometry survives the losses: still ~ the right distance
    assert gw.fusion.counters.pulse_fallbacks <= 2


def test_stm32_reset_mid_drive_is_resynchronised() -> None:
    msgs, _emu, _, src = drive(6.0, reset_at_s=3.0)
    pairs, gw = decode_pairs(msgs, CAN, ODO)
    st = gw.receiver.stats
    assert st.stm32_resets == 1 and st.lost_frames == 0
    assert gw.source.stm32.resets == 1 and gw.source.stm32.state_name == "DRIVING"
    # no bogus jump: distance keeps matching speed x time (pulses restart at 0)
    assert gw.fusion.distance_m == pytest.approx(src.speed_m_s * 5.6, rel=0.1)
    ts = [s.t_s for s, _ in pairs]
    assert all(b > a for a, b in itertools.pairwise(ts))
    assert max(np.diff(ts)) < 0.5  # at most the revolution lost at the reset
    assert ts[-1] - T0 == pytest.approx(6.0, abs=0.4)  # host times stay right after it


def test_lidar_silence_and_odometry_stall() -> None:
    msgs, _, _inj, _ = drive(8.0, faults="silence=2.0@3.0/lidar,silence=0.5@6.0/odometry")
    pairs, gw = decode_pairs(msgs, CAN, ODO, odometry_timeout_s=0.3)
    ts = np.array([s.t_s for s, _ in pairs]) - T0
    gap = np.diff(ts).max()
    assert 1.9 < gap < 2.4  # no scans during the lidar stall, then they come back
    assert (ts > 5.2).any()
    # scans during the odometry stall are released by the timeout, counted as forced
    assert gw.counters.scans_forced >= 1
    assert gw.fusion.counters.gaps >= 1


def test_corrupted_segments_drop_their_scans_as_checksum_mismatches() -> None:
    msgs, _, inj, _ = drive(8.0, faults="corrupt=0.005", seed=3)
    assert inj is not None
    pairs, gw = decode_pairs(msgs, CAN, ODO)
    scans = inj.report()["scans"]
    st = gw.receiver.stats
    assert scans["corrupted_intact"] >= 2
    assert st.checksum_mismatches == scans["corrupted_intact"]
    assert st.scans_complete == len(pairs)  # corrupted scans are never delivered
