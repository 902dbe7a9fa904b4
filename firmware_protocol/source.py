"""What the fake STM32 samples: the :class:`SensorSource` protocol and its reading types.

The emulator (:mod:`firmware_protocol.stm32`) plays the firmware; a *source* plays the car and
its sensors.  Any object with these six methods is a source (structural typing, PEP 544):

``step(t_s)``
    Advance the car's physics to emulator time ``t_s`` (seconds since the emulator started;
    continuous across STM32 resets, so it is also the simulation clock).  Calls are
    non-decreasing in ``t_s``; the emulator calls ``step(t)`` before it samples anything at
    ``t`` and before it applies a command that took effect at ``t``.
``apply_command(throttle_pct, steering_pct, enabled)``
    What the firmware puts on motor and servo from now on, *after* clamping to -100..100,
    the deadman and FAILSAFE: ``enabled=False`` means neutral/brake (the emulator then passes
    0, 0).  Called only when the applied command changes.
``odometry() -> OdometryReading``
    The raw values for the ODOMETRY frame sampled now.  Pulse counts are cumulative since the
    last :meth:`reset` (never wrapped: the emulator wraps them mod 256).
``lidar_revolution(tick_t_s, n_bins) -> LidarReading``
    One RPLIDAR revolution whose bin 0 is measured at ``tick_t_s``; called right after
    ``step(tick_t_s)``, when the revolution starts and its header is sent.  The emulator reads
    ``ranges_mm[k]`` only after it has called ``step(t)`` with ``t >= tick_t_s + k * period /
    n_bins`` (when it sends the segment holding bin k), and ``invalid_samples`` only when it
    sends the trailer.  A source that models per-bin timing (the reference car's
    ``motion_skew`` effect) may therefore return the array first and fill bins in later
    ``step`` calls; an instantaneous scan simply fills it at once.
``status() -> StatusReading``
    Battery, IMU temperature and the *sensor* fault flags (imu/lidar/encoder fault,
    low_voltage).  The emulator ORs in the flags the firmware itself owns (cmd_timeout,
    watchdog_reset, can_error_passive).
``reset()``
    The STM32 was power-cycled or reset: restart the pulse counters.  The car itself (pose,
    speed) keeps going; the emulator follows with ``apply_command(0, 0, False)``.

:class:`CircleSource` is the built-in source: a car standing still, or driving (obeying the
commands through an exact-arc kinematic bicycle) in a rectangular room with one pillar, with the
reference car's sensor model (docs/reference-car.md: gyro noise 0.1 deg/s, 131 LSB per deg/s,
wheel speed noise 1 cm/s truncated, Hall pulses every 0.0204 m per rear wheel, lidar range noise
1 % with 1 % misses and 0.15..12 m limits).  It has no lags and no effects: it is a plain,
deterministic car for tests and the first demo; :class:`CircleSource.circle_command` gives the
command that drives the circle it starts on.  The full simulator, ``carslam.sim.SimSource``,
implements the same protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = [
    "CircleSource",
    "LidarReading",
    "OdometryReading",
    "SensorSource",
    "StatusReading",
]


@dataclass(frozen=True)
class OdometryReading:
    """Raw ODOMETRY values sampled at one instant (the emulator adds tick, counter, CRC)."""

    gyro_z_lsb: int  #: yaw rate, 1/131 deg/s per LSB, counter-clockwise positive, int16
    wheel_speed_cm_s: int  #: speed magnitude, cm/s, 0..255 (the source truncates/saturates)
    pulses_left: int  #: cumulative Hall pulses of the left rear wheel since reset (>= 0)
    pulses_right: int  #: cumulative Hall pulses of the right rear wheel since reset (>= 0)
    reverse: bool = False  #: the motor is commanded in reverse


@dataclass(eq=False)
class LidarReading:
    """One revolution.  Mutable on purpose: see ``lidar_revolution`` in the module docstring."""

    ranges_mm: npt.NDArray[np.uint16]  #: (n_bins,) range of bin k in mm, 0 = no return
    invalid_samples: int = 0  #: RPLIDAR samples the firmware discarded (0..65535)


@dataclass(frozen=True)
class StatusReading:
    """Sensor-side STATUS values."""

    battery_mv: int = 7400  #: battery voltage, mV (0..65535)
    imu_temp_degc: int = 35  #: MPU-9250 die temperature, degC (-128..127)
    fault_flags: int = 0  #: sensor fault bits (FaultFlag values: imu/lidar/encoder, low_voltage)


@runtime_checkable
class SensorSource(Protocol):
    """The car and its sensors as the fake STM32 samples them (see the module docstring)."""

    def step(self, t_s: float) -> None: ...

    def apply_command(self, throttle_pct: float, steering_pct: float, enabled: bool) -> None: ...

    def odometry(self) -> OdometryReading: ...

    def lidar_revolution(self, tick_t_s: float, n_bins: int) -> LidarReading: ...

    def status(self) -> StatusReading: ...

    def reset(self) -> None: ...


# ---------------------------------------------------------------------------------------------
# The built-in source

#: reference car (docs/reference-car.md)
WHEELBASE_M = 0.26
REAR_TRACK_M = 0.16
PULSE_M = 0.0204  #: wheel path per Hall pulse (0.204 m circumference / 10 magnets)
LIDAR_MOUNT_X_M = 0.10
GYRO_LSB_PER_DPS = 131.0
GYRO_NOISE_DPS = 0.1
WHEEL_SPEED_NOISE_CM_S = 1.0
RANGE_NOISE_FRACTION = 0.01
MISS_PROBABILITY = 0.01
RANGE_MIN_M = 0.15
RANGE_MAX_M = 12.0
MAX_WHEEL_ANGLE_RAD = math.radians(45.0)
PILLAR_HALF_SIDE_M = 0.2  #: the room's square pillar is 0.4 m a side
WALL_CLEARANCE_M = 0.15  #: the car stops (collides) this close to a wall or the pillar
#: throttle instruction (percent) -> speed (m/s), thesis Table 6.3 extended linearly to 100
THROTTLE_PCT = (0.0, 5.0, 10.0, 15.0, 20.0, 100.0)
SPEED_M_S = (0.0, 0.0982, 0.233, 0.36, 0.49, 2.45)


def throttle_to_speed_m_s(throttle_pct: float) -> float:
    """Reference throttle table, symmetric for reverse."""
    speed = float(np.interp(abs(throttle_pct), THROTTLE_PCT, SPEED_M_S))
    return math.copysign(speed, throttle_pct) if throttle_pct else 0.0


def speed_to_throttle_pct(speed_m_s: float) -> float:
    """Inverse of :func:`throttle_to_speed_m_s`."""
    pct = float(np.interp(abs(speed_m_s), SPEED_M_S, THROTTLE_PCT))
    return math.copysign(pct, speed_m_s) if speed_m_s else 0.0


def room_walls(width_m: float, height_m: float) -> npt.NDArray[np.float64]:
    """The four walls of a ``width_m`` x ``height_m`` room with a corner at the origin,
    plus a 0.4 m square pillar (it breaks the room's symmetry for scan matching)."""
    w, h = width_m, height_m
    (px, py), s = pillar_centre(w, h), PILLAR_HALF_SIDE_M
    return np.array(
        [
            [0.0, 0.0, w, 0.0],
            [w, 0.0, w, h],
            [w, h, 0.0, h],
            [0.0, h, 0.0, 0.0],
            [px - s, py - s, px + s, py - s],
            [px + s, py - s, px + s, py + s],
            [px + s, py + s, px - s, py + s],
            [px - s, py + s, px - s, py - s],
        ],
        dtype=np.float64,
    )


def pillar_centre(width_m: float, height_m: float) -> tuple[float, float]:
    """Centre of the pillar of :func:`room_walls`: it scales with the room."""
    return 0.75 * width_m, 0.72 * height_m


def circle_pillar_clearance_m(
    width_m: float, height_m: float, centre_m: tuple[float, float], radius_m: float
) -> float:
    """How close (m) a circle round ``centre_m`` comes to the pillar of :func:`room_walls`.

    Measured the way :class:`CircleSource` tests a collision: the larger of the x and y gaps
    between the car's position and the pillar's sides, at its closest (0 if the circle
    crosses the pillar).  A car on the circle clears the pillar iff this is at least
    ``WALL_CLEARANCE_M``.
    """
    px, py = pillar_centre(width_m, height_m)
    theta = np.linspace(0.0, 2.0 * math.pi, 36_000, endpoint=False)
    dx = np.abs(centre_m[0] + radius_m * np.cos(theta) - px)
    dy = np.abs(centre_m[1] + radius_m * np.sin(theta) - py)
    return max(0.0, float(np.min(np.maximum(dx, dy))) - PILLAR_HALF_SIDE_M)


def ray_cast(
    origin_xy: tuple[float, float],
    angles_rad: npt.NDArray[np.float64],
    walls: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """Distance from ``origin_xy`` along each world angle to the nearest wall (inf: none).

    Ray ``o + t d`` against segment ``a + u (b - a)``: with ``e = b - a``, ``w = a - o`` and
    ``den = d x e``, ``t = (w x e) / den`` and ``u = (w x d) / den``; a hit needs ``t > 0``
    and ``0 <= u <= 1`` (2-D cross product ``p x q = p_x q_y - p_y q_x``).
    """
    dx = np.cos(angles_rad)[:, None]
    dy = np.sin(angles_rad)[:, None]
    ex = (walls[:, 2] - walls[:, 0])[None, :]
    ey = (walls[:, 3] - walls[:, 1])[None, :]
    wx = (walls[:, 0] - origin_xy[0])[None, :]
    wy = (walls[:, 1] - origin_xy[1])[None, :]
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * ey - wy * ex) / den
        u = (wx * dy - wy * dx) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
    t = np.where(hit, t, np.inf)
    return np.asarray(t.min(axis=1), dtype=np.float64)


class CircleSource:
    """A car standing or driving a circle in a rectangular room (see the module docstring).

    ``mode="circle"`` obeys the commands (speed from the reference throttle table, yaw rate
    ``v tan(delta) / wheelbase``, no lags) and starts on the circle of ``radius_m`` around the
    room's centre, heading counter-clockwise, so :meth:`circle_command` drives it round;
    ``mode="stand"`` ignores the commands and stands at the room's centre.  If the car would
    come closer than 0.15 m to a wall it stops there (and ``collided`` becomes true).
    ``noise=False`` gives exact, noise-free readings.  The pulse counters and noise streams are
    seeded: the same seed and commands give the same readings.
    """

    def __init__(
        self,
        *,
        mode: str = "circle",
        room_m: tuple[float, float] = (6.0, 4.0),
        radius_m: float = 1.0,
        speed_m_s: float = 0.36,
        noise: bool = True,
        seed: int = 0,
        battery_mv: int = 7400,
        imu_temp_degc: int = 35,
    ) -> None:
        if mode not in ("circle", "stand"):
            raise ValueError(f"CircleSource mode must be 'circle' or 'stand', got {mode!r}")
        width_m, height_m = room_m
        if not (width_m > 1.0 and height_m > 1.0):
            raise ValueError(f"room_m must be larger than 1 x 1 m, got {room_m!r}")
        if mode == "circle" and not (0.3 <= radius_m <= min(width_m, height_m) / 2 - 0.3):
            raise ValueError(
                f"radius_m={radius_m} does not fit the {width_m} x {height_m} m room "
                "(0.3 m clearance to the walls)"
            )
        self.mode = mode
        self.room_m = (float(width_m), float(height_m))
        self.radius_m = float(radius_m)
        self.speed_m_s = float(speed_m_s)
        self.noise = noise
        self.walls = room_walls(width_m, height_m)
        self.battery_mv = battery_mv
        self.imu_temp_degc = imu_temp_degc
        self._rng_gyro = np.random.default_rng([seed, 1])
        self._rng_speed = np.random.default_rng([seed, 2])
        self._rng_lidar = np.random.default_rng([seed, 3])
        cx, cy = width_m / 2, height_m / 2
        if mode == "circle":
            # on the circle's bottom, heading +x: counter-clockwise round the centre
            self.x_m, self.y_m, self.yaw_rad = cx, cy - radius_m, 0.0
        else:
            self.x_m, self.y_m, self.yaw_rad = cx, cy, 0.0
        self.t_s = 0.0
        self.v_m_s = 0.0
        self.yaw_rate_rad_s = 0.0
        self.reverse = False
        self.collided = False
        self._path_left_m = 0.0
        self._path_right_m = 0.0

    # -- the commands that drive the circle ---------------------------------------------------
    def circle_command(self) -> tuple[int, int]:
        """(throttle_pct, steering_pct) that drives the starting circle counter-clockwise."""
        delta = math.atan(WHEELBASE_M / self.radius_m)
        steering = round(100.0 * delta / MAX_WHEEL_ANGLE_RAD)
        return round(speed_to_throttle_pct(self.speed_m_s)), int(steering)

    def pillar_clearance_m(self) -> float:
        """How close (m) the circle that :meth:`circle_command` drives comes to the pillar.

        That circle is the starting one up to the steering command's rounding (1.013 m for
        the 1 m default); below ``WALL_CLEARANCE_M`` the car collides with the pillar."""
        _, steering = self.circle_command()
        radius_m = WHEELBASE_M / math.tan(MAX_WHEEL_ANGLE_RAD * steering / 100.0)
        w, h = self.room_m
        # it starts at the bottom of the starting circle heading +x and turns left
        centre_m = (w / 2, h / 2 - self.radius_m + radius_m)
        return circle_pillar_clearance_m(w, h, centre_m, radius_m)

    # -- SensorSource -------------------------------------------------------------------------
    def step(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt < 0:
            raise ValueError(f"step({t_s}) goes back in time (source is at {self.t_s})")
        if dt == 0:
            return
        self.t_s = t_s
        v, w = self.v_m_s, self.yaw_rate_rad_s
        if v == 0.0:
            return
        # exact arc over dt (v, w constant between commands)
        yaw0 = self.yaw_rad
        if abs(w) < 1e-12:
            nx = self.x_m + v * dt * math.cos(yaw0)
            ny = self.y_m + v * dt * math.sin(yaw0)
        else:
            nx = self.x_m + v / w * (math.sin(yaw0 + w * dt) - math.sin(yaw0))
            ny = self.y_m - v / w * (math.cos(yaw0 + w * dt) - math.cos(yaw0))
        if not self._clear_of_walls(nx, ny):
            self.collided = True
            self.v_m_s = 0.0
            self.yaw_rate_rad_s = 0.0
            return
        self.x_m, self.y_m = nx, ny
        self.yaw_rad = math.atan2(math.sin(yaw0 + w * dt), math.cos(yaw0 + w * dt))
        half = REAR_TRACK_M / 2
        self._path_left_m += abs(v - w * half) * dt
        self._path_right_m += abs(v + w * half) * dt

    def _clear_of_walls(self, x_m: float, y_m: float) -> bool:
        w, h = self.room_m
        c = WALL_CLEARANCE_M
        if not (c <= x_m <= w - c and c <= y_m <= h - c):
            return False
        px, py = pillar_centre(w, h)
        reach_m = PILLAR_HALF_SIDE_M + c
        return not (abs(x_m - px) < reach_m and abs(y_m - py) < reach_m)

    def apply_command(self, throttle_pct: float, steering_pct: float, enabled: bool) -> None:
        if self.mode == "stand" or not enabled or self.collided:
            self.v_m_s, self.yaw_rate_rad_s, self.reverse = 0.0, 0.0, False
            return
        self.v_m_s = throttle_to_speed_m_s(float(throttle_pct))
        delta = MAX_WHEEL_ANGLE_RAD * float(steering_pct) / 100.0
        self.yaw_rate_rad_s = self.v_m_s * math.tan(delta) / WHEELBASE_M
        self.reverse = throttle_pct < 0

    def odometry(self) -> OdometryReading:
        rate_dps = math.degrees(self.yaw_rate_rad_s)
        speed_cm_s = abs(self.v_m_s) * 100.0
        if self.noise:
            rate_dps += float(self._rng_gyro.normal(0.0, GYRO_NOISE_DPS))
            speed_cm_s = abs(
                speed_cm_s + float(self._rng_speed.normal(0.0, WHEEL_SPEED_NOISE_CM_S))
            )
        gyro = round(max(-250.0, min(250.0, rate_dps)) * GYRO_LSB_PER_DPS)
        gyro = max(-32768, min(32767, gyro))
        return OdometryReading(
            gyro_z_lsb=gyro,
            wheel_speed_cm_s=min(255, int(speed_cm_s)),
            pulses_left=int(self._path_left_m / PULSE_M + 1e-9),
            pulses_right=int(self._path_right_m / PULSE_M + 1e-9),
            reverse=self.reverse,
        )

    def lidar_revolution(self, tick_t_s: float, n_bins: int) -> LidarReading:
        if n_bins <= 0:
            raise ValueError(f"n_bins must be positive, got {n_bins}")
        ox = self.x_m + LIDAR_MOUNT_X_M * math.cos(self.yaw_rad)
        oy = self.y_m + LIDAR_MOUNT_X_M * math.sin(self.yaw_rad)
        angles = self.yaw_rad + 2.0 * math.pi * np.arange(n_bins, dtype=np.float64) / n_bins
        ranges_m = ray_cast((ox, oy), angles, self.walls)
        if self.noise:
            ranges_m = ranges_m + self._rng_lidar.normal(0.0, 1.0, n_bins) * (
                RANGE_NOISE_FRACTION * np.where(np.isfinite(ranges_m), ranges_m, 0.0)
            )
            missed = self._rng_lidar.random(n_bins) < MISS_PROBABILITY
        else:
            missed = np.zeros(n_bins, dtype=bool)
        valid = np.isfinite(ranges_m) & (ranges_m >= RANGE_MIN_M) & (ranges_m <= RANGE_MAX_M)
        valid &= ~missed
        mm = np.where(valid, np.round(np.where(valid, ranges_m, 0.0) * 1000.0), 0.0)
        return LidarReading(ranges_mm=mm.astype(np.uint16), invalid_samples=int(missed.sum()))

    def status(self) -> StatusReading:
        # a slowly discharging 2S LiPo: 0.5 mV per second of uptime, floored at 6.6 V
        battery = max(6600, int(self.battery_mv - 0.5 * self.t_s))
        return StatusReading(battery_mv=battery, imu_temp_degc=self.imu_temp_degc, fault_flags=0)

    def reset(self) -> None:
        self._path_left_m = 0.0
        self._path_right_m = 0.0

    # -- truth for tests and recordings ---------------------------------------------------------
    def pose(self) -> tuple[float, float, float]:
        """True pose of the rear-axle centre: (x_m, y_m, yaw_rad)."""
        return self.x_m, self.y_m, self.yaw_rad

    def world(self) -> dict[str, object]:
        """The room in the recorded-drive ``world.json`` form."""
        return {
            "dimensions": list(self.room_m),
            "walls": self.walls.tolist(),
            "start_pose": [self.x_m, self.y_m, self.yaw_rad],
        }
