"""The workflow on drives in which an effect is hidden (slow: each simulates a 100 s drive).

Each non-lidar catalogue effect is drawn at random in the range a real car shows, on a random
world (tours of 90-150 s) and seed; the workflow is not told which.  It must name that effect
and no other, recover its parameter within 10 % and shrink the gap by at least 80 %.
"""

from __future__ import annotations

import json
import shutil
import zlib
from pathlib import Path

import numpy as np
import pytest

from carslam.calibrate.workflow import calibrate, write_outputs
from carslam.cli import main
from carslam.sim.effects import EFFECTS
from carslam.sim.model import load_model
from tests.calibrate.helpers import WORLDS, check_found, draw_effect, nonlinear_gyro, simulate

pytestmark = pytest.mark.slow

MY_EFFECTS = (
    "gyro_bias", "gyro_scale", "gyro_bias_drift", "encoder_scale", "wheel_slip",
    "velocity_lag", "steering_offset", "steering_lag",
)  # fmt: skip
REPORT_KEYS = {
    "verdict", "effects", "unexplained", "gap_before", "gap_after", "signals", "reference",
    "datasets", "wall_s",
}  # fmt: skip


@pytest.mark.parametrize("name", MY_EFFECTS)
def test_hidden_effect_is_named(name: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    params = draw_effect(name, rng)
    world = WORLDS[int(rng.integers(len(WORLDS)))]
    drive = simulate(tmp_path / "drive", world, {name: params}, seed=int(rng.integers(1000)))
    res = calibrate([drive], progress=False)
    check_found(res.report, {name: params})


def test_thesis_car_cli(tmp_path: Path) -> None:
    """encoder_scale 0.43 through the command line; the outputs and their keys."""
    drive = simulate(tmp_path / "thesis", "small", {"encoder_scale": {"scale": 0.43}}, seed=5)
    out = tmp_path / "out"
    assert main(["calibrate", str(drive), "--out", str(out), "--no-progress"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report) == REPORT_KEYS
    check_found(report, {"encoder_scale": {"scale": 0.43}})
    e = report["effects"][0]
    assert set(e) == {"name", "parameters", "uncertainty", "gap_before", "gap_after", "evidence"}
    assert report["reference"]["source"] == "world"
    for f in ("report.md", "model.toml", "residuals.png", "gaps.png", "trajectory.png"):
        assert (out / f).is_file(), f
    model = load_model(out / "model.toml")
    assert [x.name for x in model.effects] == ["encoder_scale"]
    # the fitted model drives the simulator
    sim_out = tmp_path / "resim"
    rc = main(["sim", "--world", "small", "--model", str(out / "model.toml"), "--offline",
               "--record", str(sim_out), "--duration", "2", "--no-progress"])  # fmt: skip
    assert rc == 0 and (sim_out / "can.log").is_file()
    # truth.csv unreadable: the same result
    (drive / "truth.csv").unlink()
    (drive / "truth.csv").mkdir()
    res = calibrate([drive], progress=False)
    assert res.report["effects"] == report["effects"]
    assert res.report["signals"] == report["signals"]


def test_negative_controls(negative_drive: Path, tmp_path: Path) -> None:
    for drive in (negative_drive, simulate(tmp_path / "neg_large", "large", seed=31)):
        res = calibrate([drive], progress=False)
        assert res.report["verdict"] == "no_significant_discrepancy", (
            res.report["effects"],
            res.report["unexplained"],
            res.report["signals"],
        )
        assert res.report["effects"] == [] and res.report["unexplained"] == []


def test_two_effects_are_both_named(tmp_path: Path) -> None:
    effects = {"gyro_bias": {"bias_dps": -1.3}, "steering_offset": {"offset_deg": 2.5}}
    drive = simulate(tmp_path / "two", "small", effects, seed=41)
    check_found(calibrate([drive], progress=False).report, effects)


def test_effect_outside_the_catalogue_points_at_the_gyro(
    negative_drive: Path, tmp_path: Path
) -> None:
    drive = nonlinear_gyro(negative_drive, tmp_path / "nonlinear")
    r = calibrate([drive], progress=False).report
    assert r["verdict"] == "unexplained_discrepancy"
    assert not any(e["name"].startswith("gyro") for e in r["effects"]), r["effects"]
    signals = [u["signal"] for u in r["unexplained"]]
    # the gyro, and what is computed from it (the lidar's scan timing against the odometry)
    assert "gyro" in signals and set(signals) <= {"gyro", "scan_timing"}, r["unexplained"]
    gyro = next(u for u in r["unexplained"] if u["signal"] == "gyro")
    assert "yaw_rate" in gyro["condition"], gyro


def test_damaged_log_still_calibrates(tmp_path: Path) -> None:
    drive = simulate(tmp_path / "dmg", "small", {"gyro_bias": {"bias_dps": 0.8}}, seed=51,
                     faults="drop=0.02,crc=0.01,reset@40.0")  # fmt: skip
    r = calibrate([drive], progress=False).report
    check_found(r, {"gyro_bias": {"bias_dps": 0.8}})
    dmg = r["datasets"][0]["damage"]
    assert dmg["lost_frames"] > 0 and dmg["crc_errors"] > 0 and dmg["stm32_resets"] >= 1, dmg


#: what a SLAM reference cannot check: it is in the map's own frame and carries the lidar's
#: errors (docs/calibrate.md)
LIDAR_EFFECTS = {
    "lidar_yaw_offset", "lidar_range_bias", "lidar_latency", "motion_skew",
    "lidar_incidence_dropout", "lidar_range_dropout",
}  # fmt: skip


def test_without_world_the_reference_is_slam(short_drive: Path, tmp_path: Path) -> None:
    drive = tmp_path / "noworld"
    shutil.copytree(short_drive, drive)
    (drive / "world.json").unlink()
    (drive / "truth.csv").write_text("not a truth file\n")  # never read, not even by SLAM
    res = calibrate([drive], progress=False)
    assert res.report["verdict"] == "no_significant_discrepancy", res.report["signals"]
    ref = res.report["reference"]
    assert ref["source"] == "slam"
    # every lidar effect of the catalogue, and nothing else, is listed as not checked
    assert set(ref["not_checked"]) == LIDAR_EFFECTS
    assert {n for n in EFFECTS if n.startswith("lidar_") or n == "motion_skew"} == LIDAR_EFFECTS
    write_outputs(res, tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    assert "SLAM" in md and all(n in md for n in LIDAR_EFFECTS)


def test_without_world_odometry_effects_are_still_named(tmp_path: Path) -> None:
    """A SLAM reference still names the odometry effects (here two at once, 40 s of the small
    tour: the mechanics, not the sensitivity, which is coarser than with a world)."""
    effects = {"gyro_bias": {"bias_dps": 1.5}, "encoder_scale": {"scale": 0.43}}
    drive = simulate(tmp_path / "nw", "small", effects, seed=72, duration_s=40.0)
    (drive / "world.json").unlink()
    r = calibrate([drive], progress=False).report
    assert r["reference"]["source"] == "slam"
    assert set(r["reference"]["not_checked"]) == LIDAR_EFFECTS
    check_found(r, effects)


def test_several_drives_are_fitted_jointly(tmp_path: Path) -> None:
    effects = {"gyro_scale": {"scale": 1.025}}
    drives = [
        simulate(tmp_path / f"d{k}", "small", effects, seed=61 + k, duration_s=40.0)
        for k in range(2)
    ]
    res = calibrate(drives, progress=False)
    check_found(res.report, effects)
    assert len(res.report["datasets"]) == 2
    assert len(res.report["reference"]["drives"]) == 2
