"""Drive a SimSource directly (no emulator) and collect every signal, for the sim tests."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from carslam.sim.effects import Effect
from carslam.sim.model import CarModel
from carslam.sim.source import SimSource
from carslam.sim.world import World, box_walls

PERIOD_S = 0.18182  #: the header's revolution period (18182 x 10 us)

Command = tuple[float, float, bool]


def box_world(
    width_m: float = 6.0, height_m: float = 4.0, start: tuple[float, float, float] = (1.0, 2.0, 0.0)
) -> World:
    walls = np.array(box_walls(0.0, 0.0, width_m, height_m), dtype=np.float64)
    return World("box", (width_m, height_m), walls, start)


@dataclass
class Signals:
    t_s: list[float] = field(default_factory=list)
    gyro: list[int] = field(default_factory=list)
    wheel: list[int] = field(default_factory=list)
    pulses: list[tuple[int, int]] = field(default_factory=list)
    truth: list[tuple[float, float, float]] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    scans: list[np.ndarray] = field(default_factory=list)
    scan_t_s: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "gyro": np.array(self.gyro),
            "wheel": np.array(self.wheel),
            "pulses": np.array(self.pulses),
            "truth": np.array(self.truth),
            "lidar": np.array(self.scans),
        }


def run_source(
    world: World,
    profile: str = "noisy",
    effects: Iterable[Effect] = (),
    commands: Callable[[float], Command] = lambda t: (0.0, 0.0, False),
    duration_s: float = 3.0,
    seed: int = 7,
    lidar: bool = True,
    step_s: float = 0.01,
    n_bins: int = 360,
    model: CarModel | None = None,
) -> tuple[Signals, SimSource]:
    """Emulator-like loop: commands every 20 ms, odometry every 10 ms, a scan per period."""
    model = model or CarModel.from_profile(profile, effects)
    src = SimSource(world, model, seed=seed)
    src.lidar.period_s = PERIOD_S
    sig = Signals()
    pending: list[tuple[float, object]] = []
    n_steps = round(duration_s / step_s)
    next_scan = 0
    last_cmd: Command | None = None
    for k in range(n_steps + 1):
        t = k * step_s
        # scans whose header falls in (t - step, t]
        while lidar and next_scan * PERIOD_S <= t + 1e-9:
            ts = next_scan * PERIOD_S
            src.step(ts)
            pending.append((ts, src.lidar_revolution(ts, n_bins)))
            next_scan += 1
        src.step(t)
        if k % 2 == 0:
            cmd = commands(t)
            if cmd != last_cmd:
                src.apply_command(*cmd)
                last_cmd = cmd
        od = src.odometry()
        sig.t_s.append(t)
        sig.gyro.append(od.gyro_z_lsb)
        sig.wheel.append(od.wheel_speed_cm_s)
        sig.pulses.append((od.pulses_left, od.pulses_right))
        sig.truth.append(src.pose())
        sig.v.append(src.vehicle.v_m_s)
        while pending and pending[0][0] + PERIOD_S <= t + 1e-9:
            ts, reading = pending.pop(0)
            sig.scans.append(reading.ranges_mm.copy())  # type: ignore[attr-defined]
            sig.scan_t_s.append(ts)
    return sig, src
