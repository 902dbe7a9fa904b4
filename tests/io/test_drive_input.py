"""Recorded drive folders as SLAM input (decoded through the daemon's pipeline)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from carslam.errors import InputError
from carslam.evaluate.relations import relative_poses
from carslam.evaluate.truth import interpolate_poses
from carslam.io.inputs import open_input

pytest.importorskip("firmware_protocol.receiver")
runner = pytest.importorskip("carslam.sim.runner")


@pytest.fixture(scope="module")
def drive_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from carslam.sim.drives import load_drive
    from carslam.sim.model import resolve_model
    from carslam.sim.world import load_world

    model = resolve_model(profile="noisy")
    out = tmp_path_factory.mktemp("drive") / "small"
    runner.run_offline(
        load_world("small"),
        model,
        load_drive("small", model.car),
        seed=4,
        duration_s=3.0,
        out_dir=out,
        progress=False,
    )
    return out


def test_drive_scans_and_odometry(drive_dir: Path) -> None:
    src = open_input(drive_dir)
    assert src.kind == "drive"
    pairs = list(src)
    n = src.count()
    assert n == len(pairs) > 12  # 5.5 Hz for 3 s
    t = np.array([s.t_s for s, _ in pairs])
    assert np.all(np.diff(t) > 0.15) and np.all(np.diff(t) < 0.25)
    assert [s.source_index for s, _ in pairs] == list(range(len(pairs)))
    meta = json.loads((drive_dir / "meta.json").read_text())
    assert pairs[0][0].mount == pytest.approx(tuple(meta["lidar_mount"]))
    assert pairs[0][0].n_bins == 360
    # the odometry's motion between the first and last scan matches the truth's
    truth = np.loadtxt(drive_dir / "truth.csv", delimiter=",", skiprows=1)
    ref, inside = interpolate_poses(truth[:, 0], truth[:, 1:], t[[0, -1]])
    assert inside.all()
    odo = np.array([[o.x_m, o.y_m, o.yaw_rad] for _, o in (pairs[0], pairs[-1])])
    d_true = relative_poses(ref[:1], ref[1:])[0]
    d_odo = relative_poses(odo[:1], odo[1:])[0]
    assert np.hypot(*(d_true[:2] - d_odo[:2])) < 0.1
    assert abs(d_true[2] - d_odo[2]) < 0.05
    stats = src.stats()
    assert stats["format"] == "drive"
    rx = stats["can"]
    assert rx["scans_complete"] + rx["scans_partial"] == len(pairs)
    assert stats["scans"] == len(pairs)
    assert stats["gateway"]["scans_released"] == len(pairs)
    assert stats["gateway"]["scans_forced"] == 0
    assert stats["log_errors"] == 0


def test_malformed_log_line_is_counted(drive_dir: Path, tmp_path: Path) -> None:
    d = tmp_path / "bad"
    shutil.copytree(drive_dir, d)
    log = d / "can.log"
    lines = log.read_text().splitlines(keepends=True)
    lines.insert(100, "(12.5) can0 this-is-not-a-frame\n")
    log.write_text("".join(lines))
    src = open_input(d)
    good = sum(1 for _ in open_input(drive_dir))
    assert sum(1 for _ in src) == good
    assert src.stats()["log_errors"] == 1
    assert "can.log:101" in src.stats()["log_problems"][0]


def test_bad_meta_mount_and_missing_log(drive_dir: Path, tmp_path: Path) -> None:
    d = tmp_path / "meta"
    shutil.copytree(drive_dir, d)
    meta = json.loads((d / "meta.json").read_text())
    meta["lidar_mount"] = [0.1, "x", 0.0]
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="lidar_mount"):
        open_input(d)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match=r"can\.log"):
        open_input(empty)


def test_map_and_eval_a_drive(drive_dir: Path, tmp_path: Path) -> None:
    """The whole offline path on a drive, with a filter that trusts odometry."""
    from carslam.commands.eval import run_eval
    from carslam.mapping.offline import run_map

    class OdometryOnly:
        def __init__(self) -> None:
            self.best: list[tuple[int, Any]] = []
            self.o0: Any = None

        def process(self, scan: Any, odom: Any) -> Any:
            o = odom.as_array()
            self.o0 = o if self.o0 is None else self.o0
            pose = relative_poses(self.o0[None], o[None])[0]
            self.best.append((scan.source_index, pose))

            class U:
                processed, n_particles, neff, resampled, cpu_s = True, 1, 1.0, False, 0.0

            u = U()
            u.pose = pose  # type: ignore[attr-defined]
            return u

        def best_trajectory(self) -> list[tuple[int, Any]]:
            return self.best

        def best_map(self) -> Any:
            class G:
                origin_xy_m = (0.0, 0.0)
                resolution_m = 0.05

                def to_occupancy_int8(self) -> Any:
                    return np.zeros((20, 20), dtype=np.int8)

            return G()

        def stats(self) -> dict[str, Any]:
            return {}

    out = tmp_path / "run"
    run = run_map(open_input(drive_dir), out, None, filter_factory=lambda c, s: OdometryOnly())
    assert run.stats["input_kind"] == "drive"
    result, _ = run_eval(out, truth=drive_dir / "truth.csv")
    auto, _ = run_eval(out, truth="auto")  # the drive's own truth.csv, found via stats.json
    assert auto["truth_file"] == str(drive_dir / "truth.csv")
    assert auto["avg_position_error_m"] == result["avg_position_error_m"]
    assert result["matched_poses"] == run.stats["scans"]
    # 3 s of the noisy profile's odometry: a few centimetres
    assert result["avg_position_error_m"] < 0.05
    assert result["ate_rmse_m"] < 0.05
