"""``[explore]``'s settings (:class:`ExploreConfig`): autonomous frontier exploration.

Imports nothing but :mod:`carslam.config` and :mod:`carslam.reference_car`, so reading a
config file stays cheap.  The car's defaults (wheelbase, steering limit, throttle table, body)
are the reference car's, from :mod:`carslam.reference_car`; docs/explore.md explains every
key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from carslam import reference_car as car
from carslam.config import setting
from carslam.errors import ConfigError


@dataclass(frozen=True)
class ExploreConfig:
    """``[explore]``: frontier exploration, planner, follower and the reactive safety layer."""

    enabled: bool = setting(
        False,
        doc="the daemon runs the explorer and obeys the explore request (start needs teleop "
        "on); off, the daemon loads none of its kernels",
    )
    # -- the car -----------------------------------------------------------------------------
    wheelbase_m: float = setting(
        car.WHEELBASE_M, min=0.05, max=2.0, doc="wheelbase l of the bicycle"
    )
    max_steering_deg: float = setting(
        car.MAX_STEERING_DEG,
        min=5.0,
        max=80.0,
        doc="wheel angle at +-100 % steering (the servo's limit)",
    )
    throttle_table_pct: tuple[float, ...] = setting(
        car.THROTTLE_TABLE_PCT, doc="throttle points of the speed table"
    )
    throttle_table_m_s: tuple[float, ...] = setting(
        car.THROTTLE_TABLE_M_S, doc="speed at those points (m/s)"
    )
    body_rear_m: float = setting(car.BODY_REAR_M, min=0.0, max=2.0, doc="body behind the rear axle")
    body_front_m: float = setting(
        car.BODY_FRONT_M, min=0.0, max=3.0, doc="body ahead of the rear axle"
    )
    body_half_width_m: float = setting(
        car.BODY_HALF_WIDTH_M, min=0.01, max=1.0, doc="half the body width"
    )
    # -- costmap and frontiers ---------------------------------------------------------------
    inflation_m: float = setting(
        0.1, min=0.0, max=1.0, doc="clearance kept between the body and any wall or unknown cell"
    )
    frontier_min_size_m: float = setting(
        0.25, min=0.0, max=10.0, doc="frontiers shorter than this are ignored"
    )
    gain_weight: float = setting(
        1.0, min=0.0, max=100.0, doc="score per metre of frontier (information gain)"
    )
    distance_weight: float = setting(
        1.0, min=0.0, max=100.0, doc="score cost per metre of path to the frontier"
    )
    goal_search_m: float = setting(
        0.6, min=0.05, max=5.0, doc="a frontier's goal is a safe pose within this distance"
    )
    blacklist_radius_m: float = setting(
        0.4, min=0.0, max=5.0, doc="a goal that failed bars frontiers within this radius"
    )
    # -- planner (hybrid A*) -----------------------------------------------------------------
    plan_steering_fraction: float = setting(
        0.8, min=0.2, max=1.0, doc="the planner uses this fraction of the steering limit"
    )
    plan_step_m: float = setting(0.15, min=0.02, max=1.0, doc="arc length of a motion primitive")
    plan_yaw_bins: int = setting(72, min=8, max=360, doc="heading bins of the search")
    plan_cell_m: float = setting(0.1, min=0.02, max=1.0, doc="position bins of the search")
    reverse_penalty: float = setting(
        2.0, min=1.0, max=100.0, doc="cost factor of driving in reverse"
    )
    switch_penalty_m: float = setting(
        0.5, min=0.0, max=100.0, doc="cost of a change between forward and reverse"
    )
    plan_max_expansions: int = setting(
        20000, min=100, max=1_000_000, doc="a search that expands more nodes gives up"
    )
    goal_tolerance_m: float = setting(0.2, min=0.02, max=2.0, doc="goal reached within this")
    replan_period_s: float = setting(
        2.0, min=0.2, max=60.0, doc="re-plan at least this often while the map grows"
    )
    # -- follower (pure pursuit) -------------------------------------------------------------
    cruise_speed_m_s: float = setting(0.4, min=0.05, max=3.0, doc="forward speed on a path")
    reverse_speed_m_s: float = setting(0.25, min=0.05, max=2.0, doc="reverse speed on a path")
    lookahead_m: float = setting(0.35, min=0.05, max=5.0, doc="pure pursuit look-ahead at rest")
    lookahead_gain_s: float = setting(
        0.5, min=0.0, max=5.0, doc="look-ahead grows by this times the speed"
    )
    max_lateral_accel_m_s2: float = setting(
        0.8, min=0.05, max=10.0, doc="speed is reduced in curves to keep v^2 kappa below this"
    )
    max_yaw_rate_rad_s: float = setting(
        0.8,
        min=0.05,
        max=10.0,
        doc="speed is reduced in curves to keep the yaw rate v kappa below this",
    )
    off_path_m: float = setting(0.35, min=0.05, max=5.0, doc="farther off the path: re-plan")
    command_period_s: float = setting(0.02, min=0.005, max=0.1, doc="command rate (50 Hz)")
    # -- reactive safety ---------------------------------------------------------------------
    reaction_s: float = setting(
        0.6,
        min=0.0,
        max=5.0,
        doc="scan age + command latency + speed lag: distance driven before braking acts",
    )
    decel_m_s2: float = setting(1.0, min=0.05, max=20.0, doc="braking deceleration assumed")
    stop_margin_m: float = setting(
        0.10,
        min=0.0,
        max=2.0,
        doc="kept between the body and anything the lidar sees, along the way",
    )
    lateral_margin_m: float = setting(
        0.03, min=0.0, max=1.0, doc="kept beside the body (below the planner's inflation)"
    )
    dynamic_margin_m: float = setting(
        0.3,
        min=0.0,
        max=3.0,
        doc="more room for returns the map does not explain (people may walk into the way)",
    )
    scan_timeout_s: float = setting(
        0.6, min=0.05, max=10.0, doc="no scan for this long: stop (lidar or SLAM stalled)"
    )
    pose_timeout_s: float = setting(
        1.0, min=0.05, max=10.0, doc="no SLAM pose for this long: stop (SLAM lost or backlog)"
    )
    blocked_replan_s: float = setting(
        3.0, min=0.2, max=60.0, doc="stopped by the safety layer this long: plan around"
    )
    # -- end ---------------------------------------------------------------------------------
    return_to_start: bool = setting(True, doc="drive back to the start when done")

    def __post_init__(self) -> None:
        pct, speed = self.throttle_table_pct, self.throttle_table_m_s
        if len(pct) != len(speed) or len(pct) < 2 or pct[0] != 0 or list(pct) != sorted(pct):
            raise ConfigError(
                "explore.throttle_table_pct / throttle_table_m_s: equal lengths >= 2, "
                "increasing from 0"
            )
        if list(speed) != sorted(speed) or speed[-1] <= 0:
            raise ConfigError("explore.throttle_table_m_s must not decrease and must end > 0")

    def speed_to_throttle_pct(self, speed_m_s: float) -> float:
        """The throttle instruction for a speed (linear in the table, symmetric for reverse)."""
        a = min(abs(float(speed_m_s)), self.throttle_table_m_s[-1])
        pts, vals = self.throttle_table_m_s, self.throttle_table_pct
        for i in range(1, len(pts)):
            if a <= pts[i] and pts[i] > pts[i - 1]:
                f = (a - pts[i - 1]) / (pts[i] - pts[i - 1])
                pct = vals[i - 1] + f * (vals[i] - vals[i - 1])
                return -pct if speed_m_s < 0 else pct
        return -vals[-1] if speed_m_s < 0 else vals[-1]

    @property
    def min_turn_radius_m(self) -> float:
        """The car's tightest circle: ``l / tan(max steering)``."""
        return self.wheelbase_m / math.tan(math.radians(self.max_steering_deg))

    @property
    def plan_turn_radius_m(self) -> float:
        """The planner's tightest circle (a fraction of the steering limit, >= the car's)."""
        delta = math.radians(self.max_steering_deg) * self.plan_steering_fraction
        return self.wheelbase_m / math.tan(delta)
