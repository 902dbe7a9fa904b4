"""``SlamConfig``: every knob of the SLAM core, validated at the edge (``[slam]`` in the TOML).

Names follow GMapping's (openslam ``gridslamprocessor``, ROS ``slam_gmapping``) where the
meaning is the same, with units in the names: ``srr``/``srt``/``str``/``stt`` are the odometry
noise terms, ``linear_update_m``/``angular_update_rad``/``temporal_update_s`` the update
thresholds, ``resample_threshold`` the Neff/N ratio below which the filter resamples.  See
docs/slam.md for what each stage does with them.
"""

from __future__ import annotations

import builtins
import math
from dataclasses import dataclass

from carslam.config import setting


@dataclass(frozen=True)
class SlamConfig:
    """Configuration of :class:`carslam.mapping.filter.SlamFilter`."""

    # -- grid -------------------------------------------------------------------------------
    resolution_m: float = setting(0.05, min=0.01, max=0.5, doc="cell size of the grids")
    tile_cells: int = setting(
        16, choices=(8, 16, 32, 64, 128), doc="cells per side of a copy-on-write map tile"
    )
    map_margin_m: float = setting(
        4.0, min=0.0, max=100.0, doc="extra room added on each side when the map grows"
    )
    max_range_m: float = setting(
        30.0, min=0.5, max=100.0, doc="hits beyond this only clear free space (maxUrange)"
    )
    min_range_m: float = setting(0.05, min=0.0, max=5.0, doc="closer hits are ignored")
    no_return_clear_range_m: float = setting(
        5.0,
        min=0.0,
        max=100.0,
        doc="a NO_RETURN bin clears free space up to this range (0 = no clearing)",
    )
    occupied_threshold: float = setting(
        0.25, min=0.0, max=1.0, doc="hits/visits above this is 'occupied' in exported maps"
    )
    # -- motion model (GMapping's, standard deviations grow linearly with the motion) --------
    srr: float = setting(0.1, min=0.0, max=5.0, doc="translation noise from translation, m/m")
    srt: float = setting(0.2, min=0.0, max=5.0, doc="rotation noise from translation, rad/m")
    str: float = setting(0.1, min=0.0, max=5.0, doc="translation noise from rotation, m/rad")
    stt: float = setting(0.2, min=0.0, max=5.0, doc="rotation noise from rotation, rad/rad")
    motion_floor_xy_m: float = setting(
        0.01, min=1e-4, max=1.0, doc="minimum std of the motion prior, translation"
    )
    motion_floor_yaw_rad: float = setting(
        0.005, min=1e-5, max=1.0, doc="minimum std of the motion prior, rotation"
    )
    # -- scan matcher --------------------------------------------------------------------
    match_sigma_m: float = setting(
        0.05, min=0.005, max=1.0, doc="std of the point-to-wall residual in the fine search"
    )
    match_coarse_sigma_m: float = setting(
        0.1, min=0.01, max=2.0, doc="std of the residual in the coarse (capture) search"
    )
    match_iterations: int = setting(
        4, min=1, max=100, doc="most Gauss-Newton iterations of the fine search"
    )
    match_coarse_iterations: int = setting(
        12, min=0, max=100, doc="most Gauss-Newton iterations of the coarse search (0 = none)"
    )
    match_coarse_trigger: float = setting(
        1.01,
        min=0.0,
        max=1.01,
        doc="run the coarse search when fewer than this fraction of endpoints see a wall"
        " at the start pose (0 = never, above 1 = always)",
    )
    match_residual: builtins.str = setting(
        "point",
        choices=("point", "line"),
        doc="fine search residual: to the wall points (Gaussian-weighted) or to their local line",
    )
    match_coarse_residual: builtins.str = setting(
        "line", choices=("point", "line"), doc="coarse search residual (line converges faster)"
    )
    match_coarse_stride: int = setting(
        2, min=1, max=16, doc="the coarse search uses every n-th matched endpoint"
    )
    match_coarse_tolerance: float = setting(
        1e-3, min=1e-7, max=0.1, doc="the coarse search stops at a step below this (m, rad)"
    )
    match_tolerance: float = setting(
        1e-4, min=1e-7, max=0.1, doc="the fine search stops at a step below this (m, rad)"
    )
    match_degenerate_ratio: float = setting(
        0.0,
        min=0.0,
        max=1.0,
        doc="a scan whose walls constrain one horizontal direction less than this fraction of"
        " the other (the point-to-line information's eigenvalues, at the most probable"
        " particle's match) is degenerate there - a featureless corridor: every particle keeps"
        " the motion prediction along that direction instead of the match, and no loop closure"
        " is searched; a loop closure whose correction points in a direction constrained less"
        " than this is not taken (0 = never)",
    )
    motion_outlier_sigma: float = setting(
        0.0,
        min=0.0,
        max=1000.0,
        doc="a match further than this many sigmas (Mahalanobis) from the motion prediction"
        " inflates the motion prior to that distance: odometry that slipped or missed a fast"
        " turn does not drag the pose half way back (0 = never; 4 helped a stretch of ACES"
        " but not the whole log)",
    )
    match_retry_yaw_rad: float = setting(
        0.35,
        min=0.0,
        max=math.pi,
        doc="a lost match (too few matched beams) is retried from the best start yaw within"
        " +- this of the motion sample (fast turns; 0 = no retry)",
    )
    match_retry_fraction: float = setting(
        0.5,
        min=0.0,
        max=1.0,
        doc="a match is also retried when fewer than this fraction of the endpoints see a wall",
    )
    match_retry_yaw_step_rad: float = setting(
        0.01, min=0.001, max=0.5, doc="spacing of the start yaws the retry scores"
    )
    match_prior_xy_m: float = setting(
        0.0,
        min=0.0,
        max=100.0,
        doc="std of the start pose in the matcher's MAP fit, translation (0 = no prior)",
    )
    match_prior_yaw_rad: float = setting(
        0.0, min=0.0, max=10.0, doc="std of the start pose in the matcher's MAP fit, rotation"
    )
    match_beam_skip: int = setting(
        0, min=0, max=32, doc="beams skipped between matched beams (0 = use all)"
    )
    match_min_beams: int = setting(
        20, min=1, max=10000, doc="fewer matched beams than this: the match failed"
    )
    match_max_shift_m: float = setting(
        0.5, min=0.01, max=5.0, doc="a match further than this from the prior failed"
    )
    match_max_turn_rad: float = setting(
        0.35, min=0.01, max=math.pi, doc="a match turned more than this from the prior failed"
    )
    likelihood_sigma_m: float = setting(
        0.075, min=0.005, max=1.0, doc="std of the endpoint likelihood (GMapping lsigma)"
    )
    likelihood_gain: float = setting(
        3.0, min=0.01, max=1000.0, doc="log-likelihoods are divided by this (GMapping ogain)"
    )
    likelihood_null_m: float = setting(
        0.15, min=0.01, max=5.0, doc="an endpoint with no wall nearby counts as this far"
    )
    proposal_step_m: float = setting(
        0.01, min=0.0, max=0.5, doc="spacing of the 3x3x3 proposal points, translation"
    )
    proposal_step_rad: float = setting(
        0.005, min=0.0, max=0.5, doc="spacing of the 3x3x3 proposal points, rotation"
    )
    proposal_sampling: bool = setting(
        False, doc="draw the pose from the proposal Gaussian (else take its mean, as GMapping)"
    )
    # -- loop closure ----------------------------------------------------------------------
    loop_search_every: int = setting(
        2,
        min=0,
        max=10000,
        doc="every this many processed scans the most probable particle's scan is searched"
        " exhaustively over +-loop_search_radius_m / +-loop_search_yaw_rad in its own grid"
        " (0 = never): a loop that drifted beyond the matcher's capture range closes",
    )
    loop_search_radius_m: float = setting(
        1.6, min=0.05, max=5.0, doc="half width of the loop-closure search, translation"
    )
    loop_search_step_m: float = setting(
        0.1, min=0.01, max=1.0, doc="grid spacing of the loop-closure search, translation"
    )
    loop_search_yaw_rad: float = setting(
        0.07, min=0.0, max=math.pi, doc="half width of the loop-closure search, rotation"
    )
    loop_search_yaw_step_rad: float = setting(
        0.0175, min=0.001, max=0.5, doc="grid spacing of the loop-closure search, rotation"
    )
    loop_search_beam_stride: int = setting(
        4, min=1, max=64, doc="the loop-closure search scores every n-th matched endpoint"
    )
    loop_search_margin: float = setting(
        6.0,
        min=0.0,
        max=1e6,
        doc="a loop closure is taken when the match from the search's best pose beats the"
        " particle's own match by this much log-likelihood / likelihood_gain, with no fewer"
        " matched endpoints",
    )
    loop_search_confirm: int = setting(
        2,
        min=1,
        max=100,
        doc="a loop closure is taken when this many consecutive searches found the same"
        " correction (within two grid steps)",
    )
    loop_closure_spread_scans: int = setting(
        120,
        min=0,
        max=100000,
        doc="the reported trajectory takes each loop closure's correction in equal steps over"
        " this many processed scans before it, instead of as one jump (0 = a jump; the"
        " particles' maps are not changed)",
    )
    pose_graph: bool = setting(
        True,
        doc="carslam map relaxes the best trajectory with a pose graph"
        " and branch-and-bound loop closures, and rebuilds the map from it (docs/slam.md)",
    )
    # -- update thresholds ---------------------------------------------------------------
    linear_update_m: float = setting(
        0.0, min=0.0, max=100.0, doc="process a scan after this much travel (0 = every scan)"
    )
    angular_update_rad: float = setting(
        0.0, min=0.0, max=10.0, doc="process a scan after this much turning"
    )
    temporal_update_s: float = setting(
        -1.0, min=-1.0, max=3600.0, doc="process a scan after this long anyway (-1 = never)"
    )
    # -- particles, resampling, CPU budget ------------------------------------------------
    particles: int = setting(30, min=1, max=10000, doc="initial (and, without budget, fixed) count")
    particles_min: int = setting(5, min=1, max=10000, doc="fewest particles the budget may pick")
    particles_max: int = setting(100, min=1, max=10000, doc="most particles the budget may pick")
    resample_threshold: float = setting(
        0.5, min=0.0, max=1.0, doc="resample when Neff < resample_threshold * N"
    )
    cpu_budget_cores: float = setting(
        0.0, min=0.0, max=64.0, doc="average CPU allowed, in cores (0 = fixed particle count)"
    )
    scan_rate_hz: float = setting(5.5, min=0.1, max=100.0, doc="scans per second arriving")
    threads: int = setting(
        0, min=0, max=64, doc="kernel threads (0 = from the budget: ceil(cpu_budget_cores))"
    )
    # -- memory ------------------------------------------------------------------------------
    map_memory_mb: float = setting(
        160.0,
        min=0.0,
        max=1.0e6,
        doc="the particles' maps (tiles and tables of tile numbers) may use this many MB:"
        " above 90 % the filter resamples to fewer particles (counted in stats: memory_cuts),"
        " and lets the count grow back below 60 % (0 = no limit); 160 leaves the rest of a"
        " 300 MB process for the program, the map export and the consistency check",
    )

    def __post_init__(self) -> None:
        if self.particles_min > self.particles_max:
            raise ValueError(
                f"particles_min ({self.particles_min}) > particles_max ({self.particles_max})"
            )
        if self.match_coarse_sigma_m < self.match_sigma_m:
            raise ValueError("match_coarse_sigma_m must not be smaller than match_sigma_m")


#: Motion noise for the car's own odometry (gyro yaw + Hall-pulse distance, docs/reference-car.md).
#: It is far more accurate than the wheel odometry of the Intel / ACES robots that the defaults
#: (GMapping's) suit: with the defaults the filter trusts its scan matches more than this
#: odometry and their small errors add up (the simulator's ``large`` world, noisy profile:
#: 0.19 m average position error with the defaults, 0.075 m with these).  The car's example
#: configuration (systemd/carslam.toml) and the benchmarks of recorded drives use these;
#: re-tune them when calibration shows the real car's odometry is worse.  With odometry this
#: good a featureless corridor keeps the odometry along its axis (``match_degenerate_ratio``,
#: docs/slam.md "Featureless corridors": the large world's corridor error 0.8 -> 0.16 m); the
#: Intel / ACES defaults leave it off.
CAR_MOTION_NOISE: dict[str, float] = {
    "srr": 0.01,
    "srt": 0.01,
    "str": 0.01,
    "stt": 0.01,
    "motion_floor_xy_m": 0.001,
    "motion_floor_yaw_rad": 0.0005,
    "motion_outlier_sigma": 0.0,
    "match_degenerate_ratio": 0.1,
}
