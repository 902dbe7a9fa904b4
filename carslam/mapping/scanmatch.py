"""Scan preparation and the scan matcher's Python face.

:func:`prepare_scan` turns a :class:`~carslam.sensor.types.LaserScan` into what the kernels
need, in the robot *base* frame (the scan's ``mount`` is applied here):

- ``ends``/``is_hit`` for the map update: a ``HIT`` within ``[min_range_m, max_range_m]``
  marks its end cell; a ``HIT`` beyond ``max_range_m`` only clears free space up to
  ``max_range_m`` (GMapping's ``maxUrange``); a ``NO_RETURN`` bin clears free space up to
  ``no_return_clear_range_m`` and adds no evidence of occupancy - weakly (a quarter of a real
  beam's visit) and never through a cell the particle's grid holds as a wall, since the
  RPLIDAR also drops ~1 % of bins at random whatever is in front of them; a ``MISSING`` bin
  is ignored completely.  A ``HIT`` whose range is not finite or below ``min_range_m`` is
  dropped and counted in :attr:`PreparedScan.rejected`.
- ``points``/``dirs`` for matching: the usable hits (every ``match_beam_skip + 1``-th) and their
  unit beam directions.

:class:`ScanMatcher` knows grids (rows of a :class:`~carslam.mapping.grid.TileMaps` table
stack) and a prepared scan, never particles; the algorithm is described in
:mod:`carslam.mapping.kernels`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import TileMaps
from carslam.sensor.types import BinStatus, LaserScan

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class PreparedScan:
    """A scan in the base frame, ready for the kernels."""

    origin: FloatArray  #: (2,) laser position in the base frame
    ends: FloatArray  #: (n, 2) beam ends for the map update
    #: (n,) beam codes: kernels.BEAM_HIT (end cell hit), BEAM_FREE (free space only),
    #: BEAM_NO_RETURN (weak clearing that stops at the grid's walls)
    is_hit: npt.NDArray[np.uint8]
    points: FloatArray  #: (k, 2) endpoints used for matching
    dirs: FloatArray  #: (k, 2) unit beam directions of ``points``
    hits: int  #: usable hits
    cleared: int  #: beams that only clear free space (no return, or beyond max range)
    missing: int  #: MISSING bins (ignored)
    rejected: int  #: HIT bins with a non-finite or too small range (ignored, counted)
    max_reach_m: float  #: furthest beam end from the base origin


def limit_update_range(prepared: PreparedScan, range_m: float) -> PreparedScan:
    """``prepared`` with every map-update ray cut at ``range_m`` from the laser: a longer beam
    becomes free space up to there (a hit beyond it is not marked; a no-return keeps its weak
    clearing); the endpoints used for matching are unchanged.  The same object if no ray is
    that long.  This bounds what one scan can add to the map (GMapping's ``maxUrange``)."""
    d = prepared.ends - prepared.origin
    length = np.hypot(d[:, 0], d[:, 1])
    long = length > range_m
    if not long.any():
        return prepared
    ends = prepared.ends.copy()
    ends[long] = prepared.origin + d[long] * (range_m / length[long])[:, None]
    is_hit = prepared.is_hit.copy()
    is_hit[long & (is_hit == kernels.BEAM_HIT)] = kernels.BEAM_FREE
    reach = float(np.max(np.hypot(ends[:, 0], ends[:, 1])))
    return dataclasses.replace(
        prepared, ends=np.ascontiguousarray(ends), is_hit=is_hit, max_reach_m=reach
    )


def prepare_scan(scan: LaserScan, config: SlamConfig) -> PreparedScan:
    """Convert ``scan`` for the kernels; see the module docstring for the bin rules."""
    ranges = np.asarray(scan.ranges_m, dtype=np.float64)
    status = np.asarray(scan.status)
    angles = scan.angles_rad()
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(ranges)
        is_hit_bin = status == BinStatus.HIT
        bad = is_hit_bin & (~finite | (ranges < config.min_range_m))
        hit = is_hit_bin & ~bad & (ranges <= config.max_range_m)
        far = is_hit_bin & ~bad & (ranges > config.max_range_m)
    clear_no_return = status == BinStatus.NO_RETURN
    if config.no_return_clear_range_m <= 0.0:
        clear_no_return = np.zeros_like(clear_no_return)
    use = hit | far | clear_no_return
    r = np.where(hit, ranges, 0.0)
    r = np.where(far, config.max_range_m, r)
    r = np.where(clear_no_return, config.no_return_clear_range_m, r)
    mx, my, myaw = (float(v) for v in scan.mount)
    a = angles[use] + myaw
    rr = r[use]
    ends = np.empty((rr.shape[0], 2))
    ends[:, 0] = mx + rr * np.cos(a)
    ends[:, 1] = my + rr * np.sin(a)
    code = np.where(hit, kernels.BEAM_HIT, kernels.BEAM_FREE)
    code = np.where(clear_no_return, kernels.BEAM_NO_RETURN, code)
    is_hit = code[use].astype(np.uint8)

    sel = np.flatnonzero(is_hit == kernels.BEAM_HIT)[:: config.match_beam_skip + 1]
    points = np.ascontiguousarray(ends[sel])
    dirs = np.empty_like(points)
    dirs[:, 0] = np.cos(a[sel])
    dirs[:, 1] = np.sin(a[sel])
    reach = float(np.max(np.hypot(ends[:, 0], ends[:, 1]))) if ends.shape[0] else 0.0
    return PreparedScan(
        origin=np.array([mx, my]),
        ends=np.ascontiguousarray(ends),
        is_hit=is_hit,
        points=points,
        dirs=np.ascontiguousarray(dirs),
        hits=int(hit.sum()),
        cleared=int(far.sum() + clear_no_return.sum()),
        missing=int((status == BinStatus.MISSING).sum()),
        rejected=int(bad.sum() + (~np.isin(status, list(BinStatus))).sum()),
        max_reach_m=reach,
    )


def matcher_params(config: SlamConfig) -> FloatArray:
    """The parameter vector of :func:`carslam.mapping.kernels.match_particles`."""
    p = np.zeros(kernels.N_PARAMS)
    p[kernels.P_RES] = config.resolution_m
    p[kernels.P_COARSE_RADIUS] = max(
        1, min(3, math.ceil(config.match_coarse_sigma_m / config.resolution_m))
    )
    p[kernels.P_COARSE_SIGMA] = config.match_coarse_sigma_m
    p[kernels.P_FINE_SIGMA] = config.match_sigma_m
    p[kernels.P_ITERATIONS] = config.match_iterations
    p[kernels.P_FULLNESS] = 0.1  # GMapping's fullnessThreshold
    p[kernels.P_LIK_SIGMA] = config.likelihood_sigma_m
    p[kernels.P_LIK_NULL] = config.likelihood_null_m
    p[kernels.P_MAX_STEP_XY] = 0.1
    p[kernels.P_MAX_STEP_YAW] = 0.05
    p[kernels.P_COARSE_TOL] = config.match_coarse_tolerance
    p[kernels.P_FINE_TOL] = config.match_tolerance
    p[kernels.P_COARSE_STRIDE] = config.match_coarse_stride
    p[kernels.P_COARSE_ITERATIONS] = config.match_coarse_iterations
    p[kernels.P_COARSE_TRIGGER] = config.match_coarse_trigger
    p[kernels.P_COARSE_LINES] = float(config.match_coarse_residual == "line")
    p[kernels.P_FINE_LINES] = float(config.match_residual == "line")
    p[kernels.P_PRIOR_XY] = 1.0 / config.match_prior_xy_m**2 if config.match_prior_xy_m > 0 else 0.0
    p[kernels.P_PRIOR_YAW] = (
        1.0 / config.match_prior_yaw_rad**2 if config.match_prior_yaw_rad > 0 else 0.0
    )
    return p


@dataclass
class MatchResult:
    """Per-grid results of one matching round (arrays indexed like the table stack)."""

    poses: FloatArray  #: (n, 3) the matched poses
    info: FloatArray  #: (n, 3, 3) information of the fine fit
    loglik: FloatArray  #: (n,) observation log-likelihood at the matched pose
    matched: npt.NDArray[np.int64]  #: (n,) endpoints with a wall nearby

    @classmethod
    def empty(cls, n: int) -> MatchResult:
        return cls(
            poses=np.zeros((n, 3)),
            info=np.zeros((n, 3, 3)),
            loglik=np.zeros(n),
            matched=np.zeros(n, dtype=np.int64),
        )


class ScanMatcher:
    """Matches a prepared scan against grids of a :class:`TileMaps`."""

    def __init__(self, config: SlamConfig) -> None:
        self.params = matcher_params(config)
        self.config = config

    def match(
        self,
        maps: TileMaps,
        lo: int,
        hi: int,
        start_poses: FloatArray,
        scan: PreparedScan,
        out: MatchResult,
    ) -> None:
        """Match grids ``lo..hi-1`` (from ``start_poses``); results go into ``out``.

        Releases the GIL: disjoint ranges may run on different threads.
        """
        kernels.match_particles(
            maps.tiles,
            maps.tables,
            maps.tx0,
            maps.ty0,
            maps.shift,
            lo,
            hi,
            start_poses,
            scan.points,
            scan.dirs,
            self.params,
            out.poses,
            out.info,
            out.loglik,
            out.matched,
        )

    def loglik(self, maps: TileMaps, row: int, pose: FloatArray, scan: PreparedScan) -> float:
        """Observation log-likelihood of the scan at ``pose`` in grid ``row``."""
        lik, _ = kernels.pose_loglik(
            maps.tiles,
            maps.tables[row],
            maps.tx0,
            maps.ty0,
            maps.shift,
            np.asarray(pose, dtype=np.float64),
            scan.points,
            scan.dirs,
            self.params,
        )
        return float(lik)

    def information(
        self, maps: TileMaps, row: int, pose: FloatArray, scan: PreparedScan
    ) -> tuple[FloatArray, int]:
        """The point-to-line information (3x3, map frame) of the scan at ``pose`` in grid
        ``row`` and the endpoints with a wall nearby (:func:`kernels.match_information`)."""
        out = np.zeros((3, 3))
        used = kernels.match_information(
            maps.tiles,
            maps.tables[row],
            maps.tx0,
            maps.ty0,
            maps.shift,
            np.asarray(pose, dtype=np.float64),
            scan.points,
            scan.dirs,
            self.params,
            out,
        )
        return out, int(used)

    def capture(
        self, maps: TileMaps, row: int, pose: FloatArray, scan: PreparedScan
    ) -> tuple[FloatArray, float]:
        """The best pose on the loop-closure search grid around ``pose`` in grid ``row`` (every
        ``loop_search_beam_stride``-th endpoint; see :func:`kernels.capture_search`) and its
        log-likelihood on those endpoints."""
        cfg = self.config
        stride = cfg.loop_search_beam_stride
        out = np.zeros(3)
        lik = kernels.capture_search(
            maps.tiles,
            maps.tables[row],
            maps.tx0,
            maps.ty0,
            maps.shift,
            np.asarray(pose, dtype=np.float64),
            np.ascontiguousarray(scan.points[::stride]),
            np.ascontiguousarray(scan.dirs[::stride]),
            self.params,
            cfg.loop_search_radius_m,
            cfg.loop_search_step_m,
            cfg.loop_search_yaw_rad,
            cfg.loop_search_yaw_step_rad,
            out,
        )
        return out, float(lik)
