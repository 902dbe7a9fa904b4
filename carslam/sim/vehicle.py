"""The reference car's motion: a kinematic bicycle with lagged speed and steering, on a 1 ms grid.

docs/reference-car.md, "Motion": throttle instruction -> target speed by the throttle table
(symmetric for reverse), first-order speed lag (0.35 s); steering instruction -> wheel angle
(0.45 deg per percent, positive left) plus the ``steering_offset`` term, first-order servo lag
(0.12 s); enable = 0 or FAILSAFE -> target speed 0 and steering instruction 0.  The kinematics
(``yaw' = v tan(delta) / l`` at the rear-axle centre) are integrated by
:func:`carslam.sim.kernels.integrate` with a fixed step of 1 ms on an absolute grid
(t_k = k ms since boot), the firmware's 1 kHz control loop: ``advance_to(t)`` integrates up to
the first grid point at or after ``t``, and a command applied at ``t`` acts from that grid point
on.  The result therefore depends only on the commands and the millisecond they arrive in, never
on how often the caller steps.  The last 8.192 s of poses are kept for the lidar, which
measures in the past (``lidar_latency``) and bin by bin (``motion_skew``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from carslam.sim import kernels
from carslam.sim.effects import Terms
from carslam.sim.model import CarParams
from carslam.sim.world import World
from carslam.transform import wrap_angle_atan2

DT_S = 0.001  #: integration step, s (the grid)
HISTORY_STEPS = 8192  #: ring of past poses (8.192 s)
_EPS_STEPS = 1e-6  #: float tolerance when mapping a time to the grid
CONTACT_RELEASE_M = 0.02  #: a contact ends when the car is this much clear of the wall again


@dataclass(frozen=True)
class Collision:
    """A wall stopped the car (the first refused step of a contact; pushing on is the same one)."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float


class Vehicle:
    """The car's true state; see the module docstring."""

    def __init__(self, car: CarParams, terms: Terms, world: World) -> None:
        self.car = car
        self.terms = terms
        self.world = world
        #: what the car collides with: the world's walls (plus moving obstacles, if any)
        self.walls = world.walls
        self.tau_v_s = terms.speed_tau_s(car.speed_tau_s)
        self.tau_delta_s = terms.steering_tau_s(car.steering_tau_s)
        self.body = np.array([car.body_rear_m, car.body_front_m, car.body_half_width_m])
        self.state = np.zeros(kernels.N_STATE)
        x0, y0, yaw0 = world.start_pose
        self.state[kernels.X], self.state[kernels.Y], self.state[kernels.YAW] = x0, y0, yaw0
        self.hist = np.zeros((HISTORY_STEPS, kernels.N_HIST))
        self.hist[0] = (x0, y0, yaw0, 0.0)
        self.k = 0  #: grid index of the state
        self.v_target_m_s = 0.0
        self.delta_target_rad = math.radians(terms.steering_offset_deg)
        self.reverse = False
        self.refused_steps = 0
        self.collisions: list[Collision] = []
        self._in_contact = False
        self.start_clearance_m = float(
            kernels.body_clearance(x0, y0, yaw0, world.walls, car.body_rear_m, car.body_front_m)
        )

    # -- time ---------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Time of the state (a grid point)."""
        return self.k * DT_S

    def advance_to(self, t_s: float) -> None:
        """Integrate to the first grid point at or after ``t_s``."""
        target = math.ceil(t_s / DT_S - _EPS_STEPS)
        n = target - self.k
        if n <= 0:
            return
        refused = kernels.integrate(
            self.state,
            self.v_target_m_s,
            self.delta_target_rad,
            self.tau_v_s,
            self.tau_delta_s,
            n,
            DT_S,
            self.car.wheelbase_m,
            0.5 * self.car.rear_track_m,
            self.terms.slip_s,
            self.walls,
            self.body,
            self.hist,
            self.k % HISTORY_STEPS,
        )
        self.k = target
        if refused:
            self.refused_steps += int(refused)
            if not self._in_contact:
                x, y, yaw = self.pose()
                self.collisions.append(Collision(self.t_s, x, y, yaw))
            self._in_contact = True
        elif (
            self._in_contact and self.clearance_m() > self.car.body_half_width_m + CONTACT_RELEASE_M
        ):
            self._in_contact = False  # the car has moved away from the wall: a new contact counts

    def clearance_m(self) -> float:
        """Distance from the car's body axis to the nearest wall."""
        s, car = self.state, self.car
        return float(
            kernels.body_clearance(
                s[kernels.X], s[kernels.Y], s[kernels.YAW], self.walls,
                car.body_rear_m, car.body_front_m,
            )
        )  # fmt: skip

    # -- commands -----------------------------------------------------------------------------
    def apply_command(self, throttle_pct: float, steering_pct: float, enabled: bool) -> None:
        """What motor and servo get from the next grid step on (see the module docstring)."""
        if not enabled:
            throttle_pct, steering_pct = 0.0, 0.0
        self.v_target_m_s = self.car.throttle_to_speed_m_s(throttle_pct)
        wheel_deg = self.car.steering_to_wheel_deg(steering_pct) + self.terms.steering_offset_deg
        self.delta_target_rad = math.radians(wheel_deg)
        self.reverse = bool(enabled and throttle_pct < 0)

    # -- truth --------------------------------------------------------------------------------
    @property
    def v_m_s(self) -> float:
        return float(self.state[kernels.V])

    @property
    def accel_m_s2(self) -> float:
        return float(self.state[kernels.ACCEL])

    @property
    def delta_rad(self) -> float:
        return float(self.state[kernels.DELTA])

    @property
    def yaw_rate_rad_s(self) -> float:
        return self.v_m_s * math.tan(self.delta_rad) / self.car.wheelbase_m

    def wheel_paths_m(self) -> tuple[float, float]:
        return float(self.state[kernels.PATH_L]), float(self.state[kernels.PATH_R])

    def pose(self) -> tuple[float, float, float]:
        """(x_m, y_m, yaw_rad) now; yaw wrapped to (-pi, pi]."""
        s = self.state
        return float(s[0]), float(s[1]), wrap_angle_atan2(float(s[2]))

    def check_history(self, t_first_s: float, t_last_s: float) -> None:
        """Refuse times the pose ring does not hold (newer than the state or > 8 s old)."""
        if (
            t_last_s > self.t_s + 1e-9
            or max(t_first_s, 0.0) < self.t_s - (HISTORY_STEPS - 2) * DT_S
        ):
            raise ValueError(
                f"pose wanted at t = {t_first_s:.4f}..{t_last_s:.4f} s, outside the history "
                f"{self.t_s - (HISTORY_STEPS - 2) * DT_S:.3f}..{self.t_s:.3f}"
            )

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        """(n, 3) poses at past times ``t_s`` (<= the state's time), linearly interpolated.

        Times before boot give the start pose; times older than the history are refused.
        """
        idx = np.maximum(np.asarray(t_s, dtype=np.float64) / DT_S, 0.0)
        i0 = np.floor(idx + _EPS_STEPS).astype(np.int64)
        if i0.size and (i0.max() > self.k or i0.min() < self.k - HISTORY_STEPS + 2):
            raise ValueError(
                f"pose wanted at t = {float(np.max(t_s)):.4f} / {float(np.min(t_s)):.4f} s, "
                f"outside the history {self.t_s - (HISTORY_STEPS - 2) * DT_S:.3f}..{self.t_s:.3f}"
            )
        frac = np.clip(idx - i0, 0.0, 1.0)
        i1 = np.minimum(i0 + 1, self.k)
        a = self.hist[i0 % HISTORY_STEPS, :3]
        b = self.hist[i1 % HISTORY_STEPS, :3]
        return a + (b - a) * frac[:, None]
