"""Map consistency without ground truth: does every pass of the trajectory agree with the
earlier passes of the same place?

A broken SLAM run is one whose second visit of a place is registered against a different
copy of it than the first: a wing rotated against the corridor it hangs off, a loop closed a
metre off, walls drawn twice.  Each pass on its own is smooth (it was scan-matched scan to
scan), so a scan's likelihood against a map that contains its *own* neighbours says nothing.
The check therefore replays the scans at the trajectory's poses into one grid with a delay:
scan ``j`` enters the *old map* only once the robot has travelled ``exclude_travel_m`` beyond
it.  Every ``every``-th scan ``i`` is then compared with that old map - only places seen on an
earlier pass, never the scans just before ``i``:

1. the observation log-likelihood of the scan at its trajectory pose;
2. the best pose near it: an exhaustive search (``+-search_radius_m``, ``+-search_yaw_rad``;
   :func:`carslam.mapping.kernels.capture_search`) and the scan matcher's Gauss-Newton from
   there (:func:`carslam.mapping.kernels.match_particles`);
3. the endpoints at the trajectory pose that land in cells the old map observed (visited),
   and those that land in its free space (visited twice or more, no wall in the 3x3 cells).

A scan with at least ``min_overlap`` of its endpoints in cells the old map has observed is a
*revisit*; a revisit is *inconsistent* when its best match lies further than ``far_m`` /
``far_rad`` from its trajectory pose and explains the scan better by ``margin``
(log-likelihood per endpoint).  The fraction of its endpoints that fall where the old map saw
only free space (3. above) is reported; with ``max_conflict`` < 1 it makes a revisit
inconsistent too (off by default: on a good Intel run its 95th percentile is 0.28 - people,
doors, chair legs seen through).  The summary
(``carslam map`` and ``carslam replay`` write it into stats.json as ``"consistency"``) gives
the counts, the fraction of inconsistent revisits, the offsets' distribution and the worst
scans.  ``consistent`` is
``inconsistent_fraction <= max_inconsistent_fraction`` (see docs/evaluation.md for how the
threshold was validated against the relations of Intel and ACES).

Cost: one single-grid map update per scan and a search per checked scan; the number of
checked scans is capped (``max_checks``, spread evenly over the run), and so is the number
of scans waiting for the old map (``max_pending``: a robot that stands still does not grow
the check's memory).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.config import setting
from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import TileMaps
from carslam.mapping.scanmatch import (
    MatchResult,
    PreparedScan,
    ScanMatcher,
    limit_update_range,
    prepare_scan,
)
from carslam.sensor.types import LaserScan
from carslam.transform import between

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ConsistencyOptions:
    """Settings of :func:`check_consistency` (one default for every log)."""

    exclude_travel_m: float = setting(
        10.0, min=0.0, doc="a scan enters the old map once the robot has travelled this far"
    )
    max_pending: int = setting(
        2000, min=1, doc="at most this many scans wait for the old map (a robot standing still)"
    )
    every: int = setting(5, min=1, doc="check every n-th scan (at least)")
    beam_stride: int = setting(2, min=1, doc="the search scores every n-th endpoint")
    max_checks: int = setting(600, min=1, doc="at most this many checks, spread over the run")
    min_overlap: float = setting(
        0.4, min=0.0, max=1.0, doc="a revisit: this fraction of the endpoints is in the old map"
    )
    search_radius_m: float = setting(
        1.0, min=0.0, doc="search half-width, position (ACES's loops drift 0.5-1 m)"
    )
    search_step_m: float = setting(
        0.1, min=0.005, doc="search grid step, position (the matcher refines the best)"
    )
    search_yaw_rad: float = setting(0.07, min=0.0, doc="search half-width, heading")
    search_yaw_step_rad: float = setting(0.00875, min=1e-4, doc="search grid step, heading")
    far_m: float = setting(0.15, min=0.0, doc="a best match further than this is an offset")
    far_rad: float = setting(0.026, min=0.0, doc="a best match turned more than this (1.5 deg)")
    margin: float = setting(
        0.5, min=0.0, doc="the offset pose must beat the trajectory pose by this per endpoint"
    )
    max_conflict: float = setting(
        1.0,
        min=0.0,
        max=1.0,
        doc="inconsistent, too, when more endpoints than this fall where the old map is free"
        " (1 = reported only: a good Intel run has p95 0.28 - people, doors, chair legs)",
    )
    max_inconsistent_fraction: float = setting(
        0.05, min=0.0, max=1.0, doc="'consistent' when at most this fraction is inconsistent"
    )


@dataclass
class _Check:
    index: int
    matched_fraction: float
    conflict_fraction: float
    loglik_per_beam: float
    gain_per_beam: float
    offset_m: float
    offset_rad: float
    revisit: bool
    inconsistent: bool


class ConsistencyChecker:
    """Streaming form of :func:`check_consistency`: ``add(scan, pose)`` in trajectory order,
    then :meth:`summary`."""

    def __init__(
        self,
        config: SlamConfig,
        options: ConsistencyOptions | None = None,
        *,
        total_scans: int | None = None,
        update_range_m: float | None = None,
    ) -> None:
        self.config = config
        #: the old map is built with rays cut at this range (the filter's final map update
        #: range when its memory limit shortened it; None = the configuration's)
        self.update_range_m = update_range_m
        self.options = opt = options or ConsistencyOptions()
        self.matcher = ScanMatcher(config)
        self.maps = TileMaps(1, config.resolution_m, config.tile_cells)
        self.every = opt.every
        if total_scans is not None and total_scans > 0:
            self.every = max(opt.every, math.ceil(total_scans / opt.max_checks))
        #: scans not yet in the old map: (travel at the scan, prepared scan, pose)
        self._pending: deque[tuple[float, PreparedScan, FloatArray]] = deque()
        self._travel_m = 0.0
        self._last_xy: FloatArray | None = None
        self._count = 0
        self._in_map = 0
        self.checks: list[_Check] = []

    def add(self, scan: LaserScan, pose: FloatArray, index: int | None = None) -> None:
        """The next scan with its trajectory pose (robot base, map frame)."""
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        i = self._count if index is None else int(index)
        self._count += 1
        if not np.all(np.isfinite(pose)):
            return
        if self._last_xy is not None:
            self._travel_m += float(np.hypot(*(pose[:2] - self._last_xy)))
        self._last_xy = pose[:2].copy()
        prepared = prepare_scan(scan, self.config)
        opt = self.options
        while self._pending and (
            self._travel_m - self._pending[0][0] >= opt.exclude_travel_m
            or len(self._pending) >= opt.max_pending
        ):
            _, old, old_pose = self._pending.popleft()
            self._integrate(old, old_pose)
        if self._in_map and (self._count - 1) % self.every == 0:
            self._check(i, prepared, pose)
        self._pending.append((self._travel_m, prepared, pose))

    def _integrate(self, prepared: PreparedScan, pose: FloatArray) -> None:
        if prepared.ends.shape[0] == 0:
            return
        if self.update_range_m is not None and self.update_range_m < self.config.max_range_m:
            prepared = limit_update_range(prepared, self.update_range_m)
        reach = prepared.max_reach_m + 1.0
        self.maps.ensure_covers(
            pose[0] - reach, pose[1] - reach, pose[0] + reach, pose[1] + reach, 4.0
        )
        self.maps.integrate(pose[None, :].copy(), prepared.origin, prepared.ends, prepared.is_hit)
        self._in_map += 1

    def _check(self, index: int, prepared: PreparedScan, pose: FloatArray) -> None:
        opt = self.options
        k = prepared.points.shape[0]
        if k < self.config.match_min_beams:
            return
        reach = prepared.max_reach_m + 1.0 + opt.search_radius_m
        self.maps.ensure_covers(
            pose[0] - reach, pose[1] - reach, pose[0] + reach, pose[1] + reach, 4.0
        )
        maps = self.maps
        lik0, matched0 = kernels.pose_loglik(
            maps.tiles,
            maps.tables[0],
            maps.tx0,
            maps.ty0,
            maps.shift,
            pose,
            prepared.points,
            prepared.dirs,
            self.matcher.params,
        )
        found = np.zeros(3)
        stride = opt.beam_stride
        kernels.capture_search(
            maps.tiles,
            maps.tables[0],
            maps.tx0,
            maps.ty0,
            maps.shift,
            pose,
            np.ascontiguousarray(prepared.points[::stride]),
            np.ascontiguousarray(prepared.dirs[::stride]),
            self.matcher.params,
            opt.search_radius_m,
            opt.search_step_m,
            opt.search_yaw_rad,
            opt.search_yaw_step_rad,
            found,
        )
        result = MatchResult.empty(1)
        self.matcher.match(maps, 0, 1, found[None, :].copy(), prepared, result)
        lik1, matched1 = float(result.loglik[0]), int(result.matched[0])
        best = result.poses[0]
        if not (np.all(np.isfinite(best)) and lik1 >= float(lik0)):
            best, lik1, matched1 = pose, float(lik0), int(matched0)
        move = between(pose, best)
        offset_m = float(math.hypot(move[0], move[1]))
        offset_rad = float(abs(move[2]))
        matched_fraction = max(int(matched0), matched1) / k
        known, conflict = self._coverage(prepared, pose)
        revisit = known >= opt.min_overlap
        gain = (lik1 - float(lik0)) / k
        offset = (offset_m > opt.far_m or offset_rad > opt.far_rad) and gain > opt.margin
        inconsistent = revisit and (offset or conflict > opt.max_conflict)
        self.checks.append(
            _Check(
                index=index,
                matched_fraction=matched_fraction,
                conflict_fraction=conflict,
                loglik_per_beam=float(lik0) / k,
                gain_per_beam=gain,
                offset_m=offset_m,
                offset_rad=offset_rad,
                revisit=revisit,
                inconsistent=inconsistent,
            )
        )

    def _coverage(self, prepared: PreparedScan, pose: FloatArray) -> tuple[float, float]:
        """``(known, conflict)``: the fractions of the scan's endpoints (at ``pose``) that fall
        in cells the old map has observed, and that fall where the old map saw only free
        space - an observed cell (two visits or more) with no hit at all in its 3x3
        neighbourhood (not the matcher's fullness test: a wall seen at grazing angles keeps a
        hit ratio below it).
        A wall drawn twice, a rotated or shifted pass, puts endpoints where the earlier passes
        looked through; the search window does not limit this test."""
        maps = self.maps
        pts = prepared.points
        if pts.shape[0] == 0:
            return 0.0, 0.0
        c, s = math.cos(pose[2]), math.sin(pose[2])
        res = maps.res
        cx = np.floor((pose[0] + c * pts[:, 0] - s * pts[:, 1]) / res).astype(np.int64)
        cy = np.floor((pose[1] + s * pts[:, 0] + c * pts[:, 1]) / res).astype(np.int64)
        wall_near = np.zeros(cx.shape, dtype=bool)
        visits_here = np.zeros(cx.shape)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                h, v = self._lookup(cx + dx, cy + dy)
                wall_near |= h > 0.0
                if dx == 0 and dy == 0:
                    visits_here = v
        known = visits_here > 0.0
        conflict = (visits_here >= 2.0) & ~wall_near
        return float(known.mean()), float(conflict.mean())

    def _lookup(
        self, cx: npt.NDArray[np.int64], cy: npt.NDArray[np.int64]
    ) -> tuple[FloatArray, FloatArray]:
        """Hits and visits of the old map's cells ``(cx, cy)`` (0 where never observed)."""
        maps = self.maps
        table = maps.tables[0]
        shift = maps.shift
        mask = (1 << shift) - 1
        ti = (cy >> shift) - maps.ty0
        tj = (cx >> shift) - maps.tx0
        inside = (ti >= 0) & (tj >= 0) & (ti < table.shape[0]) & (tj < table.shape[1])
        tile = np.full(cx.shape, -1, dtype=np.int64)
        tile[inside] = table[ti[inside], tj[inside]]
        ok = tile >= 0
        h = np.zeros(cx.shape)
        v = np.zeros(cx.shape)
        t, r, q = tile[ok], cy[ok] & mask, cx[ok] & mask
        h[ok] = maps.tiles[t, kernels.HITS, r, q]
        v[ok] = maps.tiles[t, kernels.VISITS, r, q]
        return h, v

    def summary(self) -> dict[str, Any]:
        """The ``"consistency"`` block of stats.json."""
        opt = self.options
        revisits = [c for c in self.checks if c.revisit]
        bad = [c for c in revisits if c.inconsistent]
        frac = len(bad) / len(revisits) if revisits else 0.0

        def dist(values: list[float]) -> dict[str, float] | None:
            if not values:
                return None
            v = np.asarray(values)
            return {
                "median": float(np.median(v)),
                "p95": float(np.percentile(v, 95)),
                "max": float(v.max()),
            }

        worst = sorted(bad, key=lambda c: -(c.offset_m + c.offset_rad + c.conflict_fraction))[:10]
        return {
            "consistent": bool(frac <= opt.max_inconsistent_fraction),
            "inconsistent_fraction": frac,
            "checked_scans": len(self.checks),
            "revisits": len(revisits),
            "inconsistent": len(bad),
            "check_every": self.every,
            "offset_m": dist([c.offset_m for c in revisits]),
            "offset_deg": dist([math.degrees(c.offset_rad) for c in revisits]),
            "gain_per_beam": dist([c.gain_per_beam for c in revisits]),
            "conflict_fraction": dist([c.conflict_fraction for c in revisits]),
            "loglik_per_beam": dist([c.loglik_per_beam for c in revisits]),
            "worst": [
                {
                    "scan": c.index,
                    "offset_m": round(c.offset_m, 4),
                    "offset_deg": round(math.degrees(c.offset_rad), 3),
                    "gain_per_beam": round(c.gain_per_beam, 3),
                    "conflict_fraction": round(c.conflict_fraction, 3),
                }
                for c in worst
            ],
            "options": {
                "exclude_travel_m": opt.exclude_travel_m,
                "min_overlap": opt.min_overlap,
                "far_m": opt.far_m,
                "far_deg": math.degrees(opt.far_rad),
                "margin": opt.margin,
                "max_conflict": opt.max_conflict,
                "max_inconsistent_fraction": opt.max_inconsistent_fraction,
            },
        }


def check_consistency(
    scans: Iterable[tuple[LaserScan, FloatArray]],
    config: SlamConfig,
    options: ConsistencyOptions | None = None,
    *,
    total_scans: int | None = None,
    update_range_m: float | None = None,
) -> dict[str, Any]:
    """Check ``(scan, trajectory pose)`` pairs, in trajectory order; see the module docstring."""
    checker = ConsistencyChecker(
        config, options, total_scans=total_scans, update_range_m=update_range_m
    )
    for scan, pose in scans:
        checker.add(scan, pose)
    return checker.summary()
