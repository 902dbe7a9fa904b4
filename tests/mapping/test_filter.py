"""The particle filter end to end on a synthetic room: accuracy, determinism, thresholds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from carslam.config import build
from carslam.errors import ConfigError
from carslam.mapping import SlamConfig, SlamFilter
from carslam.mapping.filter import spread_closures
from carslam.sensor.types import BinStatus, LaserScan, OdometryPose
from carslam.transform import between, compose

from . import synth


def _run(cfg: SlamConfig, seed: int = 3, n: int = 60, odom_seed: int = 9):
    """Drive the synthetic loop with drifting odometry; returns (filter, truth, updates)."""
    rng = np.random.default_rng(odom_seed)
    truth = synth.drive(n, turn_rad=0.03)
    odom = truth[0].copy()
    f = SlamFilter(cfg, seed=seed)
    updates = []
    for k in range(n):
        if k:
            d = between(truth[k - 1], truth[k])
            d = d * np.array([1.03, 1.0, 1.04]) + rng.normal(0, [0.003, 0.003, 0.002])
            odom = compose(odom, d)
        scan = synth.make_scan(
            synth.room_segments(), truth[k], n_bins=180, noise_m=0.01, rng=rng,
            source_index=k, t_s=0.2 * k,
        )  # fmt: skip
        updates.append(f.process(scan, synth.odom(odom, 0.2 * k)))
    return f, truth, updates


def _aligned_error(traj: list[tuple[int, np.ndarray]], truth: np.ndarray) -> np.ndarray:
    """Position errors after expressing both paths relative to their first pose."""
    idx = [k for k, _ in traj]
    est = np.array([p for _, p in traj])
    rel_est = between(np.tile(est[0], (len(est), 1)), est)
    rel_true = between(np.tile(truth[idx[0]], (len(idx), 1)), truth[idx])
    return np.hypot(*(rel_est[:, :2] - rel_true[:, :2]).T)  # type: ignore[no-any-return,unused-ignore]


CFG = SlamConfig(particles=6, match_beam_skip=1)


def test_tracks_the_truth_despite_odometry_drift() -> None:
    f, truth, updates = _run(CFG)
    traj = f.best_trajectory()
    assert [k for k, _ in traj] == list(range(60))  # thresholds 0: every scan processed
    assert [k for k, _ in f.trajectory()] == [k for k, _ in traj]
    assert all(u.processed for u in updates)
    err = _aligned_error(traj, truth)
    assert err.max() < 0.05
    # dead reckoning alone drifts much further
    st = f.stats()
    assert st["processed"] == 60 and st["scans"] == 60
    assert st["match_failures"] == 0
    assert st["cpu_s_total"] > 0.0
    g = f.best_map()
    assert g.to_occupancy_int8().max() == 100


def test_same_seed_same_trajectory_and_threads_change_nothing() -> None:
    a, _, _ = _run(CFG, seed=5, n=30)
    b, _, _ = _run(CFG, seed=5, n=30)
    c, _, _ = _run(
        build(SlamConfig, {"particles": 6, "match_beam_skip": 1, "threads": 2}), seed=5, n=30
    )
    ta, tb, tc = a.best_trajectory(), b.best_trajectory(), c.best_trajectory()
    assert c.threads == 2 or c.threads == 1  # capped by the cores this machine has
    for (ka, pa), (kb, pb), (kc, pc) in zip(ta, tb, tc):
        assert ka == kb == kc
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(pa, pc)
    np.testing.assert_array_equal(a.best_map().probability, c.best_map().probability)
    c.close()
    d, _, _ = _run(CFG, seed=6, n=30)
    assert any(not np.array_equal(p, q) for (_, p), (_, q) in zip(ta, d.best_trajectory()))


def test_update_thresholds_and_unprocessed_pose() -> None:
    cfg = SlamConfig(particles=4, linear_update_m=0.25, angular_update_rad=0.5, match_beam_skip=1)
    f, _, updates = _run(cfg, n=40)
    processed = [k for k, u in enumerate(updates) if u.processed]
    assert processed[0] == 0 and 3 <= len(processed) < 40
    assert [k for k, _ in f.best_trajectory()] == processed
    # an unprocessed scan's pose is the best pose composed with the odometry since then
    assert f.stats()["processed"] == len(processed)
    last_pose = f.best_trajectory()[-1][1]
    for k in range(processed[-1] + 1, 40):
        assert not updates[k].processed
        assert math.hypot(*(updates[k].pose[:2] - last_pose[:2])) > 0.0


def test_temporal_update_forces_processing() -> None:
    cfg = SlamConfig(particles=2, linear_update_m=100.0, temporal_update_s=0.5)
    f = SlamFilter(cfg, seed=0)
    pose = np.array([0.0, -0.5, 0.0])
    results = []
    for k in range(8):
        scan = synth.make_scan(synth.room_segments(), pose, source_index=k, t_s=0.2 * k)
        results.append(f.process(scan, synth.odom(pose, 0.2 * k)).processed)
    assert results == [True, False, False, True, False, False, True, False]


def _blank_scan(status: BinStatus, n: int = 90) -> LaserScan:
    return LaserScan(
        t_s=0.0, ranges_m=np.full(n, 1.0), status=np.full(n, status, dtype=np.uint8),
        angle_min_rad=-math.pi, angle_increment_rad=2 * math.pi / n,
    )  # fmt: skip


def test_missing_bins_are_ignored_and_no_return_clears() -> None:
    f = SlamFilter(SlamConfig(particles=2, no_return_clear_range_m=2.0), seed=0)
    f.process(_blank_scan(BinStatus.MISSING), OdometryPose(0.0, 0.0, 0.0, 0.0))
    assert f.best_map().shape == (0, 0)  # nothing observed
    assert f.stats()["beams_missing"] == 90
    f = SlamFilter(SlamConfig(particles=2, no_return_clear_range_m=2.0), seed=0)
    f.process(_blank_scan(BinStatus.NO_RETURN), OdometryPose(0.0, 0.0, 0.0, 0.0))
    g = f.best_map()
    data = g.to_occupancy_int8()
    assert data.max() == 0  # free space only, no evidence of occupancy
    assert 3.8 < g.width_m < 4.4  # cleared to 2 m on each side


def test_bad_odometry_is_counted_not_used() -> None:
    f = SlamFilter(SlamConfig(particles=2), seed=0)
    scan = synth.make_scan(synth.room_segments(), np.zeros(3))
    f.process(scan, OdometryPose(0.0, 0.0, 0.0, 0.0))
    u = f.process(scan, OdometryPose(0.1, float("nan"), 0.0, 0.0))
    assert not u.processed and np.all(np.isfinite(u.pose))
    assert f.stats()["odometry_rejected"] == 1


def test_config_is_validated_with_key_names() -> None:
    with pytest.raises(ConfigError, match=r"slam\.resolution_m"):
        build(SlamConfig, {"resolution_m": 0.0}, "slam")
    with pytest.raises(ConfigError, match="particles_min"):
        build(SlamConfig, {"particles_min": 50, "particles_max": 10}, "slam")
    with pytest.raises(ConfigError, match=r"unknown key slam\.partcles"):
        build(SlamConfig, {"partcles": 3}, "slam")
    assert build(SlamConfig, {}, "slam") == SlamConfig()


@pytest.mark.parametrize("retry", [True, False])
def test_lost_match_in_a_fast_turn_is_retried_over_yaw(retry: bool) -> None:
    """A 17 deg turn that odometry misses: Gauss-Newton alone locks onto a wrong yaw; the
    yaw retry finds the turn, and the outlier rule keeps odometry from dragging it back."""
    cfg = SlamConfig(
        particles=4, match_retry_yaw_rad=0.35 if retry else 0.0, motion_outlier_sigma=4.0
    )
    f = SlamFilter(cfg, seed=1)
    segs = synth.room_segments()
    start = np.array([0.0, -1.0, 0.0])
    for k in range(3):
        f.process(synth.make_scan(segs, start), OdometryPose(0.1 * k, 0.0, 0.0, 0.0))
    turned = start + np.array([0.0, 0.0, 0.3])
    u = f.process(synth.make_scan(segs, turned), OdometryPose(0.3, 0.0, 0.0, 0.0))
    yaw_err = abs(float(u.pose[2]) - 0.3)
    st = f.stats()
    if retry:
        assert st["match_retries"] >= 1
        assert st["match_failures"] == 0
        assert yaw_err < math.radians(0.5)
    else:
        assert st["match_retries"] == 0
        assert yaw_err > math.radians(3.0)


def test_early_pose_is_the_lead_particles_pose_and_changes_nothing() -> None:
    """``on_pose`` fires once per processed scan, before the full round, with the new pose of
    the particle that was the most probable before the scan -- exactly the pose the full round
    gives that particle -- and the filter's results are the same as without ``on_pose``."""

    class Recording(SlamFilter):
        full: list[np.ndarray]

        def _proposal(self, *args, rows=None, **kw):  # type: ignore[no-untyped-def]
            poses, log_eta = super()._proposal(*args, rows=rows, **kw)
            if rows is None:
                self.full.append(poses.copy())
            return poses, log_eta

    rng = np.random.default_rng(5)
    truth = synth.drive(30, turn_rad=0.03)
    cfg = SlamConfig(particles=8, match_beam_skip=1, resample_threshold=0.99)
    f, plain = Recording(cfg, seed=2), SlamFilter(cfg, seed=2)
    f.full = []
    resampled = 0
    for k in range(30):
        scan = synth.make_scan(
            synth.room_segments(), truth[k], n_bins=180, noise_m=0.01, rng=rng,
            source_index=k, t_s=0.2 * k,
        )  # fmt: skip
        early: list[np.ndarray] = []
        leads: list[int] = []

        def on_pose(pose: np.ndarray, early: list = early, leads: list = leads) -> None:
            early.append(pose.copy())
            leads.append(int(np.argmax(f.log_weights)))  # still the weights before this scan

        f.full.clear()
        upd = f.process(scan, synth.odom(truth[k], 0.2 * k), on_pose)
        ref = plain.process(scan, synth.odom(truth[k], 0.2 * k))
        np.testing.assert_array_equal(upd.pose, ref.pose)
        assert upd.resampled == ref.resampled and upd.n_particles == ref.n_particles
        if k == 0:
            assert early == []  # the first scan only starts the map
            continue
        assert len(early) == 1 and len(f.full) == 1
        np.testing.assert_array_equal(early[0], f.full[0][leads[0]])
        resampled += upd.resampled
    assert resampled > 0
    st, ref_st = f.stats(), plain.stats()
    for key in ("match_failures", "match_retries", "motion_outliers", "resamplings", "processed"):
        assert st[key] == ref_st[key], key
    np.testing.assert_array_equal(
        np.array([p for _, p in f.best_trajectory()]),
        np.array([p for _, p in plain.best_trajectory()]),
    )
    np.testing.assert_array_equal(
        f.best_map().to_occupancy_int8(), plain.best_map().to_occupancy_int8()
    )


@pytest.mark.parametrize("search", [True, False])
def test_loop_closure_search_recovers_a_drift_beyond_capture(search: bool) -> None:
    """The robot stands still while its odometry slips 0.85 m (as drift accumulated over a
    long loop looks when the robot is back in known space), with the matcher's capture stage
    off so that Gauss-Newton alone cannot reach it: the loop-closure search finds the mapped
    walls again (a candidate, confirmed by the next search); without it the pose stays off."""
    cfg = SlamConfig(
        particles=4,
        loop_search_every=1 if search else 0,
        match_coarse_iterations=0,
        loop_closure_spread_scans=0,
    )
    f = SlamFilter(cfg, seed=2)
    segs = synth.room_segments()
    truth = np.array([0.5, -0.8, 0.3])
    rng = np.random.default_rng(4)
    for k in range(20):
        scan = synth.make_scan(segs, truth, noise_m=0.005, rng=rng, source_index=k)
        f.process(scan, OdometryPose(0.2 * k, 0.0, 0.0, 0.0))
    slip = np.array([0.75, -0.4, math.radians(2.0)])
    for k in range(20, 26):
        scan = synth.make_scan(segs, truth, noise_m=0.005, rng=rng, source_index=k)
        u = f.process(scan, OdometryPose(0.2 * k, *slip))
    err = math.hypot(*u.pose[:2])  # the map frame is the robot's first (true) pose
    st = f.stats()
    if search:
        assert st["loop_candidates"] >= 1 and st["loop_closures"] == 1
        assert err < 0.02
        assert abs(u.pose[2]) < math.radians(0.5)
        # the reported path jumps at the closure; with a spread it walks there in steps
        raw = f.best_trajectory()
        assert _largest_step(raw) > 0.3
        f.config = dataclasses.replace(cfg, loop_closure_spread_scans=4)
        spread = f.best_trajectory()
        assert _largest_step(spread) < 0.9 * _largest_step(raw)
        ((closed_at, _),) = f._closures
        for (source, a), (_, b) in zip(raw, spread):
            moved = float(np.abs(a - b).max())
            assert (moved > 1e-3) == (closed_at - 4 <= source < closed_at), source
    else:
        assert st["loop_closures"] == 0 and st["loop_searches"] == 0
        assert err > 0.2


def _largest_step(path: list[tuple[int, np.ndarray]]) -> float:
    xy = np.array([p[:2] for _, p in path])
    return float(np.hypot(*np.diff(xy, axis=0).T).max())


def test_spread_closures_walks_to_the_corrected_frame() -> None:
    path = [(10 + k, np.array([0.1 * k, 0.0, 0.0])) for k in range(12)]
    shift = np.array([0.0, 0.5, 0.0])  # from source 18 on, the path is 0.5 m further left
    path = [(s, p + shift if s >= 18 else p) for s, p in path]
    out = spread_closures(path, [(18, shift), (99, shift)], 4)  # (99: not on the path)
    assert [s for s, _ in out] == [s for s, _ in path]
    y = [float(p[1]) for _, p in out]
    np.testing.assert_allclose(y, [0, 0, 0, 0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.5, 0.5, 0.5])
    assert spread_closures(path, [(18, shift)], 0) is path
    # a closure closer to the start than the spread: the same steps, cut at the first pose
    near = spread_closures(path, [(11, shift)], 4)
    np.testing.assert_allclose(near[0][1], path[0][1] + [0, 0.4, 0])


def test_no_loop_closure_on_a_good_track() -> None:
    """Searching at every scan on the synthetic loop finds nothing to close."""
    f, _, _ = _run(dataclasses.replace(CFG, loop_search_every=1))
    st = f.stats()
    assert st["loop_searches"] > 50
    assert st["loop_closures"] == 0


def test_map_memory_limit_cuts_particles_and_lets_them_grow_back() -> None:
    """Below the limit nothing changes; a limit the private copies overrun makes the filter
    resample to fewer particles (counted) and keeps the tiles near the limit."""
    free, _, _ = _run(dataclasses.replace(CFG, particles=12, map_memory_mb=0.0))
    st = free.stats()
    assert st["memory_cuts"] == 0 and free.n_particles == 12
    peak_free = st["map_tiles_peak"]
    # a limit at 60 % of what 12 particles needed unlimited
    limit_mb = 0.6 * peak_free * free.maps.tile_bytes / 2**20
    f, truth, updates = _run(dataclasses.replace(CFG, particles=12, map_memory_mb=limit_mb))
    st = f.stats()
    assert st["memory_cuts"] >= 1
    assert min(u.n_particles for u in updates) < 12
    assert st["map_tiles_peak"] < peak_free
    assert st["map_tiles_peak"] <= 1.1 * st["map_memory_limit_tiles"]
    assert _aligned_error(f.best_trajectory(), truth).max() < 0.05  # still tracking
    # the default limit is far above what this room needs: the count is untouched
    d, _, _ = _run(dataclasses.replace(CFG, particles=12))
    assert d.stats()["memory_cuts"] == 0 and d.n_particles == 12


def _corridor_run(ratio: float, segments: np.ndarray, n: int = 40):
    """Drive along x in ``segments`` with odometry that over-reads the travel by 10 % and
    drifts 5 mm per step sideways; returns (filter, truth)."""
    cfg = SlamConfig(particles=4, match_degenerate_ratio=ratio, srr=0.05, srt=0.05)
    truth = np.zeros((n, 3))
    truth[:, 0] = -1.0 + 0.05 * np.arange(n)
    truth[:, 1] = 0.15
    f = SlamFilter(cfg, seed=1)
    odom = truth[0].copy()
    for k in range(n):
        if k:
            odom = compose(odom, between(truth[k - 1], truth[k]) * 1.1 + [0.0, 0.005, 0.0])
        scan = synth.make_scan(segments, truth[k], max_range=6.0, source_index=k, t_s=0.1 * k)
        f.process(scan, synth.odom(odom, 0.1 * k))
    return f, truth


CORRIDOR = np.array([(-30.0, -1.0, 30.0, -1.0), (30.0, 1.0, -30.0, 1.0)])


def test_corridor_keeps_the_odometry_along_its_axis_and_the_match_across() -> None:
    f, truth = _corridor_run(0.05, CORRIDOR)
    est = np.array([p for _, p in f.best_trajectory()])
    st = f.stats()
    # degenerate once the walls are filled in (the first scans' walls have gaps; how many
    # scans that takes depends on the library versions: ~8 with numpy 2, ~26 with Debian
    # bookworm's numpy 1.24 / numba 0.56), then on every scan
    assert st["match_degenerate"] >= 12
    # and a degenerate scan is not searched for loop closures (every second scan is)
    assert st["loop_rejected_degenerate"] >= 5
    assert f.diagnostics()["degenerate"] == 1.0
    assert f.diagnostics()["constraint_ratio"] < 0.05
    # along the axis each step is the odometry's (10 % long), across it the match holds
    np.testing.assert_allclose(np.diff(est[-10:, 0]), 1.1 * 0.05, atol=2e-3)
    assert np.abs(est[:, 1] - truth[:, 1]).max() < 0.03  # odometry alone: 0.2 m sideways
    assert np.abs(est[:, 2]).max() < 0.02
    # without it the match holds the pose back: the walls look the same wherever it is
    off, _ = _corridor_run(0.0, CORRIDOR)
    path = np.array([p for _, p in off.best_trajectory()])
    assert off.stats()["match_degenerate"] == 0
    travel = truth[-1, 0] - truth[-11, 0]
    assert path[-1, 0] - path[-11, 0] < 0.2 * travel
    assert est[-1, 0] - est[-11, 0] > 0.8 * travel


def test_degeneracy_does_not_fire_in_a_room_and_changes_nothing() -> None:
    on, _, _ = _run(dataclasses.replace(CFG, match_degenerate_ratio=0.05))
    off, _, _ = _run(CFG)
    assert on.stats()["match_degenerate"] == 0
    assert 0.05 < on.diagnostics()["constraint_ratio"] <= 1.0
    a = np.array([p for _, p in on.best_trajectory()])
    b = np.array([p for _, p in off.best_trajectory()])
    np.testing.assert_array_equal(a, b)


def test_map_memory_limit_counts_the_tables_of_a_large_map() -> None:
    """On a large map the particles' tables of tile numbers are megabytes each (fr-clinic:
    ~0.8 MB a particle, three times that while resampling): the limit counts them, so the
    count goes down (counted) and tiles plus tables stay under the limit by design."""
    from carslam.mapping.filter import TABLE_COPIES

    limit_mb = 20.0
    cfg = dataclasses.replace(CFG, particles=12, map_memory_mb=limit_mb)
    rng = np.random.default_rng(9)
    truth = synth.drive(40, turn_rad=0.03)
    f = SlamFilter(cfg, seed=3)
    counts = []
    for k in range(40):
        scan = synth.make_scan(
            synth.room_segments(), truth[k], n_bins=180, noise_m=0.01, rng=rng,
            source_index=k, t_s=0.2 * k,
        )  # fmt: skip
        f.process(scan, synth.odom(truth[k], 0.2 * k))
        if k == 0:
            # the tables of a 600 m x 400 m map: 1.5 MB a particle at 0.8 m tiles
            f.maps.ensure_covers(-300.0, -200.0, 300.0, 200.0, 0.0)
            assert f.maps.table_tiles() * f.maps.tile_bytes > 1.4 * 2**20
        counts.append(f.n_particles)
        used = f.maps.tiles_in_use * f.maps.tile_bytes + TABLE_COPIES * f.maps.tables.nbytes
        if k > 0:  # from the first step that sees the large tables on
            assert used <= limit_mb * 2**20, (k, used / 2**20)
    st = f.stats()
    assert st["memory_cuts"] >= 1 and st["memory_resamplings"] >= 1
    assert counts[0] == 12 and min(counts) < 12
    # the tiles alone are far below the limit: without the tables nothing would be cut
    assert st["map_tiles_peak"] * f.maps.tile_bytes < 0.2 * limit_mb * 2**20


def test_limit_update_range_cuts_rays_not_matching() -> None:
    """A ray longer than the range becomes free space up to it; matching is untouched."""
    from carslam.mapping import kernels
    from carslam.mapping.scanmatch import limit_update_range, prepare_scan

    hall = synth.room_segments() * 6.0  # 48 m x 36 m: most beams end beyond 10 m
    cfg = dataclasses.replace(CFG, max_range_m=30.0)
    prep = prepare_scan(synth.make_scan(hall, np.zeros(3), n_bins=180, max_range=40.0), cfg)
    cut = limit_update_range(prep, 10.0)
    length = np.hypot(*(cut.ends - cut.origin).T)
    assert length.max() <= 10.0 + 1e-9 and cut.max_reach_m < prep.max_reach_m
    was = np.hypot(*(prep.ends - prep.origin).T)
    long = was > 10.0
    assert long.any() and (~long).any()
    np.testing.assert_array_equal(cut.ends[~long], prep.ends[~long])
    assert (cut.is_hit[long] != kernels.BEAM_HIT).all()
    np.testing.assert_array_equal(cut.is_hit[~long], prep.is_hit[~long])
    assert cut.points is prep.points and cut.dirs is prep.dirs
    assert limit_update_range(prep, 100.0) is prep


def test_a_shared_map_above_the_limit_bounds_what_each_scan_adds() -> None:
    """Long free-space beams in a large hall: the shared map alone passes the limit, so the
    count goes down to one and the map update range is cut (counted) - the map stops
    growing at the old rate, and below the limit nothing of this happens."""
    hall = synth.room_segments() * 6.0
    cfg = dataclasses.replace(CFG, particles=6, max_range_m=30.0)
    truth = synth.drive(30, turn_rad=0.03) * np.array([5.0, 5.0, 1.0])  # drives across the hall

    def run(map_memory_mb: float) -> tuple[SlamFilter, list[int]]:
        rng = np.random.default_rng(4)
        f = SlamFilter(dataclasses.replace(cfg, map_memory_mb=map_memory_mb), seed=3)
        tiles = []
        for k in range(truth.shape[0]):
            scan = synth.make_scan(
                hall, truth[k], n_bins=180, max_range=40.0, noise_m=0.01, rng=rng,
                source_index=k, t_s=0.2 * k,
            )  # fmt: skip
            f.process(scan, synth.odom(truth[k], 0.2 * k))
            tiles.append(f.maps.tiles_in_use)
        return f, tiles

    free, free_tiles = run(0.0)
    assert free.stats()["memory_range_cuts"] == 0 and free.stats()["map_update_range_m"] == 30.0
    # a limit the first scan's map (shared by all particles) alone passes
    limit_mb = 0.5 * free_tiles[0] * free.maps.tile_bytes / 2**20
    f, tiles = run(limit_mb)
    st = f.stats()
    assert st["memory_over_limit"] >= 1 and st["memory_cuts"] >= 1 and f.n_particles == 1
    # cut by a fifth per step, down to the floor, each cut counted
    from carslam.mapping.filter import MIN_UPDATE_RANGE_M

    assert st["map_update_range_m"] == MIN_UPDATE_RANGE_M and st["memory_range_cuts"] >= 5
    assert max(tiles[1:]) <= 1.1 * tiles[0]  # the map grows no more
