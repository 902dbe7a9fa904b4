"""The pose-graph back end: branch-and-bound search, closure confirmation, the optimiser and
the map rebuilt from relaxed poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.posegraph import (
    Closure,
    Edge,
    LoopMatcher,
    PoseGraphOptions,
    confirm_closures,
    max_levels,
    optimize,
    rebuild_map,
    relax_trajectory,
    select_keyframes,
)
from carslam.mapping.scanmatch import prepare_scan
from carslam.transform import between, compose

from . import synth


def _random_search(seed: int, n_levels: int = 4, width: int = 11):
    rng = np.random.default_rng(seed)
    n_yaw, n_pts = 3, 25
    px = rng.integers(0, 20, size=(n_yaw, n_pts)).astype(np.int32)
    py = rng.integers(0, 20, size=(n_yaw, n_pts)).astype(np.int32)
    side = 20 + width + (1 << (n_levels - 1)) + 1
    fld = (rng.random((side, side)) ** 3).astype(np.float32)
    return max_levels(fld, n_levels), px, py, width


def test_max_levels_are_window_maxima() -> None:
    rng = np.random.default_rng(1)
    fld = rng.random((19, 23)).astype(np.float32)
    levels = max_levels(fld, 4)
    for h in range(4):
        w = 1 << h
        for r in range(19):
            for c in range(23):
                assert levels[h, r, c] == fld[r : r + w, c : c + w].max()


@pytest.mark.parametrize("seed", range(6))
def test_bnb_search_matches_brute_force_twin(seed: int) -> None:
    levels, px, py, width = _random_search(seed)
    none = np.array([0.0, 0.0, 0.0, 0.0, -1.0])
    out = np.zeros(4)
    got = kernels.bnb_search(levels, px, py, width, 0.0, none, out)
    want = kernels.bnb_search_py(levels, px, py, width, 0.0, none)
    assert got == pytest.approx(want[0], abs=1e-12)
    assert (int(out[1]), int(out[2]), int(out[3])) == want[1:]
    # the second peak: the best outside a box around the first
    excl = np.array([out[1], out[2], out[3], 0.0, 2.0])
    out2 = np.zeros(4)
    got2 = kernels.bnb_search(levels, px, py, width, 0.0, excl, out2)
    want2 = kernels.bnb_search_py(levels, px, py, width, 0.0, excl)
    assert got2 == pytest.approx(want2[0], abs=1e-12)
    assert got2 < got
    assert not (out2[1] == out[1] and abs(out2[2] - out[2]) <= 2 and abs(out2[3] - out[3]) <= 2)


def test_bnb_search_min_score_finds_nothing_above_it() -> None:
    levels, px, py, width = _random_search(3)
    none = np.array([0.0, 0.0, 0.0, 0.0, -1.0])
    out = np.zeros(4)
    best = kernels.bnb_search(levels, px, py, width, 0.0, none, out)
    assert kernels.bnb_search(levels, px, py, width, best, none, out) == -1.0


def _room_cloud(pose: np.ndarray, cfg: SlamConfig) -> np.ndarray:
    scan = synth.make_scan(synth.room_segments(), pose, max_range=12.0)
    return prepare_scan(scan, cfg).points


def test_loop_matcher_finds_a_known_offset_far_outside_gauss_newton_range() -> None:
    cfg = SlamConfig(match_beam_skip=0)
    truth = np.array([0.4, -0.8, 0.3])
    # the submap's frame: not aligned with the room's walls (walls on cell borders would
    # bias every grid matcher by half a cell)
    frame = np.array([0.0123, -0.0371, 0.1])
    world = np.vstack(
        [_room_cloud(np.array([x, y, 0.0]), cfg) for x, y in ((-2, -1), (0, 0), (2, 1))]
    )
    c, s = math.cos(frame[2]), math.sin(frame[2])
    d = world - frame[:2]
    submap = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    query = _room_cloud(truth, cfg)
    want = between(frame, truth)
    guess = compose(want, np.array([1.3, -0.9, 0.08]))  # 1.6 m and 4.6 deg off
    opt = PoseGraphOptions(search_radius_m=2.0, search_yaw_rad=0.12)
    found = LoopMatcher(cfg.resolution_m, opt).match(query, submap, guess)
    err = between(want, found.pose)
    assert math.hypot(err[0], err[1]) < 0.015
    assert abs(err[2]) < 0.005
    assert found.score > 0.7
    assert found.score - found.second >= opt.min_margin


def test_loop_matcher_margin_is_small_in_a_corridor() -> None:
    """Two long parallel walls: every shift along them fits as well - ambiguous."""
    cfg = SlamConfig(match_beam_skip=0)
    xs = np.arange(-15.0, 15.0, 0.02) + 0.0071
    walls = np.vstack([np.stack([xs, np.full_like(xs, y)], axis=1) for y in (-1.013, 1.037)])
    query = walls[np.abs(walls[:, 0]) < 6.0] - np.array([0.0, 0.0])
    opt = PoseGraphOptions()
    found = LoopMatcher(cfg.resolution_m, opt).match(query, walls, np.array([0.9, 0.05, 0.0]))
    assert found.score > 0.8
    assert found.score - found.second < opt.min_margin


def _square_loop(n_side: int = 20, step_m: float = 0.5) -> np.ndarray:
    poses = []
    x = y = yaw = 0.0
    for side in range(4):
        for _ in range(n_side):
            poses.append((x, y, yaw))
            x += step_m * math.cos(yaw)
            y += step_m * math.sin(yaw)
        yaw += math.pi / 2
        del side
    return np.array(poses)


def _chain(poses: np.ndarray, info_xy: float = 1e3, info_yaw: float = 1e4) -> list[Edge]:
    info = np.diag([info_xy, info_xy, info_yaw])
    return [
        Edge(i, i + 1, between(poses[i], poses[i + 1]), info.copy())
        for i in range(poses.shape[0] - 1)
    ]


def _drifted(truth: np.ndarray, yaw_drift_rad: float) -> np.ndarray:
    """``truth`` with every relative step turned by ``yaw_drift_rad`` (odometry drift)."""
    out = [truth[0]]
    for i in range(truth.shape[0] - 1):
        rel = between(truth[i], truth[i + 1])
        rel[2] += yaw_drift_rad
        out.append(compose(out[-1], rel))
    return np.array(out)


def test_optimizer_closes_a_loop_with_known_drift() -> None:
    truth = _square_loop()
    est = _drifted(truth, 0.004)
    n = truth.shape[0]
    drift = between(truth[-1], est[-1])
    assert math.hypot(drift[0], drift[1]) > 0.5
    edges = _chain(est)
    loop_info = np.diag([400.0, 400.0, 1e4])
    for a, b in ((0, n - 1), (1, n - 2), (2, n - 3)):
        edges.append(Edge(a, b, between(truth[a], truth[b]), loop_info.copy(), robust=True))
    relaxed, info = optimize(est, edges)
    end = between(truth[-1], relaxed[-1])
    assert math.hypot(end[0], end[1]) < 0.1
    assert info["chi2_end"] < info["chi2_start"]
    assert all(e.weight > 0.9 for e in edges if e.robust)


def test_a_wrong_closure_does_not_bend_the_graph() -> None:
    truth = _square_loop()
    n = truth.shape[0]
    edges = _chain(truth)
    loop_info = np.diag([400.0, 400.0, 1e4])
    for a, b in ((0, n - 1), (1, n - 2), (2, n - 3)):
        edges.append(Edge(a, b, between(truth[a], truth[b]), loop_info.copy(), robust=True))
    wrong = between(truth[20], truth[60])
    wrong[0] += 1.5  # a chance alignment 1.5 m off
    edges.append(Edge(20, 60, wrong, loop_info.copy(), robust=True))
    relaxed, _ = optimize(truth, edges)
    err = np.hypot(relaxed[:, 0] - truth[:, 0], relaxed[:, 1] - truth[:, 1])
    assert err.max() < 0.05
    assert edges[-1].weight < 0.1
    # without the robust kernel the same closure pulls the far side of the loop over
    plain = _chain(truth) + [Edge(e.a, e.b, e.z, e.info) for e in edges[n - 1 :]]
    bent, _ = optimize(truth, plain)
    assert np.hypot(bent[:, 0] - truth[:, 0], bent[:, 1] - truth[:, 1]).max() > 0.3


def test_confirm_closures_keeps_agreeing_pairs_only() -> None:
    truth = _square_loop()
    kpath = np.concatenate([[0.0], np.cumsum(np.full(truth.shape[0] - 1, 0.5))])
    good = [Closure(0, 79, between(truth[0], truth[79]), 0.9, 0.5)]
    good.append(Closure(1, 78, between(truth[1], truth[78]), 0.9, 0.5))
    lone = Closure(20, 50, between(truth[20], truth[50]) + np.array([1.0, 0.0, 0.0]), 0.9, 0.5)
    kept, dropped = confirm_closures([*good, lone], truth, kpath, PoseGraphOptions())
    assert [(c.a, c.b) for c in kept] == [(0, 79), (1, 78)]
    assert dropped == 1


def test_select_keyframes_by_travel_and_turn() -> None:
    poses = np.zeros((50, 3))
    poses[:25, 0] = 0.1 * np.arange(25)  # 2.4 m straight
    poses[25:, 0] = poses[24, 0]
    poses[25:, 2] = 0.05 * np.arange(1, 26)  # then turning on the spot
    keys = select_keyframes(poses, 0.35, 0.22)
    assert keys[0] == 0
    assert list(keys[:7]) == [0, 4, 8, 12, 16, 20, 24]
    assert list(keys[7:]) == [29, 34, 39, 44, 49]  # 1.25 rad of turn


def _loop_scans(truth: np.ndarray):
    segs = synth.room_segments()
    return [
        synth.make_scan(segs, p, max_range=12.0, source_index=i, t_s=0.1 * i)
        for i, p in enumerate(truth)
    ]


@pytest.mark.slow
def test_relax_trajectory_closes_a_drifted_loop_in_the_room() -> None:
    cfg = SlamConfig()
    laps = synth.drive(400, turn_rad=0.04)  # 2.5 laps of the room, ~55 m
    scans = _loop_scans(laps)
    est = _drifted(laps, 0.0006)
    before = np.hypot(est[:, 0] - laps[:, 0], est[:, 1] - laps[:, 1])
    opt = PoseGraphOptions(min_loop_path_m=10.0, candidate_radius_m=3.0)
    relaxed, stats = relax_trajectory(scans, est, cfg, opt)
    # compare in the frame of the first pose (the anchor)
    after = np.hypot(relaxed[:, 0] - laps[:, 0], relaxed[:, 1] - laps[:, 1])
    assert stats["closures_accepted"] > 0
    assert after.max() < 0.5 * before.max()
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
        "keyframes_skipped",
    ):
        assert key in stats


@pytest.mark.slow
def test_a_closure_skips_the_next_searches_and_the_loop_still_closes() -> None:
    """``skip_after_closure_m``: after a keyframe found a closure the next metres of path are
    not searched (fewer searches, counted), and the drifted loop is closed all the same."""
    cfg = SlamConfig()
    laps = synth.drive(400, turn_rad=0.04)
    scans = _loop_scans(laps)
    est = _drifted(laps, 0.0006)
    before = np.hypot(est[:, 0] - laps[:, 0], est[:, 1] - laps[:, 1])
    runs = {}
    for skip_m in (0.0, 2.0):
        opt = PoseGraphOptions(
            min_loop_path_m=10.0, candidate_radius_m=3.0, skip_after_closure_m=skip_m
        )
        runs[skip_m] = relax_trajectory(scans, est, cfg, opt)
    (_, every), (relaxed, skipping) = runs[0.0], runs[2.0]
    assert every["keyframes_skipped"] == 0
    assert skipping["keyframes_skipped"] > 0
    assert skipping["searches"] < every["searches"]
    assert skipping["closures_accepted"] > 0
    after = np.hypot(relaxed[:, 0] - laps[:, 0], relaxed[:, 1] - laps[:, 1])
    assert after.max() < 0.5 * before.max()


def test_rebuild_map_draws_the_walls_at_the_given_poses() -> None:
    cfg = SlamConfig()
    truth = synth.drive(30, turn_rad=0.2)
    scans = _loop_scans(truth)
    good = rebuild_map(scans, truth, cfg)
    shifted = truth.copy()
    shifted[15:, 0] += 0.4  # half the scans 0.4 m off: walls drawn twice
    bad = rebuild_map(scans, shifted, cfg)

    def occ_at(grid, x_m: float, y_m: float) -> float:
        col = int((x_m - grid.origin_xy_m[0]) / cfg.resolution_m)
        row = int((y_m - grid.origin_xy_m[1]) / cfg.resolution_m)
        h, w = grid.probability.shape
        if not (0 <= row < h and 0 <= col < w):
            return 0.0
        cells = grid.probability[max(row - 2, 0) : row + 3, max(col - 1, 0) : col + 2]
        return float(np.nanmax(np.nan_to_num(cells, nan=0.0)))

    # the wall x = 4 m at its place; in the shifted map a second copy 0.4 m behind it
    assert occ_at(good, 4.0, 0.0) > 0.5
    assert occ_at(good, 4.4, 0.0) == 0.0
    assert occ_at(bad, 4.4, 0.0) > 0.5
