"""The reference car's sensors (docs/reference-car.md, "Sensors"), each with its own noise stream.

Every sensor draws from its own seeded ``np.random.Generator`` and draws the same numbers per
sample whatever the effects, so switching an effect on changes its own signal and leaves every
other signal bit-identical.

Gyro z
    ``gyro_dps = prod(scale) * w + sum(offsets(t)) + N(0, 0.1)``; clamped to +-250 deg/s,
    times 131 LSB per deg/s, rounded to int16.
Wheel speed
    ``trunc(abs(scale * 100 * v_seen + N(0, 1.0)))`` cm/s, at most 255, with
    ``v_seen = |v| + slip_s |a|``.
Hall pulses
    ``floor(wheel path / 0.0204 m)`` of each rear wheel since the last reset (never scaled).
Lidar (RPLIDAR A1)
    360 bins at 5.5 Hz; bin k's beam at ``yaw + mount_yaw + offset + k 2 pi / n`` from the
    lidar mount, measured at ``T - latency`` (all bins; ``motion_skew``: plus ``k period / n``).
    The true range ``r`` (ray cast to the walls) becomes ``r + bias + 0.01 r N(0, 1)``; outside
    0.15..12 m it reads 0; the bin misses (reads 0) with probability
    ``min(1, 0.01 + dropout terms)``; rounded to 1 mm.  Per revolution ``n`` normals and ``n``
    uniforms are drawn at once, so the noise does not depend on when a bin is filled in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from carslam.sim import kernels
from carslam.sim.effects import Terms
from carslam.sim.model import CarParams
from carslam.sim.vehicle import DT_S, Vehicle
from carslam.sim.world import World
from firmware_protocol.source import LidarReading

#: order of the noise streams spawned from the seed (never reorder: recordings depend on it)
STREAMS = ("gyro", "wheel_speed", "lidar_range", "lidar_miss", "status")


def noise_streams(seed: int) -> dict[str, np.random.Generator]:
    """One independent generator per sensor, all derived from ``seed``."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.Generator(np.random.PCG64(s)) for name, s in zip(STREAMS, children)}


class Gyro:
    def __init__(self, car: CarParams, terms: Terms, rng: np.random.Generator) -> None:
        self.car, self.terms, self.rng = car, terms, rng

    def sample_lsb(self, yaw_rate_rad_s: float, t_s: float) -> int:
        z = float(self.rng.standard_normal())
        dps = self.terms.gyro_scale * math.degrees(yaw_rate_rad_s)
        dps += self.terms.gyro_offset_dps(t_s) + self.car.gyro_noise_dps * z
        limit = self.car.gyro_range_dps
        lsb = round(min(limit, max(-limit, dps)) * self.car.gyro_lsb_per_dps)
        return max(-32768, min(32767, lsb))


class WheelEncoders:
    """Firmware speed estimate and the two Hall pulse counters."""

    def __init__(self, car: CarParams, terms: Terms, rng: np.random.Generator) -> None:
        self.car, self.terms, self.rng = car, terms, rng
        self.path_at_reset_m = (0.0, 0.0)

    def speed_cm_s(self, v_m_s: float, accel_m_s2: float) -> int:
        z = float(self.rng.standard_normal())
        v_seen = abs(v_m_s) + self.terms.slip_s * abs(accel_m_s2)
        cm = abs(
            self.terms.wheel_speed_scale * 100.0 * v_seen + self.car.wheel_speed_noise_cm_s * z
        )
        return min(255, int(cm))

    def pulses(self, paths_m: tuple[float, float]) -> tuple[int, int]:
        pulse = self.car.pulse_m
        left = math.floor((paths_m[0] - self.path_at_reset_m[0]) / pulse + 1e-9)
        right = math.floor((paths_m[1] - self.path_at_reset_m[1]) / pulse + 1e-9)
        return max(0, left), max(0, right)

    def reset(self, paths_m: tuple[float, float]) -> None:
        self.path_at_reset_m = paths_m


@dataclass(eq=False)
class Revolution:
    """A revolution being measured: bins are filled in as the simulation reaches their times."""

    reading: LidarReading
    tick_t_s: float
    bin_t_s: npt.NDArray[np.float64]  #: (n,) when each bin is measured
    z: npt.NDArray[np.float64]  #: (n,) standard normals (range noise)
    u: npt.NDArray[np.float64]  #: (n,) uniforms (misses)
    filled: npt.NDArray[np.bool_]
    next_bin: int = 0  #: bins before this one are filled (bin times increase with k)
    true_range_m: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    poses: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def complete(self) -> bool:
        return bool(self.filled.all())


class Lidar:
    """The RPLIDAR A1 model; see the module docstring."""

    def __init__(
        self,
        car: CarParams,
        terms: Terms,
        world: World,
        rng_range: np.random.Generator,
        rng_miss: np.random.Generator,
    ) -> None:
        self.car, self.terms, self.world = car, terms, world
        #: what the rays hit: the world's walls (plus moving obstacles, if any)
        self.walls = world.walls
        self.rng_range, self.rng_miss = rng_range, rng_miss
        #: revolution period as the header carries it (10 us units: 0.18182 s at 5.5 Hz)
        self.period_10us = round(1e5 / car.lidar_rate_hz)
        self.period_s = self.period_10us * 1e-5
        self.pending: list[Revolution] = []
        self.last_complete: Revolution | None = None
        self._mount = np.array(car.lidar_mount, dtype=np.float64)
        self._p_base = np.full(4096, car.lidar_miss_probability)

    def start(self, tick_t_s: float, n_bins: int) -> Revolution:
        if n_bins <= 0:
            raise ValueError(f"n_bins must be positive, got {n_bins}")
        k = np.arange(n_bins, dtype=np.float64)
        t = np.full(n_bins, tick_t_s - self.terms.lidar_latency_s)
        if self.terms.lidar_motion_skew:
            t = t + k * self.period_s / n_bins
        rev = Revolution(
            reading=LidarReading(ranges_mm=np.zeros(n_bins, dtype=np.uint16), invalid_samples=0),
            tick_t_s=tick_t_s,
            bin_t_s=t,
            z=self.rng_range.standard_normal(n_bins),
            u=self.rng_miss.random(n_bins),
            filled=np.zeros(n_bins, dtype=bool),
            true_range_m=np.full(n_bins, np.inf),
            poses=np.zeros((n_bins, 3)),
        )
        self.pending.append(rev)
        return rev

    def fill(self, vehicle: Vehicle) -> None:
        """Measure every pending bin whose time the vehicle has reached."""
        now = vehicle.t_s + 1e-9
        still: list[Revolution] = []
        for rev in self.pending:
            end = int(np.searchsorted(rev.bin_t_s, now, side="right"))
            if end > rev.next_bin:
                self._measure(rev, rev.next_bin, end, vehicle)
                rev.next_bin = end
            if rev.complete:
                self.last_complete = rev
            else:
                still.append(rev)
        self.pending = still

    def _measure(self, rev: Revolution, start: int, end: int, vehicle: Vehicle) -> None:
        car, terms = self.car, self.terms
        n = rev.filled.size
        t = rev.bin_t_s[start:end]
        vehicle.check_history(float(t[0]), float(t[-1]))
        bins = np.arange(start, end, dtype=np.int64)
        poses = rev.poses[start:end]
        r_true = rev.true_range_m[start:end]
        incidence = np.empty(end - start)
        kernels.lidar_geometry(
            vehicle.hist, vehicle.k, DT_S, t, bins, n, self._mount,
            terms.lidar_yaw_offset_rad, self.walls, poses, r_true, incidence,
        )  # fmt: skip
        if terms.has_dropout:
            hit = np.isfinite(r_true)
            p_miss = car.lidar_miss_probability + terms.extra_miss_probability(
                np.where(hit, r_true, np.inf), incidence
            )
        else:
            p_miss = self._p_base[: end - start]
        rev.reading.invalid_samples += int(
            kernels.lidar_readout(
                r_true, rev.z[start:end], rev.u[start:end], p_miss, terms.lidar_range_bias_m,
                car.lidar_range_noise, car.lidar_range_min_m, car.lidar_range_max_m,
                rev.reading.ranges_mm[start:end],
            )
        )  # fmt: skip
        rev.filled[start:end] = True
