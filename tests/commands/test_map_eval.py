"""``carslam map`` -> ``carslam eval`` pipeline (stand-in filter; real filter on Intel)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from carslam import cli
from carslam.commands.eval import run_eval
from carslam.errors import InputError
from carslam.evaluate.relations import relative_poses
from carslam.evaluate.truth import compose, invert
from carslam.io.inputs import open_input
from carslam.io.mapfiles import load_map, read_png
from carslam.io.trajectory import read_trajectory_csv
from carslam.mapping import offline
from carslam.mapping.api import fill_trajectory
from carslam.mapping.offline import run_map, slam_config_with
from carslam.sensor.types import LaserScan, OdometryPose

STATS_KEYS = {
    "scans",
    "processed_scans",
    "particles",
    "cpu_s_total",
    "cpu_ms_per_processed_scan",
    "peak_rss_mb",
    "resamplings",
    "consistency",
}


class _Update:
    def __init__(self, processed: bool, pose: tuple[float, float, float]) -> None:
        self.processed = processed
        self.pose = pose
        self.n_particles = 7
        self.neff = 5.0
        self.resampled = processed
        self.cpu_s = 0.002


class _Grid:
    origin_xy_m = (-2.0, -3.0)
    resolution_m = 0.1

    def to_occupancy_int8(self) -> np.ndarray:
        g = np.full((60, 80), -1, dtype=np.int8)
        g[5:55, 5:75] = 0
        g[5, 5:75] = 100
        return g


class StandInFilter:
    """Processes every other scan; its pose is the odometry relative to the first scan,
    plus ``bias_m`` in x on processed scans after the first."""

    def __init__(self, config: Any, seed: int, bias_m: float = 0.0) -> None:
        self.seen: list[int] = []
        self.best: list[tuple[int, np.ndarray]] = []
        self.bias_m = bias_m
        self._o0: np.ndarray | None = None

    def process(self, scan: LaserScan, odom: OdometryPose) -> _Update:
        self.seen.append(scan.source_index)
        o = odom.as_array()
        if self._o0 is None:
            self._o0 = o
        pose = relative_poses(self._o0[None], o[None])[0]
        processed = len(self.seen) % 2 == 1
        if processed:
            if self.best:
                pose = pose + np.array([self.bias_m, 0.0, 0.0])
            self.best.append((scan.source_index, pose))
        return _Update(processed, (float(pose[0]), float(pose[1]), float(pose[2])))

    def best_trajectory(self) -> list[tuple[int, np.ndarray]]:
        return self.best

    def best_map(self) -> _Grid:
        return _Grid()

    def stats(self) -> dict[str, Any]:
        return {"scans_seen": len(self.seen)}


def _truth(n: int) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(n)
    yaw = 0.3 + 0.02 * k
    x = 1.0 + np.cumsum(0.1 * np.cos(yaw)) - 0.1 * math.cos(0.3)
    y = 2.0 + np.cumsum(0.1 * np.sin(yaw)) - 0.1 * math.sin(0.3)
    return 1000.0 + 0.2 * k, np.column_stack([x, y, yaw])


def _write_log(path: Path, t: np.ndarray, poses: np.ndarray, swap: int = 3) -> list[int]:
    """A CARMEN log of the truth path; scans ``swap`` and ``swap+1`` swapped (time goes back)."""
    order = list(range(len(t)))
    order[swap], order[swap + 1] = order[swap + 1], order[swap]
    lines = ["# test log\n", "PARAM robot_frontlaser_offset 0.0 nohost 0\n"]
    ranges = " ".join(["2.00"] * 10 + ["81.83"] * 2)
    for i in order:
        x, y, th = poses[i]
        p = f"{x:.6f} {y:.6f} {th:.6f}"
        lines.append(f"ODOM {p} 0 0 0 {t[i] - 0.05:.6f} nohost 0\n")
        lines.append(f"FLASER 12 {ranges} {p} {p} {t[i]:.6f} nohost 0\n")
    lines.insert(6, "FLASER 12 1 2 3\n")  # malformed: counted and skipped
    path.write_text("".join(lines))
    return order


def _relations(path: Path, t: np.ndarray, poses: np.ndarray) -> None:
    rows = []
    for i in range(0, len(t) - 5, 2):
        for j in (i + 1, i + 4):
            d = relative_poses(poses[[i]], poses[[j]])[0]
            rows.append(f"{t[i]:.6f} {t[j]:.6f} {d[0]:.6f} {d[1]:.6f} 0 0 0 {d[2]:.6f}\n")
    path.write_text("".join(rows))


@pytest.fixture
def log_setup(tmp_path: Path) -> dict[str, Any]:
    t, poses = _truth(40)
    log = tmp_path / "test.clf"
    order = _write_log(log, t, poses)
    rel = tmp_path / "test.relations"
    _relations(rel, t, poses)
    truth = tmp_path / "truth.csv"
    truth.write_text(
        "t,x,y,yaw\n"
        + "".join(f"{a:.6f},{b:.6f},{c:.6f},{d:.6f}\n" for a, (b, c, d) in zip(t, poses))
    )
    return {"t": t, "poses": poses, "log": log, "rel": rel, "truth": truth, "order": order}


def test_fill_trajectory_carries_odometry() -> None:
    odom = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, math.pi / 2], [2.0, 1.0, 1.5]])
    best = [(1, np.array([10.0, 5.0, math.pi / 2]))]
    out, known = fill_trajectory(odom, best, 4)
    assert known.tolist() == [False, True, False, False]
    assert out[1] == pytest.approx([10.0, 5.0, math.pi / 2])
    # scan 0 (before the first processed one): from scan 1 backwards by odometry
    assert out[0] == pytest.approx([10.0, 4.0, math.pi / 2])
    # scan 2: 1 m forward of scan 1 (heading +y in the map), turned by pi/2
    assert out[2, :2] == pytest.approx([10.0, 6.0])
    assert abs(out[2, 2]) == pytest.approx(math.pi)
    expected3 = compose(out[1], relative_poses(odom[[1]], odom[[3]])[0])
    assert out[3] == pytest.approx(expected3)
    with pytest.raises(InputError, match="scan 9"):
        fill_trajectory(odom, [(9, np.zeros(3))], 4)
    only_odom, known = fill_trajectory(odom + 1.0, [], 4)
    assert not known.any() and only_odom[0] == pytest.approx([0, 0, 0])


def test_map_then_eval_with_stand_in(tmp_path: Path, log_setup: dict[str, Any]) -> None:
    t, poses, order = log_setup["t"], log_setup["poses"], log_setup["order"]
    seen: list[StandInFilter] = []

    def factory(config: Any, seed: int) -> StandInFilter:
        f = StandInFilter(config, seed)
        seen.append(f)
        return f

    out = tmp_path / "run"
    run = run_map(open_input(log_setup["log"]), out, None, seed=3, filter_factory=factory)
    assert seen[0].seen == list(range(40))
    # one row per input scan, in input order (time steps back at the swapped pair)
    t_csv, traj = read_trajectory_csv(out / "trajectory.csv")
    assert t_csv.tolist() == [float(f"{t[i]:.6f}") for i in order]
    assert t_csv[4] < t_csv[3]
    # stand-in is perfect odometry in the frame of the first scan
    expected = compose(invert(poses[0]), poses[order])
    assert traj == pytest.approx(expected, abs=2e-6)
    t_on, online = read_trajectory_csv(out / "online.csv")
    assert t_on.tolist() == t_csv.tolist()
    assert online == pytest.approx(expected, abs=2e-6)
    stats = json.loads((out / "stats.json").read_text())
    assert set(stats) >= STATS_KEYS
    assert stats["scans"] == 40 and stats["processed_scans"] == 20
    assert stats["particles"] == 7 and stats["resamplings"] == 20
    assert stats["cpu_s_total"] == pytest.approx(0.08)
    assert stats["cpu_ms_per_processed_scan"] == pytest.approx(4.0)
    assert stats["peak_rss_mb"] > 1.0
    assert stats["input_stats"]["malformed_lines"] == 1
    assert stats["filter_stats"] == {"scans_seen": 40}
    assert stats["seed"] == 3
    # the relation-free check runs on every map (perfect odometry: nothing inconsistent)
    assert stats["consistency"]["inconsistent"] == 0 and stats["consistency"]["consistent"]
    occ, meta = load_map(out / "map.yaml")
    assert occ.shape == (60, 80) and meta.resolution_m == 0.1
    assert set(np.unique(occ).tolist()) == {-1, 0, 100}
    assert read_png(out / "map.png").shape == (240, 320, 3)  # small maps are upscaled x4
    assert run.processed.sum() == 20

    result, report = run_eval(out, relations=log_setup["rel"], truth=log_setup["truth"])
    saved = json.loads((out / "eval.json").read_text())
    assert saved == result
    assert result["relations_used"] == result["relations_total"] > 0
    assert result["relations_missing"] == 0
    assert result["trans_error_m_mean"] == pytest.approx(0.0, abs=1e-5)
    assert result["rot_error_deg_mean"] == pytest.approx(0.0, abs=1e-3)
    assert result["avg_position_error_m"] == pytest.approx(0.0, abs=1e-5)
    assert result["ate_rmse_m"] == pytest.approx(0.0, abs=1e-5)
    assert result["matched_poses"] == 40
    assert "translational error" in report and "ATE RMSE" in report


def test_cli_map_eval_detects_a_known_error(
    tmp_path: Path, log_setup: dict[str, Any], monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    monkeypatch.setattr(
        offline, "default_filter_factory", lambda c, s: StandInFilter(c, s, bias_m=0.05)
    )
    out = tmp_path / "cli"
    rc = cli.main(["map", str(log_setup["log"]), "--out", str(out), "--no-progress"])
    assert rc == 0
    assert "mapped 40 scans (20 processed, 1 malformed" in capsys.readouterr().out
    rc = cli.main(["eval", str(out), "--relations", str(log_setup["rel"])])
    assert rc == 0
    assert "relations:" in capsys.readouterr().out
    res = json.loads((out / "eval.json").read_text())
    # processed scans after the first are shifted 0.05 m along the map's x axis; relations
    # between two shifted poses are exact, those from the first scan are off by 0.05 m
    assert res["trans_error_m_max"] == pytest.approx(0.05, abs=1e-4)
    assert 0.0 < res["trans_error_m_mean"] < 0.05
    assert res["rot_error_deg_mean"] == pytest.approx(0.0, abs=1e-3)


def test_cli_errors(tmp_path: Path, capsys: Any) -> None:
    assert cli.main(["map", str(tmp_path / "nothing.clf"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    (tmp_path / "d").mkdir()
    assert cli.main(["eval", str(tmp_path / "d")]) == 2
    assert "--relations FILE and/or --truth FILE" in capsys.readouterr().err
    assert cli.main(["eval", str(tmp_path / "d"), "--relations", "x.relations"]) == 2
    assert "trajectory.csv: cannot read" in capsys.readouterr().err
    (tmp_path / "d" / "trajectory.csv").write_text("t,x,y,yaw\n1,0,0,0\n")
    assert cli.main(["eval", str(tmp_path / "d"), "--truth"]) == 2
    assert "stats.json: cannot read" in capsys.readouterr().err


def test_particles_override_is_validated() -> None:
    slam_mod = pytest.importorskip("carslam.mapping.config")
    cfg = slam_mod.SlamConfig()
    c2 = slam_config_with(cfg, particles=150)
    assert c2.particles == 150 and c2.particles_max >= 150
    assert slam_config_with(cfg, particles=None) is cfg


@pytest.mark.slow
def test_intel_stretch_end_to_end(tmp_path: Path, intel_dataset: tuple[Path, Path]) -> None:
    pytest.importorskip("carslam.mapping.filter")
    log_path, rel_path = intel_dataset
    out = tmp_path / "intel"
    argv = ["map", str(log_path), "--out", str(out), "--max-scans", "500", "--particles", "15"]
    rc = cli.main([*argv, "--no-progress"])
    assert rc == 0
    t_s, traj = read_trajectory_csv(out / "trajectory.csv")
    assert t_s.size == 500
    assert np.all(np.isfinite(traj))
    steps = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    assert steps.max() < 0.5  # no jumps between consecutive scans
    stats = json.loads((out / "stats.json").read_text())
    assert stats["scans"] == 500 and 0 < stats["processed_scans"] <= 500
    assert stats["input_stats"]["flaser"] == 500  # reading stopped at the limit
    # the consistency check read the log again, which did not add to the input's counters
    cons = stats["consistency"]
    assert cons["consistent"] is True and cons["checked_scans"] > 0, cons
    assert {"inconsistent_fraction", "offset_m", "offset_deg", "worst"} <= set(cons)
    # per-scan diagnostics: one row per scan, the filter's loop-closure searches by outcome
    rows = (out / "scans.csv").read_text().splitlines()
    assert rows[0].startswith("index,t,processed,resampled,cpu_ms,particles,neff,")
    assert len(rows) == 501
    diag = stats["diagnostics"]
    assert diag["processed_scans"] == stats["processed_scans"]
    searches = stats["filter_stats"]["loop_searches"]
    assert sum(diag["loop_events"].values()) == searches > 0
    assert 0.0 <= diag["yaw_spread_deg"]["median"] < 5.0
    result, _ = run_eval(out, relations=rel_path)
    assert result["relations_used"] >= 30  # 34 relations lie within the first 500 scans
    # a short stretch at the start of Intel: well within 0.1 m / 2 deg
    assert result["trans_error_m_mean"] < 0.1
    assert result["rot_error_deg_mean"] < 2.0
    occ, _ = load_map(out / "map.yaml")
    assert (occ == 100).sum() > 100 and (occ == 0).sum() > 1000


def test_map_with_pose_graph_writes_both_trajectories(
    tmp_path: Path, log_setup: dict[str, Any]
) -> None:
    from carslam.mapping.config import SlamConfig

    out = tmp_path / "pg"
    run_map(
        open_input(log_setup["log"]),
        out,
        SlamConfig(pose_graph=True),
        filter_factory=lambda config, seed: StandInFilter(config, seed),
    )
    stats = json.loads((out / "stats.json").read_text())
    pg = stats["pose_graph"]
    for key in (
        "keyframes",
        "searches",
        "closures_accepted",
        "closures_rejected",
        "closures_down_weighted",
        "optimizer",
        "correction_m",
        "correction_deg",
        "closures",
        "cpu_s",
        "rebuild_cpu_s",
        "cpu_s_total",
        "peak_rss_mb_before",
        "peak_rss_mb_after",
    ):
        assert key in pg, key
    assert pg["keyframes"] >= 5 and pg["closures_accepted"] == 0  # 4 m of path: no loop
    _, filt = read_trajectory_csv(out / "filter.csv")
    _, relaxed = read_trajectory_csv(out / "trajectory.csv")
    assert relaxed == pytest.approx(filt, abs=1e-6)  # nothing to close: the chain unchanged
    # the map is rebuilt from the scans (the SLAM grid's 0.05 m), not the filter's (0.1 m)
    _, meta = load_map(out / "map.yaml")
    assert meta.resolution_m == pytest.approx(0.05)


def test_map_without_pose_graph_has_none(tmp_path: Path, log_setup: dict[str, Any]) -> None:
    from carslam.mapping.config import SlamConfig

    out = tmp_path / "plain"
    run_map(
        open_input(log_setup["log"]),
        out,
        SlamConfig(pose_graph=False),
        filter_factory=lambda config, seed: StandInFilter(config, seed),
    )
    assert json.loads((out / "stats.json").read_text())["pose_graph"] is None
    assert not (out / "filter.csv").exists()
