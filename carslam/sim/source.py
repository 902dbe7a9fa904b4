"""``SimSource``: the full simulator of the reference car as a fake-STM32 sensor source.

It implements :class:`firmware_protocol.source.SensorSource` (docs/architecture.md) on top of
:class:`~carslam.sim.vehicle.Vehicle` (the car's true motion on a 1 ms grid) and the sensor
models of :mod:`carslam.sim.sensors`, with the profile, reference-parameter overrides and
effect terms of a :class:`~carslam.sim.model.CarModel`.  The STM32 clock is the simulation
clock: ``step(t_s)`` with t = seconds since boot.

Lidar revolutions are filled in bin by bin as the simulation reaches each bin's measuring time
(the protocol allows it: the emulator reads bin k only after ``step(t)`` with t past it), so
``motion_skew`` is exact, not predicted (``lidar_latency`` must be >= 0: the past is known).

With a ``drive`` the source also plays the host: :meth:`host_command` gives the DRIVE_CMD the
simulated host sends at ``t`` (from a command script or the pure-pursuit driver on the true
pose).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.errors import SimulationError
from carslam.sim import kernels
from carslam.sim.drives import AnyDrive, DriveCommand
from carslam.sim.model import CarModel
from carslam.sim.obstacles import MovingObstacles
from carslam.sim.sensors import Gyro, Lidar, Revolution, WheelEncoders, noise_streams
from carslam.sim.vehicle import Collision, Vehicle
from carslam.sim.world import World
from firmware_protocol.frames import FaultFlag
from firmware_protocol.source import LidarReading, OdometryReading, StatusReading

TRUTH_PERIOD_S = 0.010  #: truth rate of recordings: 100 Hz


@dataclass(frozen=True)
class ScanSnapshot:
    """A finished revolution with its truth, for plots and tests."""

    tick_t_s: float
    ranges_mm: npt.NDArray[np.uint16]
    true_range_m: npt.NDArray[np.float64]
    poses: npt.NDArray[np.float64]  #: (n, 3) true pose of the car when each bin was measured


class SimSource:
    """The simulated car (see the module docstring)."""

    def __init__(
        self,
        world: World,
        model: CarModel | None = None,
        drive: AnyDrive | None = None,
        seed: int = 0,
    ) -> None:
        self.world = world
        self.model = model or CarModel()
        self.drive = drive
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise SimulationError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = seed
        self.car = self.model.car
        kernels.warm_up()
        self.terms = self.model.terms()
        self.vehicle = Vehicle(self.car, self.terms, world)
        if self.vehicle.start_clearance_m < self.car.body_half_width_m:
            x, y, yaw = world.start_pose
            raise SimulationError(
                f"world {world.name}: the start pose ({x:.2f}, {y:.2f}, {yaw:.2f}) puts the car "
                f"into a wall (clearance {self.vehicle.start_clearance_m:.3f} m)"
            )
        rng = noise_streams(self.seed)
        self.gyro = Gyro(self.car, self.terms, rng["gyro"])
        self.encoders = WheelEncoders(self.car, self.terms, rng["wheel_speed"])
        self.lidar = Lidar(self.car, self.terms, world, rng["lidar_range"], rng["lidar_miss"])
        self._t_s = 0.0
        self.resets = 0
        #: simulation time of the STM32's last boot (0, then the time of each reset): the
        #: gyro's bias drift runs on seconds since boot (docs/reference-car.md)
        self.boot_s = 0.0
        # (t_s, x_m, y_m, yaw_rad) published after each step, for readers on other threads
        self._snapshot_lock = threading.Lock()
        self._snapshot = (0.0, *self.vehicle.pose())
        #: called with (t_s, x_m, y_m, yaw_rad) at every 10 ms of simulation time reached
        self.truth_listener: Callable[[float, float, float, float], None] | None = None
        self._truth_k = 0
        #: the world's people and boxes (None: a world without ``obstacles``)
        self.obstacles = MovingObstacles.from_world(world)
        if self.obstacles is not None:
            self.vehicle.walls = self.lidar.walls = self.obstacles.walls

    # -- SensorSource -------------------------------------------------------------------------
    def step(self, t_s: float) -> None:
        if t_s < self._t_s - 1e-9:
            raise SimulationError(f"step({t_s}) goes back in time (simulation is at {self._t_s})")
        self._t_s = max(self._t_s, float(t_s))
        if self.obstacles is not None:
            car = self.car
            walls = self.obstacles.step(
                self._t_s,
                self.vehicle.pose(),
                (car.body_rear_m, car.body_front_m, car.body_half_width_m),
            )
            self.vehicle.walls = self.lidar.walls = walls
        self.vehicle.advance_to(self._t_s)
        snapshot = (self._t_s, *self.vehicle.pose())
        with self._snapshot_lock:
            self._snapshot = snapshot
        if self.lidar.pending:
            self.lidar.fill(self.vehicle)
        if self.truth_listener is not None:
            self._emit_truth()

    def _emit_truth(self) -> None:
        last = math.floor(self._t_s / TRUTH_PERIOD_S + 1e-6)
        if last < self._truth_k:
            return
        ks = np.arange(self._truth_k, last + 1)
        poses = self.vehicle.poses_at(ks * TRUTH_PERIOD_S)
        self._truth_k = last + 1
        assert self.truth_listener is not None
        for k, (x, y, yaw) in zip(ks.tolist(), poses.tolist()):
            self.truth_listener(k * TRUTH_PERIOD_S, x, y, math.atan2(math.sin(yaw), math.cos(yaw)))

    def apply_command(self, throttle_pct: float, steering_pct: float, enabled: bool) -> None:
        self.vehicle.apply_command(throttle_pct, steering_pct, enabled)

    def odometry(self) -> OdometryReading:
        v = self.vehicle
        left, right = self.encoders.pulses(v.wheel_paths_m())
        return OdometryReading(
            gyro_z_lsb=self.gyro.sample_lsb(v.yaw_rate_rad_s, self._t_s - self.boot_s),
            wheel_speed_cm_s=self.encoders.speed_cm_s(v.v_m_s, v.accel_m_s2),
            pulses_left=left,
            pulses_right=right,
            reverse=v.reverse,
        )

    def lidar_revolution(self, tick_t_s: float, n_bins: int) -> LidarReading:
        if tick_t_s > self.vehicle.t_s + 1e-9:
            self.step(tick_t_s)
        rev = self.lidar.start(tick_t_s, n_bins)
        self.lidar.fill(self.vehicle)
        return rev.reading

    def status(self) -> StatusReading:
        car = self.car
        battery = max(car.battery_empty_mv, car.battery_mv - car.battery_drain_mv_per_s * self._t_s)
        flags = int(FaultFlag.LOW_VOLTAGE) if battery < car.low_voltage_mv else 0
        return StatusReading(
            battery_mv=max(0, min(0xFFFF, int(battery))),
            imu_temp_degc=round(car.imu_temp_degc),
            fault_flags=flags,
        )

    def reset(self) -> None:
        """The STM32 restarts now: pulse counters from 0, the gyro's time since boot from 0."""
        self.resets += 1
        self.boot_s = self._t_s
        self.encoders.reset(self.vehicle.wheel_paths_m())

    # -- truth and host -----------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self._t_s

    def pose(self) -> tuple[float, float, float]:
        """True pose of the rear-axle centre now: (x_m, y_m, yaw_rad).

        Only for the thread that steps the source; another thread uses :meth:`snapshot`.
        """
        return self.vehicle.pose()

    def snapshot(self) -> tuple[float, tuple[float, float, float]]:
        """``(t_s, (x_m, y_m, yaw_rad))`` as of the last completed step; safe from any thread.

        The integrator writes the vehicle state in place without the GIL, so reading it from
        another thread mid-step can mix coordinates of different steps; the snapshot is
        published under a lock after each step.
        """
        with self._snapshot_lock:
            t_s, x, y, yaw = self._snapshot
        return t_s, (x, y, yaw)

    def pose_at(self, t_s: float) -> tuple[float, float, float]:
        """True pose at a past time (up to 8 s back)."""
        x, y, yaw = self.vehicle.poses_at(np.array([t_s]))[0]
        return float(x), float(y), math.atan2(math.sin(yaw), math.cos(yaw))

    @property
    def collisions(self) -> list[Collision]:
        return self.vehicle.collisions

    def last_scan(self) -> ScanSnapshot | None:
        rev: Revolution | None = self.lidar.last_complete
        if rev is None:
            return None
        return ScanSnapshot(
            rev.tick_t_s, rev.reading.ranges_mm.copy(), rev.true_range_m.copy(), rev.poses.copy()
        )

    def host_command(self, t_s: float) -> DriveCommand | None:
        """The command the simulated host sends at ``t_s`` (None without a drive).

        The driver steers on the pose of :meth:`snapshot` (the host may run on its own thread).
        """
        if self.drive is None:
            return None
        return self.drive.command(t_s, self.snapshot()[1])
