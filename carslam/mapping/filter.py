"""The Rao-Blackwellized particle filter (GMapping-class SLAM).

G. Grisetti, C. Stachniss, W. Burgard, "Improved techniques for grid mapping with
Rao-Blackwellized particle filters", IEEE Transactions on Robotics 23(1):34-46, 2007.

Each particle carries a pose, a log weight, a grid (copy-on-write tiles,
:mod:`carslam.mapping.grid`) and a node in the trajectory tree (:mod:`carslam.mapping.tree`).
:meth:`SlamFilter.process` takes a scan with the odometry pose at its time and, once the robot
has moved ``linear_update_m`` / turned ``angular_update_rad`` (or ``temporal_update_s`` has
passed; with all thresholds 0 every scan is processed), runs one filter step:

1. predict: draw each particle's start pose from GMapping's odometry motion model
   (:mod:`carslam.mapping.motion`);
2. improved proposal: scan-match each particle's start pose against its *own* grid
   (:mod:`carslam.mapping.kernels`), giving the mode of ``p(z | x, m)``; the proposal is the
   Gaussian product of the match (its Gauss-Newton information divided by
   ``likelihood_gain``) and the motion prior; the new pose is its mean, or a draw from it with
   ``proposal_sampling``.  A failed match (too few matched beams, or too far from the motion
   prior) falls back to the motion sample, as in GMapping;
   Every ``loop_search_every`` processed scans the most probable particle's scan is also
   searched exhaustively over +-1.6 m and +-4 deg (the defaults) of its own grid
   (:func:`carslam.mapping.kernels.capture_search`); a clearly better match there is a loop
   closure beyond the matcher's capture range, and every particle is moved by that one rigid
   correction before the matching is repeated (:meth:`SlamFilter._loop_closure`);
3. weight: ``log w += log p(z | x, m) / likelihood_gain - d_M^2 / 2`` with ``d_M`` the
   Mahalanobis distance of the pose from the motion prediction;
4. selective resampling: low-variance, when ``Neff < resample_threshold * N``; the particle
   count for the new set comes from the CPU budget (:mod:`carslam.mapping.budget`);
5. update the grids: ray-trace the scan into each particle's grid at its new pose (copies
   that resampling made of one particle, at the same pose, are integrated once and share
   the result).

All random numbers come from one ``np.random.Generator(seed)`` and are drawn before any kernel
runs, so a run is reproducible, with or without kernel threads.  With a budget above one core
(or ``threads > 1``) the per-particle matching runs on a thread pool (the kernels release the
GIL); the map update stays on the calling thread because it allocates tiles.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.mapping.budget import ParticleBudget
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import OccupancyGrid, TileMaps
from carslam.mapping.motion import MotionModel, fraction
from carslam.mapping.resample import low_variance, neff, normalized
from carslam.mapping.scanmatch import MatchResult, PreparedScan, ScanMatcher, prepare_scan
from carslam.mapping.tree import TrajectoryTree
from carslam.sensor.types import LaserScan, OdometryPose
from carslam.transform import between, compose, wrap

FloatArray = npt.NDArray[np.float64]

#: what a processed scan's loop-closure search did (``SlamFilter.diagnostics()["loop_event"]``,
#: the ``loop`` column of ``carslam map``'s ``scans.csv``)
LOOP_NONE = 0  #: no search at this scan
LOOP_SEARCHED = 1  #: searched: the best particle's match is (near) the best pose
LOOP_FEW_BEAMS = 2  #: not searched: the best particle matched too few endpoints
LOOP_FEWER_MATCHED = 3  #: rejected: the search's match explains fewer endpoints
LOOP_MARGIN = 4  #: rejected: the search's match is not better by ``loop_search_margin``
LOOP_CANDIDATE = 5  #: a candidate, waiting for confirmation
LOOP_ACCEPTED = 6  #: confirmed: a loop closure was taken
LOOP_EVENTS = (
    "none",
    "searched",
    "few_beams",
    "fewer_matched",
    "margin",
    "candidate",
    "accepted",
)
#: how many loop-closure candidates ``SlamFilter.loop_log`` keeps (all are counted)
LOOP_LOG_MAX = 500


@dataclass(frozen=True, eq=False)
class SlamUpdate:
    """What one :meth:`SlamFilter.process` call did."""

    processed: bool  #: the scan went through a filter step (else only the pose was predicted)
    pose: FloatArray  #: (x, y, yaw) of the robot base in the map frame (best particle)
    n_particles: int
    neff: float
    resampled: bool
    cpu_s: float  #: CPU time of this call (all threads)


class SlamFilter:
    """GMapping-class Rao-Blackwellized particle filter; see the module docstring."""

    def __init__(self, config: SlamConfig, *, seed: int) -> None:
        self.config = config
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.motion = MotionModel(config.srr, config.srt, config.str, config.stt)
        self.matcher = ScanMatcher(config)
        self.budget = ParticleBudget(
            config.cpu_budget_cores,
            config.scan_rate_hz,
            config.particles_min,
            config.particles_max,
            config.particles,
        )
        n = self.budget.n_initial if self.budget.enabled else config.particles
        self.maps = TileMaps(n, config.resolution_m, config.tile_cells)
        self.tree = TrajectoryTree()
        self.poses = np.zeros((n, 3))
        self.log_weights = np.zeros(n)
        self._neff = float(n)
        self._floor = np.array(
            [config.motion_floor_xy_m, config.motion_floor_xy_m, config.motion_floor_yaw_rad]
        )
        self._last_odom: FloatArray | None = None  # odometry at the previous call
        self._proc_odom = np.zeros(3)  # odometry at the last processed scan
        self._proc_t_s = 0.0
        self._travel_m = 0.0
        self._turn_rad = 0.0
        self._since_search = 0  # processed scans since the last loop-closure search
        #: the corrections of the last consecutive searches that found a loop closure
        self._lc_candidates: list[FloatArray] = []
        #: (source_index of the scan, correction) of every loop closure taken
        self._closures: list[tuple[int, FloatArray]] = []
        #: what the last loop-closure search did (LOOP_EVENTS), for the per-scan diagnostics
        self._loop_event = LOOP_NONE
        self._scan_index = 0
        #: the last processed scan's diagnostics (see :meth:`diagnostics`)
        self._diag: dict[str, float] = {}
        #: the loop-closure candidates and closures so far (scan, event, correction, gain)
        self.loop_log: list[dict[str, Any]] = []
        #: the map memory limit in tiles (0 = none) and the particle count it allows now
        self._memory_limit_tiles = int(config.map_memory_mb * 2**20 / self.maps.tile_bytes)
        self._memory_cap = 0  # 0 = no cap
        self._memory_peak_tiles = 0
        self._copy_tiles = 0.0  # tiles one particle's map update copies (decaying maximum)
        threads = config.threads or max(1, math.ceil(config.cpu_budget_cores))
        self.threads = int(max(1, min(threads, os.cpu_count() or 1)))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._counters: dict[str, float] = {
            "scans": 0,
            "processed": 0,
            "resamplings": 0,
            "match_failures": 0,
            "match_failures_few_beams": 0,
            "match_failures_far": 0,
            "match_retries": 0,
            "motion_outliers": 0,
            "loop_searches": 0,
            "loop_candidates": 0,
            "loop_closures": 0,
            "loop_rejected_few_beams": 0,
            "loop_rejected_no_move": 0,
            "loop_rejected_fewer_matched": 0,
            "loop_rejected_margin": 0,
            "loop_chains_broken": 0,
            "memory_cuts": 0,
            "memory_resamplings": 0,
            "memory_over_limit": 0,
            "cpu_s_total": 0.0,
            "cpu_s_processed": 0.0,
            "beams_rejected": 0,
            "beams_missing": 0,
            "scans_without_hits": 0,
            "odometry_rejected": 0,
        }

    # -- public API ------------------------------------------------------------------------

    @property
    def n_particles(self) -> int:
        return int(self.poses.shape[0])

    def best_index(self) -> int:
        return int(np.argmax(self.log_weights))

    def process(
        self,
        scan: LaserScan,
        odom: OdometryPose,
        on_pose: Callable[[FloatArray], None] | None = None,
    ) -> SlamUpdate:
        """Feed one scan with the odometry pose at its time; see the module docstring.

        The pose reported for a processed scan is the most probable particle's once the scan's
        weights are in (before resampling and the map update).

        ``on_pose``, if given, is called once per processed scan on the calling thread, as
        early as possible, for a live consumer (the daemon's scan-to-pose latency): the
        particle that was the most probable *before* this scan is matched first, on its own,
        and its new pose (its proposal mean, or draw) is reported at once; then the whole set
        is matched and weighted as usual, so the filter's result is exactly what it is without
        ``on_pose``.  The early pose therefore costs one particle's match instead of all of
        them, whatever the particle count; it differs from the returned pose only when this
        scan's weights make another particle the most probable.  With one particle, or a scan
        too sparse to match, ``on_pose`` gets the returned pose before the map update.
        """
        cpu0 = time.thread_time()
        self._counters["scans"] += 1
        odom_xyz = odom.as_array()
        if not np.all(np.isfinite(odom_xyz)):
            # a broken odometry sample is counted and the scan is not used
            self._counters["odometry_rejected"] += 1
            pose = self.poses[self.best_index()].copy()
            return self._finish(cpu0, 0.0, processed=False, pose=pose, resampled=False)
        if self._last_odom is None:
            extra = self._first_scan(scan, odom_xyz)
            self._last_odom = odom_xyz
            return self._finish(
                cpu0, extra, processed=True, pose=self.poses[0].copy(), resampled=False
            )
        step = between(self._last_odom, odom_xyz)
        self._last_odom = odom_xyz
        self._travel_m += float(np.hypot(step[0], step[1]))
        self._turn_rad += abs(float(step[2]))
        delta = between(self._proc_odom, odom_xyz)
        if not self._should_process(scan.t_s):
            pose = compose(self.poses[self.best_index()], delta)
            return self._finish(cpu0, 0.0, processed=False, pose=pose, resampled=False)
        extra, resampled, pose = self._step(scan, odom_xyz, delta, on_pose)
        return self._finish(cpu0, extra, processed=True, pose=pose, resampled=resampled)

    def best_trajectory(self) -> list[tuple[int, FloatArray]]:
        """(scan.source_index, pose) of every processed scan on the best particle's ancestry.

        A loop closure moves every particle by one rigid correction; the poses before it stay
        where they were, so the path jumps there.  With ``loop_closure_spread_scans`` = K the
        correction is spread over the K processed scans before the closure instead
        (:func:`spread_closures`), as a pose graph would distribute it along the path.
        """
        if len(self.tree) == 0:
            return []
        path = self.tree.path(self.best_index())
        return spread_closures(path, self._closures, self.config.loop_closure_spread_scans)

    def trajectory(self) -> list[tuple[int, FloatArray]]:
        """Alias of :meth:`best_trajectory` (the name docs/architecture.md uses)."""
        return self.best_trajectory()

    def best_map(self) -> OccupancyGrid:
        """The best particle's grid, cropped to the observed cells."""
        return self.maps.occupancy_grid(self.best_index(), self.config.occupied_threshold)

    def stats(self) -> dict[str, Any]:
        """Counters and cost figures (JSON-friendly)."""
        c = self._counters
        out: dict[str, Any] = {k: (int(v) if isinstance(v, int) else v) for k, v in c.items()}
        out.update(
            particles=self.n_particles,
            particles_chosen=self.budget.choose() if self.budget.enabled else self.n_particles,
            neff=self._neff,
            threads=self.threads,
            cpu_s_per_processed_scan=(c["cpu_s_processed"] / c["processed"])
            if c["processed"]
            else 0.0,
            map_tiles_in_use=self.maps.tiles_in_use,
            map_tile_capacity=self.maps.capacity,
            map_bytes=int(self.maps.tiles.nbytes + self.maps.tables.nbytes),
            map_bytes_in_use=self.maps.bytes_in_use(),
            tree_nodes=self.tree.nodes,
            map_tiles_peak=self._memory_peak_tiles,
            map_memory_limit_tiles=self._memory_limit_tiles,
            particles_memory_cap=self._memory_cap,
        )
        out.update(self.budget.stats())
        return out

    @property
    def cpu_budget_cores(self) -> float:
        """The CPU budget in force, cores (0 = no budget: the configured particle count)."""
        return self.budget.cores

    def set_cpu_budget(self, cores: float) -> float | None:
        """Give the next scans ``cores`` of CPU instead of ``[slam] cpu_budget_cores``.

        Only with a budget (``cpu_budget_cores > 0``); returns the budget now in force, or
        None without one.  Safe from another thread: the filter reads the value once per scan.
        """
        if not self.budget.enabled:
            return None
        self.budget.cores = float(cores)
        return self.budget.cores

    def close(self) -> None:
        """Stop the kernel threads (if any)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> SlamFilter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- steps -----------------------------------------------------------------------------

    def _finish(
        self, cpu0: float, extra_cpu_s: float, *, processed: bool, pose: FloatArray, resampled: bool
    ) -> SlamUpdate:
        cpu = time.thread_time() - cpu0 + extra_cpu_s
        self._counters["cpu_s_total"] += cpu
        if processed:
            self._counters["cpu_s_processed"] += cpu
        self.budget.record(cpu, self.n_particles, processed)
        return SlamUpdate(
            processed=processed,
            pose=pose,
            n_particles=self.n_particles,
            neff=self._neff,
            resampled=resampled,
            cpu_s=cpu,
        )

    def _should_process(self, t_s: float) -> bool:
        cfg = self.config
        if cfg.linear_update_m <= 0.0 and cfg.angular_update_rad <= 0.0:
            return True
        if cfg.linear_update_m > 0.0 and self._travel_m >= cfg.linear_update_m:
            return True
        if cfg.angular_update_rad > 0.0 and self._turn_rad >= cfg.angular_update_rad:
            return True
        return cfg.temporal_update_s >= 0.0 and abs(t_s - self._proc_t_s) >= cfg.temporal_update_s

    def _prepare(self, scan: LaserScan) -> PreparedScan:
        prepared = prepare_scan(scan, self.config)
        self._counters["beams_rejected"] += prepared.rejected
        self._counters["beams_missing"] += prepared.missing
        return prepared

    def _first_scan(self, scan: LaserScan, odom_xyz: FloatArray) -> float:
        """The map frame is the odometry frame at the first scan; every particle starts there."""
        prepared = self._prepare(scan)
        self.poses[:] = odom_xyz
        self._cover(self.poses, prepared)
        self.maps.integrate(
            self.poses[:1],
            prepared.origin,
            prepared.ends,
            prepared.is_hit,
            rows=np.zeros(1, np.int64),
        )
        self.maps.share_from(0)
        # one scan's tiles: what a particle's private copy of them will cost at the next step
        self._copy_tiles = float(self.maps.tiles_in_use)
        self._memory_peak_tiles = self.maps.tiles_in_use
        self._mark_processed(scan.t_s, odom_xyz)
        self.tree.add(scan.source_index, np.full(self.n_particles, -1), self.poses)
        return 0.0

    def _mark_processed(self, t_s: float, odom_xyz: FloatArray) -> None:
        self._proc_odom = odom_xyz
        self._proc_t_s = t_s
        self._travel_m = 0.0
        self._turn_rad = 0.0
        self._counters["processed"] += 1

    def _cover(self, poses: FloatArray, prepared: PreparedScan) -> None:
        reach = prepared.max_reach_m + 1.0
        self.maps.ensure_covers(
            float(poses[:, 0].min()) - reach,
            float(poses[:, 1].min()) - reach,
            float(poses[:, 0].max()) + reach,
            float(poses[:, 1].max()) + reach,
            self.config.map_margin_m,
        )

    def _step(
        self,
        scan: LaserScan,
        odom_xyz: FloatArray,
        delta: FloatArray,
        on_pose: Callable[[FloatArray], None] | None,
    ) -> tuple[float, bool, FloatArray]:
        cfg = self.config
        n = self.n_particles
        prepared = self._prepare(scan)
        self._scan_index = scan.source_index
        self._loop_event = LOOP_NONE
        retries0 = self._counters["match_retries"]
        # every random number of this step, drawn before any kernel runs
        motion_noise = self.rng.standard_normal((n, 3))
        proposal_noise = self.rng.standard_normal((n, 3))
        prior_mean = self.motion.predict(self.poses, delta)
        starts = self.motion.sample(self.poses, delta, motion_noise)
        self._cover(np.vstack([starts, prior_mean]), prepared)

        extra_cpu = 0.0
        result = MatchResult.empty(n)
        if prepared.points.shape[0] >= cfg.match_min_beams:
            if on_pose is not None and n > 1:
                on_pose(self._lead_pose(starts, prior_mean, delta, proposal_noise, prepared))
                on_pose = None
            extra_cpu = self._match_all(starts, prepared, result)
            self._retry_lost(starts, prepared, result)
            shift = self._loop_closure(starts, prepared, result)
            if shift is not None:
                self._closures.append((scan.source_index, shift))
                # every particle moves by the same rigid correction (weights unchanged), and
                # is matched again from there
                self.poses = compose(shift, self.poses)
                prior_mean = compose(shift, prior_mean)
                starts = compose(shift, starts)
                extra_cpu += self._match_all(starts, prepared, result)
                self._retry_lost(starts, prepared, result)
            new_poses, log_eta = self._proposal(
                starts, prior_mean, delta, result, proposal_noise, prepared
            )
        else:
            self._counters["scans_without_hits"] += 1
            new_poses, log_eta = starts, np.zeros(n)
        self.poses = new_poses
        self.log_weights = self.log_weights + log_eta
        self.log_weights -= self.log_weights.max()
        weights = normalized(self.log_weights)
        self._neff = neff(weights)
        best = int(np.argmax(self.log_weights))
        best_pose = self.poses[best].copy()
        if on_pose is not None:
            on_pose(best_pose)
        self._diag = self._step_diagnostics(
            weights, best, result, prepared, self._counters["match_retries"] - retries0
        )

        parents = np.arange(n, dtype=np.int64)
        resampled = False
        over_memory = 0 < self._memory_plan(n) < n
        if self._neff < cfg.resample_threshold * n or over_memory:
            n_new = self.budget.choose() if self.budget.enabled else cfg.particles
            if self._memory_cap:
                n_new = min(n_new, self._memory_cap)
            if over_memory and not self._neff < cfg.resample_threshold * n:
                self._counters["memory_resamplings"] += 1
            parents = low_variance(weights, n_new, self.rng)
            self.poses = self.poses[parents]
            self.log_weights = np.zeros(n_new)
            self.maps.reindex(parents)
            self._counters["resamplings"] += 1
            resampled = True
            self._neff = float(n_new)
        before = self.maps.tiles_in_use
        integrated = self._integrate(prepared, parents if resampled else None)
        self._memory_account(before, integrated)
        self._mark_processed(scan.t_s, odom_xyz)
        self.tree.add(scan.source_index, parents, self.poses)
        self.tree.prune()
        return extra_cpu, resampled, best_pose

    def _memory_plan(self, n: int) -> int:
        """The particle count the maps' memory allows for this step (0 = no limit needed).

        ``map_memory_mb`` bounds the tiles in use: the map the particles share plus the
        private copies that each integrated particle makes of the tiles its scan touches
        (copy on write).  Only the copies scale with the count, so before the map update
        the filter predicts ``in use + N x copies per particle`` (1.5 x the copies of the
        recent steps, a decaying maximum); if that would pass 90 % of the limit it resamples now to
        the count that fits under the model ``shared + N x copies`` (``memory_cuts``; the
        resampling is counted in ``memory_resamplings`` when Neff alone would not have
        triggered it).  The cap is lifted by a quarter per step while the prediction
        stays below 60 %.  A shared map alone above the limit cannot be helped by fewer
        particles: the count goes to 1 and each such step is counted
        (``memory_over_limit``).
        """
        limit = self._memory_limit_tiles
        if limit <= 0:
            return 0
        # the copies vary from step to step (a turn, an open door): half again as a margin
        est = 1.5 * max(self._copy_tiles, 1.0)
        used = self.maps.tiles_in_use
        cap = self._memory_cap
        if used + n * est <= 0.9 * limit:
            if cap and used + 1.25 * cap * est < 0.6 * limit:
                grown = math.ceil(1.25 * cap)
                self._memory_cap = 0 if grown >= self.config.particles else grown
            return self._memory_cap
        shared = int(np.count_nonzero(self.maps.tables[self.best_index()] >= 0))
        if shared + est > limit:
            self._counters["memory_over_limit"] += 1
        fit = int(min(max(math.floor((0.9 * limit - shared) / est), 1), n))
        if fit < n:
            self._counters["memory_cuts"] += 1
        self._memory_cap = min(fit, cap or fit)
        return self._memory_cap

    def _memory_account(self, before: int, integrated: int) -> None:
        """After a map update of ``integrated`` particles: the copies per particle, the peak."""
        used = self.maps.tiles_in_use
        self._memory_peak_tiles = max(self._memory_peak_tiles, used)
        if integrated > 0:
            per = max(0, used - before) / integrated
            self._copy_tiles = max(per, 0.95 * self._copy_tiles)

    def _step_diagnostics(
        self,
        weights: FloatArray,
        best: int,
        result: MatchResult,
        prepared: PreparedScan,
        retries: float,
    ) -> dict[str, float]:
        """One processed scan's health figures (before resampling): see :meth:`diagnostics`."""
        k = max(1, int(prepared.points.shape[0]))
        # weighted circular spread of the headings, weighted spread of the positions
        yaw = self.poses[:, 2]
        r = abs(complex(float(weights @ np.cos(yaw)), float(weights @ np.sin(yaw))))
        yaw_spread = math.sqrt(max(0.0, -2.0 * math.log(max(min(r, 1.0), 1e-12))))
        xy = self.poses[:, :2]
        mean = weights @ xy
        xy_spread = math.sqrt(max(0.0, float(weights @ np.sum((xy - mean) ** 2, axis=1))))
        return {
            "neff": float(self._neff),
            "particles": float(self.n_particles),
            "loglik_per_beam": float(result.loglik[best]) / k,
            "matched_fraction": float(result.matched[best]) / k,
            "yaw_spread_rad": yaw_spread,
            "xy_spread_m": xy_spread,
            "retries": float(retries),
            "loop_event": float(self._loop_event),
        }

    def diagnostics(self) -> dict[str, float]:
        """The last processed scan's health figures (empty before the second scan).

        ``neff`` (before resampling), ``particles``, ``loglik_per_beam`` and
        ``matched_fraction`` (the most probable particle's match: observation log-likelihood
        per matched-for endpoint, fraction of endpoints with a wall nearby), ``yaw_spread_rad``
        (weighted circular standard deviation of the particles' headings), ``xy_spread_m``
        (weighted RMS distance of their positions from the mean), ``retries`` (yaw retries of
        this scan) and ``loop_event`` (an index into :data:`LOOP_EVENTS`).
        """
        return dict(self._diag)

    def _lead_pose(
        self,
        starts: FloatArray,
        prior_mean: FloatArray,
        delta: FloatArray,
        noise: FloatArray,
        prepared: PreparedScan,
    ) -> FloatArray:
        """The new pose of the most probable particle, matched on its own (see ``process``).

        Works on a scratch result and counts nothing: the full round that follows matches
        this particle again (deterministically, to the same pose), so the filter's state and
        counters are the same as without the early pose.
        """
        lead = self.best_index()
        scratch = MatchResult.empty(self.n_particles)
        self.matcher.match(
            self.maps, lead, lead + 1, np.ascontiguousarray(starts), prepared, scratch
        )
        self._retry_lost(starts, prepared, scratch, rows=[lead], count=False)
        poses, _ = self._proposal(
            starts, prior_mean, delta, scratch, noise, prepared, rows=np.array([lead])
        )
        return poses[0].copy()

    def _loop_closure(
        self, starts: FloatArray, prepared: PreparedScan, result: MatchResult
    ) -> FloatArray | None:
        """Every ``loop_search_every`` processed scans: look for a loop closure beyond the
        matcher's capture range; the map-frame correction ``T`` (``x -> T (+) x``) or None.

        Gauss-Newton captures a few decimetres; after a long loop the drift can be a metre or more,
        and the particles' lineages have long since coalesced, so no particle holds the right
        hypothesis (more particles or rarer resampling do not change that on loops of
        thousands of scans).  The most probable particle's scan is scored on a grid of poses
        around its match (:func:`kernels.capture_search`, every ``loop_search_beam_stride``-th
        endpoint) and matched again from the best one; if that match explains the scan
        clearly better (log-likelihood / gain by ``loop_search_margin``, no fewer matched
        endpoints) it is a candidate, taken as the loop closure once ``loop_search_confirm``
        consecutive searches found the same correction (within two grid steps): a real loop
        closure persists while the robot moves, a chance alignment rarely does.
        Deterministic: no random numbers.
        """
        cfg = self.config
        if cfg.loop_search_every <= 0:
            return None
        self._since_search += 1
        if self._since_search < cfg.loop_search_every:
            return None
        self._since_search = 0
        self._counters["loop_searches"] += 1
        # consecutive: a search that finds no closure ends the chain of candidates
        pending, self._lc_candidates = self._lc_candidates, []
        b = self.best_index()
        if result.matched[b] < cfg.match_min_beams:
            self._loop_reject(LOOP_FEW_BEAMS, "loop_rejected_few_beams", pending)
            return None
        found, _ = self.matcher.capture(self.maps, b, result.poses[b], prepared)
        move = between(result.poses[b], found)
        if (
            math.hypot(move[0], move[1]) <= 1.5 * cfg.loop_search_step_m
            and abs(move[2]) <= 1.5 * cfg.loop_search_yaw_step_rad
        ):
            # the match is (near) the best pose: nothing to close
            self._loop_reject(LOOP_SEARCHED, "loop_rejected_no_move", pending)
            return None
        retry = np.ascontiguousarray(starts.copy())
        retry[b] = compose(found, between(result.poses[b], starts[b]))
        trial = MatchResult.empty(self.n_particles)
        self.matcher.match(self.maps, b, b + 1, retry, prepared, trial)
        gain = cfg.likelihood_gain
        margin = float((trial.loglik[b] - result.loglik[b]) / gain)
        if trial.matched[b] < result.matched[b]:
            self._loop_reject(LOOP_FEWER_MATCHED, "loop_rejected_fewer_matched", pending)
            return None
        if not margin > cfg.loop_search_margin:
            self._loop_reject(LOOP_MARGIN, "loop_rejected_margin", pending)
            return None
        # T with T (+) mode_old = mode_new
        shift = compose(trial.poses[b], between(result.poses[b], np.zeros(3)))
        # the same correction: both move the robot's pose to within two grid steps
        diffs = [between(compose(c, result.poses[b]), trial.poses[b]) for c in pending]
        agree = [
            c
            for c, dd in zip(pending, diffs)
            if math.hypot(dd[0], dd[1]) <= 2.0 * cfg.loop_search_step_m
            and abs(float(dd[2])) <= 2.0 * cfg.loop_search_yaw_step_rad
        ]
        if pending and not agree:
            self._counters["loop_chains_broken"] += 1
        self._lc_candidates = [*agree, shift]
        accepted = len(self._lc_candidates) >= cfg.loop_search_confirm
        self._loop_event = LOOP_ACCEPTED if accepted else LOOP_CANDIDATE
        if len(self.loop_log) < LOOP_LOG_MAX:
            self.loop_log.append(
                {
                    "scan": int(self._scan_index),
                    "event": LOOP_EVENTS[self._loop_event],
                    "correction": [float(v) for v in shift],
                    "move_m": float(math.hypot(move[0], move[1])),
                    "move_rad": float(move[2]),
                    "margin": margin,
                    "matched": int(trial.matched[b]),
                }
            )
        if not accepted:
            self._counters["loop_candidates"] += 1
            return None
        self._lc_candidates = []
        self._counters["loop_closures"] += 1
        return shift

    def _loop_reject(self, event: int, counter: str, pending: list[FloatArray]) -> None:
        """Count a loop-closure search that found no candidate (and the chain it broke)."""
        self._loop_event = event
        self._counters[counter] += 1
        if pending:
            self._counters["loop_chains_broken"] += 1

    def _match_all(self, starts: FloatArray, prepared: PreparedScan, out: MatchResult) -> float:
        """Scan-match every particle; returns the CPU time spent on pool threads."""
        n = starts.shape[0]
        starts = np.ascontiguousarray(starts)
        if self._pool is None or n < 2:
            self.matcher.match(self.maps, 0, n, starts, prepared, out)
            return 0.0
        bounds = np.linspace(0, n, min(self.threads, n) + 1).astype(int)

        def run(lo: int, hi: int) -> float:
            t0 = time.thread_time()
            self.matcher.match(self.maps, lo, hi, starts, prepared, out)
            return time.thread_time() - t0

        futures = [
            self._pool.submit(run, int(lo), int(hi)) for lo, hi in itertools.pairwise(bounds)
        ]
        return float(sum(f.result() for f in futures))

    def _retry_lost(
        self,
        starts: FloatArray,
        prepared: PreparedScan,
        out: MatchResult,
        rows: list[int] | None = None,
        count: bool = True,
    ) -> None:
        """Re-match grids whose match lost the walls: fewer than ``match_min_beams`` or than
        ``match_retry_fraction`` of the endpoints matched.

        Gauss-Newton captures a rotation error of only a degree or two at the far endpoints;
        in a fast turn the odometry's yaw can be off by far more.  The retry scores the
        observation likelihood at start yaws ``+-match_retry_yaw_rad`` (every
        ``match_retry_yaw_step_rad``) around the motion sample and matches again from the best
        one; the better of the two matches (likelihood) is kept.  Deterministic: no random
        numbers are drawn.  ``rows``: only these grids (default all); ``count``: add to the
        ``match_retries`` counter.
        """
        cfg = self.config
        if cfg.match_retry_yaw_rad <= 0.0:
            return
        floor = max(cfg.match_min_beams, cfg.match_retry_fraction * prepared.points.shape[0])
        lost = np.flatnonzero(out.matched < floor)
        if rows is not None:
            lost = np.intersect1d(lost, np.asarray(rows, dtype=np.int64))
        if lost.size == 0:
            return
        k = math.floor(cfg.match_retry_yaw_rad / cfg.match_retry_yaw_step_rad)
        offsets = np.arange(-k, k + 1) * cfg.match_retry_yaw_step_rad
        trial = MatchResult.empty(self.n_particles)
        for p in lost.tolist():
            best_lik, best_yaw = -math.inf, 0.0
            for off in offsets.tolist():
                pose = starts[p].copy()
                pose[2] += off
                lik = self.matcher.loglik(self.maps, p, pose, prepared)
                if lik > best_lik:
                    best_lik, best_yaw = lik, off
            retry = np.ascontiguousarray(starts.copy())
            retry[p, 2] += best_yaw
            self.matcher.match(self.maps, p, p + 1, retry, prepared, trial)
            self._counters["match_retries"] += int(count)
            if trial.matched[p] > out.matched[p] or (
                trial.matched[p] == out.matched[p] and trial.loglik[p] > out.loglik[p]
            ):
                out.poses[p] = trial.poses[p]
                out.info[p] = trial.info[p]
                out.loglik[p] = trial.loglik[p]
                out.matched[p] = trial.matched[p]

    def _proposal(
        self,
        starts: FloatArray,
        prior_mean: FloatArray,
        delta: FloatArray,
        result: MatchResult,
        noise: FloatArray,
        prepared: PreparedScan,
        rows: npt.NDArray[np.int64] | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """New poses and log weight increments from the match results (all particles at once).

        ``rows``: only these particles (results in that order) and no counters touched.
        """
        cfg = self.config
        gain = cfg.likelihood_gain
        count = rows is None
        index = np.arange(starts.shape[0]) if rows is None else rows
        if rows is not None:
            starts, prior_mean, noise = starts[rows], prior_mean[rows], noise[rows]
            result = MatchResult(
                result.poses[rows], result.info[rows], result.loglik[rows], result.matched[rows]
            )
        n = starts.shape[0]
        # motion prior: R diag(sigma^2) R^T, its information R diag(1/sigma^2) R^T
        sig2 = np.maximum(self.motion.sigmas(delta), self._floor) ** 2
        c, s = np.cos(prior_mean[:, 2]), np.sin(prior_mean[:, 2])
        rot = np.zeros((n, 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
        rot[:, 2, 2] = 1.0
        info_m = np.einsum("nij,j,nkj->nik", rot, 1.0 / sig2, rot)
        modes = result.poses
        d = modes - prior_mean
        d[:, 2] = wrap(d[:, 2])
        ok = (
            (result.matched >= cfg.match_min_beams)
            & (np.hypot(d[:, 0], d[:, 1]) <= cfg.match_max_shift_m)
            & (np.abs(d[:, 2]) <= cfg.match_max_turn_rad)
            & np.all(np.isfinite(modes), axis=1)
            & np.all(np.isfinite(result.info), axis=(1, 2))
        )
        if cfg.motion_outlier_sigma > 0.0:
            # odometry that disagrees with a good match by more than motion_outlier_sigma: the
            # prior is inflated until the match is that far (a slip, a missed fast turn)
            d2 = np.einsum("ni,nij,nj->n", d, info_m, d)
            lim2 = cfg.motion_outlier_sigma**2
            scale = np.where(ok & (d2 > lim2), lim2 / np.maximum(d2, 1e-300), 1.0)
            info_m = info_m * scale[:, None, None]
            self._counters["motion_outliers"] += int(np.sum(scale < 1.0)) * count
        # product of the match Gaussian (mode, info / gain) and the prior (mean, info_m)
        cov = np.linalg.inv(np.where(ok[:, None, None], result.info / gain, 0.0) + info_m)
        cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
        pull = np.einsum("nij,njk,nk->ni", cov, info_m, d)
        poses = modes - pull
        if cfg.proposal_sampling:
            for p in np.flatnonzero(ok):
                try:
                    chol = np.linalg.cholesky(cov[p])
                except np.linalg.LinAlgError:
                    chol = np.diag(np.sqrt(np.maximum(np.diag(cov[p]), 0.0)))
                poses[p] = poses[p] + chol @ noise[p]
        poses[:, 2] = wrap(poses[:, 2])
        mahalanobis2 = np.einsum("ni,nij,nj->n", d, info_m, d)
        log_eta = result.loglik / gain - 0.5 * mahalanobis2
        if count:
            self._counters["match_failures_few_beams"] += int(
                np.sum(result.matched < cfg.match_min_beams)
            )
            self._counters["match_failures_far"] += int(
                np.sum(~ok & (result.matched >= cfg.match_min_beams))
            )
            self._counters["match_failures"] += int(np.sum(~ok))
        for p in np.flatnonzero(~ok):
            # a failed match keeps the motion sample (GMapping does the same)
            poses[p] = starts[p]
            grid = int(index[p])
            log_eta[p] = self.matcher.loglik(self.maps, grid, starts[p], prepared) / gain
        return poses, log_eta

    def _integrate(self, prepared: PreparedScan, parents: npt.NDArray[np.int64] | None) -> int:
        """Map update.  After resampling, the copies of one ancestor share grid and pose: the
        first copy is integrated and the others take its table (its new tiles are shared).
        Returns how many grids were integrated."""
        if parents is None:
            self.maps.integrate(self.poses, prepared.origin, prepared.ends, prepared.is_hit)
            return self.n_particles
        leader_of: dict[int, int] = {}
        for k, a in enumerate(parents.tolist()):
            leader_of.setdefault(a, k)
        leaders = np.array(sorted(leader_of.values()), dtype=np.int64)
        self.maps.integrate(
            np.ascontiguousarray(self.poses[leaders]),
            prepared.origin,
            prepared.ends,
            prepared.is_hit,
            rows=leaders,
        )
        follow = np.array([leader_of[a] for a in parents.tolist()], dtype=np.int64)
        self.maps.tables = np.ascontiguousarray(self.maps.tables[follow])
        self.maps.recount()
        return int(leaders.shape[0])


def spread_closures(
    path: list[tuple[int, FloatArray]], closures: list[tuple[int, FloatArray]], spread_scans: int
) -> list[tuple[int, FloatArray]]:
    """``path`` with each loop closure's correction spread over the ``spread_scans`` poses
    before it.

    ``closures`` are ``(source_index, T)``: from that scan on the path is in the corrected
    frame (``x -> T (+) x``).  The k-th of the K poses before it is moved by the part k / (K + 1)
    of ``T`` (:func:`~carslam.mapping.motion.fraction`), so the path reaches the corrected
    frame in K + 1 equal steps instead of one jump; earlier poses keep their place.  Closures are
    applied in time order; one whose scan is not on the path (e.g. a pruned lineage) is skipped.
    """
    if spread_scans <= 0 or not closures:
        return path
    index = {source: k for k, (source, _) in enumerate(path)}
    poses = [pose.copy() for _, pose in path]
    for source, shift in closures:
        k = index.get(source)
        if k is None:
            continue
        first = max(0, k - spread_scans)
        for j in range(first, k):
            alpha = (j - (k - spread_scans) + 1) / (spread_scans + 1)
            poses[j] = compose(fraction(shift, alpha), poses[j])
    return [(source, pose) for (source, _), pose in zip(path, poses)]
