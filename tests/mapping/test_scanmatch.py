"""The scan matcher recovers a known offset on a synthetic map; scan preparation rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import TileMaps
from carslam.mapping.scanmatch import MatchResult, ScanMatcher, prepare_scan
from carslam.sensor.types import BinStatus, LaserScan

from . import synth


def _mapped_room(cfg: SlamConfig) -> TileMaps:
    maps = TileMaps(1, cfg.resolution_m, cfg.tile_cells)
    maps.ensure_covers(-5, -4, 5, 4, 0.5)
    rng = np.random.default_rng(0)
    for pose in synth.drive(40, turn_rad=0.15):
        scan = synth.make_scan(synth.room_segments(), pose, noise_m=0.005, rng=rng)
        prep = prepare_scan(scan, cfg)
        maps.integrate(pose[None, :], prep.origin, prep.ends, prep.is_hit)
    return maps


@pytest.mark.parametrize(
    "offset", [(0.08, -0.05, 0.03), (-0.12, 0.04, -0.05), (0.02, 0.1, 0.0), (0.0, 0.0, 0.08)]
)
def test_recovers_known_offset(offset: tuple[float, float, float]) -> None:
    cfg = SlamConfig()
    maps = _mapped_room(cfg)
    matcher = ScanMatcher(cfg)
    truth = np.array([0.7, -0.4, 0.6])
    rng = np.random.default_rng(1)
    scan = synth.make_scan(synth.room_segments(), truth, noise_m=0.01, rng=rng)
    prep = prepare_scan(scan, cfg)
    out = MatchResult.empty(1)
    start = (truth + np.array(offset))[None, :]
    matcher.match(maps, 0, 1, start, prep, out)
    err = out.poses[0] - truth
    assert math.hypot(err[0], err[1]) < 0.01
    assert abs(err[2]) < math.radians(0.3)
    assert out.matched[0] > 0.8 * prep.points.shape[0]
    # the likelihood is higher at the match than at the start
    assert matcher.loglik(maps, 0, out.poses[0], prep) > matcher.loglik(maps, 0, start[0], prep)
    # the information matrix is symmetric positive definite
    info = out.info[0]
    np.testing.assert_allclose(info, info.T, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(info) > 0)


def test_prepare_scan_bin_rules() -> None:
    cfg = SlamConfig(max_range_m=10.0, no_return_clear_range_m=3.0, min_range_m=0.1)
    ranges = np.array([2.0, 15.0, 0.0, 0.0, 0.05, np.nan, 4.0])
    status = np.array(
        [BinStatus.HIT, BinStatus.HIT, BinStatus.NO_RETURN, BinStatus.MISSING, BinStatus.HIT,
         BinStatus.HIT, BinStatus.HIT],
        dtype=np.uint8,
    )  # fmt: skip
    scan = LaserScan(
        t_s=0.0, ranges_m=ranges, status=status, angle_min_rad=0.0,
        angle_increment_rad=0.1, mount=(0.2, 0.1, math.pi / 2),
    )  # fmt: skip
    prep = prepare_scan(scan, cfg)
    assert (prep.hits, prep.cleared, prep.missing, prep.rejected) == (2, 2, 1, 2)
    # ends: hit 2 m, far hit clipped to 10 m (free only), no-return cleared to 3 m, hit 4 m
    reach = np.hypot(prep.ends[:, 0] - 0.2, prep.ends[:, 1] - 0.1)
    np.testing.assert_allclose(reach, [2.0, 10.0, 3.0, 4.0])
    np.testing.assert_array_equal(prep.is_hit, [1, 0, 2, 1])  # hit, free, no return, hit
    # the mount's yaw turns the beams: bin 0 looks along +y of the base
    np.testing.assert_allclose(prep.ends[0], [0.2, 2.1], atol=1e-12)
    np.testing.assert_allclose(prep.origin, [0.2, 0.1])
    assert prep.points.shape == (2, 2)
    np.testing.assert_allclose(np.hypot(*prep.dirs.T), 1.0)


def test_no_return_clearing_can_be_disabled() -> None:
    cfg = SlamConfig(no_return_clear_range_m=0.0)
    scan = LaserScan(
        t_s=0.0, ranges_m=np.zeros(3), status=np.full(3, BinStatus.NO_RETURN, dtype=np.uint8),
        angle_min_rad=0.0, angle_increment_rad=0.1,
    )  # fmt: skip
    prep = prepare_scan(scan, cfg)
    assert prep.ends.shape == (0, 2) and prep.cleared == 0 and prep.max_reach_m == 0.0


def _wall_scan(status: BinStatus, n: int = 41) -> LaserScan:
    """Bins spread over +-20 deg towards a wall at x = 2.025 m (base at the origin, no mount)."""
    angles = np.linspace(-0.35, 0.35, n)
    ranges = 2.025 / np.cos(angles)  # the middle of a cell column
    return LaserScan(
        t_s=0.0, ranges_m=ranges, status=np.full(n, status, dtype=np.uint8),
        angle_min_rad=-0.35, angle_increment_rad=0.7 / (n - 1), mount=(0.0, 0.0, 0.0),
    )  # fmt: skip


@pytest.mark.parametrize("hits_first", [1, 5])
def test_no_returns_do_not_erase_a_wall(hits_first: int) -> None:
    """A wall hit N times survives M no-return beams through it; the space behind it stays
    unknown, the space in front is cleared (weakly)."""
    cfg = SlamConfig(no_return_clear_range_m=5.0)
    maps = TileMaps(1, cfg.resolution_m, cfg.tile_cells)
    maps.ensure_covers(-1, -2, 6, 2, 0.5)
    pose = np.zeros((1, 3))
    hit = prepare_scan(_wall_scan(BinStatus.HIT), cfg)
    for _ in range(hits_first):
        maps.integrate(pose, hit.origin, hit.ends, hit.is_hit)
    before, cx0, cy0 = maps.dense(0)
    before = before.copy()
    wall = before[..., kernels.HITS] > 0
    nr = prepare_scan(_wall_scan(BinStatus.NO_RETURN), cfg)
    assert np.all(nr.is_hit == kernels.BEAM_NO_RETURN)
    for _ in range(200):
        maps.integrate(pose, nr.origin, nr.ends, nr.is_hit)
    after, _, _ = maps.dense(0)
    occ = after[..., kernels.HITS] / np.maximum(after[..., kernels.VISITS], 1e-9)
    assert np.all(occ[wall] > cfg.occupied_threshold)  # every wall cell is still a wall
    np.testing.assert_array_equal(after[wall], before[wall])  # untouched
    x = (np.arange(after.shape[1]) + cx0 + 0.5) * cfg.resolution_m
    y = (np.arange(after.shape[0]) + cy0 + 0.5) * cfg.resolution_m
    # behind the wall (away from its two ends, where a beam may pass beside the last hit cell)
    behind = (x[None, :] > 2.1) & (np.abs(y[:, None]) < 0.6)
    assert after[..., kernels.VISITS][behind].max() == 0.0
    # in front of it, along the middle beam, every cell was cleared by each no-return (weakly)
    row0 = (np.arange(after.shape[0]) + cy0 == 0)[:, None]  # the cells with y in [0, res)
    front = (x[None, :] > 0.3) & (x[None, :] < 1.8) & row0
    gained = (after - before)[..., kernels.VISITS][front]
    assert gained.size > 20
    assert np.all(gained >= 200 * kernels.NO_RETURN_VISIT)
    assert np.all(gained % (200 * kernels.NO_RETURN_VISIT) == 0.0)
    # the same beams at full strength (free space only, as a far hit) would erase the wall
    free = np.zeros_like(nr.is_hit)
    for _ in range(200):
        maps.integrate(pose, nr.origin, nr.ends, free)
    erased, _, _ = maps.dense(0)
    occ = erased[..., kernels.HITS] / np.maximum(erased[..., kernels.VISITS], 1e-9)
    assert np.all(occ[wall] < 0.1)


def test_capture_search_finds_a_pose_beyond_the_matchers_reach() -> None:
    """0.6 m and 3 deg off: Gauss-Newton alone stays off; the loop-closure search's best
    pose, matched again, is on the truth."""
    cfg = SlamConfig()
    maps = _mapped_room(cfg)
    matcher = ScanMatcher(cfg)
    truth = np.array([0.7, -0.4, 0.6])
    rng = np.random.default_rng(2)
    prep = prepare_scan(synth.make_scan(synth.room_segments(), truth, noise_m=0.01, rng=rng), cfg)
    start = truth + np.array([0.6, -0.35, math.radians(3.0)])
    local = MatchResult.empty(1)
    matcher.match(maps, 0, 1, start[None, :], prep, local)
    assert math.hypot(*(local.poses[0, :2] - truth[:2])) > 0.2
    found, lik = matcher.capture(maps, 0, local.poses[0], prep)
    assert lik > matcher.loglik(maps, 0, local.poses[0], prep) / 4  # (scored on 1/4 of points)
    assert math.hypot(*(found[:2] - truth[:2])) < 0.1
    again = MatchResult.empty(1)
    matcher.match(maps, 0, 1, found[None, :], prep, again)
    assert math.hypot(*(again.poses[0, :2] - truth[:2])) < 0.01
    assert abs(again.poses[0, 2] - truth[2]) < math.radians(0.3)
    assert again.loglik[0] > local.loglik[0]
