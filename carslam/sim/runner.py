"""Offline simulation: the fake STM32 on a :class:`SimSource`, in simulated time, to a recording.

The loop plays both sides of the bus as fast as it can.  The STM32 side is
:class:`firmware_protocol.stm32.Stm32Emulator` sampling the simulator; the host side is
:class:`carslam.sim.host.SimHost` -- the daemon's teleop controller fed by the drive (a command
script, the pure-pursuit driver, recorded commands): DRIVE_CMD every 20 ms, HOST_HEARTBEAT at
10 Hz and AUX_CMD on change and every 500 ms (brake light on while the commanded throttle is
0).  Host frames are handled by the emulator *and* written to the recording, so ``can.log``
holds every frame both sides put on the bus.  The host's tick is at 2.5 ms + k 20 ms (its
frames of a tick in the order DRIVE_CMD, AUX_CMD, HOST_HEARTBEAT), never at the same instant as
an STM32 frame.  The emulator runs at the model's lidar rate (``lidar_rate_hz`` -> the header's
period in 10 us units).

Clock: message timestamps are seconds of simulation time (the emulator's ``t0`` = 0), the
truth (``truth.csv``, 100 Hz at k 10 ms) is on the same clock.  ``meta.json`` describes the car
(``wheelbase_m``, ``lidar_mount``), the model (``profile``, ``car`` overrides, ``effects``),
``seed``, ``world``, ``drive`` and what happened (duration, frames, collisions).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from carslam.errors import SimulationError
from carslam.io.meta import SIM_CLOCK, recording_meta
from carslam.progress import Progress
from carslam.sim.drives import AnyDrive
from carslam.sim.host import DRIVE_PERIOD_S, SimHost
from carslam.sim.model import CarModel
from carslam.sim.source import SimSource
from carslam.sim.world import World
from firmware_protocol.faults import FaultInjector, FaultSpecError
from firmware_protocol.recording import RecordingWriter
from firmware_protocol.stm32 import Stm32Emulator

DRIVE_PHASE_S = 0.0025  #: the host's 20 ms tick is at 2.5 ms + k 20 ms
TRUTH_PERIOD_S = 0.010
#: a route that has not finished by this factor of its estimated duration is stopped
ROUTE_TIMEOUT_FACTOR = 1.6

_TRUTH, _HOST, _LIDAR_OFF = range(3)


@dataclass
class OfflineResult:
    """What :func:`run_offline` did."""

    duration_s: float
    wall_s: float
    frames: int
    host_frames: int
    truth_rows: int
    collisions: list[dict[str, float]]
    emulator: dict[str, Any]
    out_dir: Path | None
    source: SimSource
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  #: (n, 4) t, x, y, yaw
    meta: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {
            "duration_s": round(self.duration_s, 3),
            "wall_s": round(self.wall_s, 3),
            "frames": self.frames,
            "host_frames": self.host_frames,
            "truth_rows": self.truth_rows,
            "collisions": len(self.collisions),
            "final_pose": [round(v, 4) for v in self.source.pose()],
            "out_dir": str(self.out_dir) if self.out_dir else None,
        }


def check_duration(duration_s: float | None) -> None:
    """Refuse a duration that is not a positive finite number of seconds (None: the drive's)."""
    if duration_s is None:
        return
    if (
        isinstance(duration_s, bool)
        or not isinstance(duration_s, int | float)
        or not math.isfinite(duration_s)
        or duration_s <= 0
    ):
        raise SimulationError(
            f"duration_s must be a positive finite number of seconds, got {duration_s!r}"
        )


def fault_injector(spec: str | None, seed: int) -> FaultInjector | None:
    """The fault injector of a ``--faults`` SPEC (None: no faults); a bad SPEC is refused."""
    if not spec:
        return None
    try:
        return FaultInjector(spec, seed=seed)
    except FaultSpecError as exc:
        raise SimulationError(f"--faults {spec!r}: {exc}") from None


def _schedule(duration_s: float, lidar_off_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    def times(period: float, phase: float) -> np.ndarray:
        n = int(np.floor((duration_s - phase) / period + 1e-9)) + 1
        return phase + period * np.arange(max(n, 0))

    parts = [
        (times(TRUTH_PERIOD_S, 0.0), _TRUTH),
        (times(DRIVE_PERIOD_S, DRIVE_PHASE_S), _HOST),
    ]
    if lidar_off_s is not None:
        parts.append((np.array([lidar_off_s]), _LIDAR_OFF))
    t = np.concatenate([p[0] for p in parts])
    kind = np.concatenate([np.full(len(p[0]), p[1]) for p in parts])
    order = np.lexsort((kind, t))
    return t[order], kind[order]


def sim_meta(
    source: SimSource,
    drive_name: str,
    n_bins: int,
    period_10us: int,
    *,
    command: str = "sim",
    clock: str = SIM_CLOCK,
) -> dict[str, Any]:
    """``meta.json`` of a simulated drive (:func:`carslam.io.meta.recording_meta`'s keys)."""
    car, model = source.car, source.model
    desc = model.describe()
    return recording_meta(
        command,
        firmware_version="carslam-sim",
        sensor_source="sim",
        wheelbase_m=car.wheelbase_m,
        lidar_mount=car.lidar_mount,
        lidar_n_bins=n_bins,
        lidar_period_10us=period_10us,
        seed=source.seed,
        clock=clock,
        rear_track_m=car.rear_track_m,
        pulse_m=car.pulse_m,
        profile=desc["profile"],
        car=desc["car"],
        effects=desc["effects"],
        model_toml=model.to_toml(),
        world=source.world.name,
        drive=drive_name,
    )


def run_offline(
    world: World,
    model: CarModel,
    drive: AnyDrive,
    *,
    seed: int = 0,
    duration_s: float | None = None,
    out_dir: str | Path | None = None,
    faults: str | None = None,
    n_bins: int = 360,
    progress: bool | None = None,
    on_message: Callable[[can.Message], object] | None = None,
) -> OfflineResult:
    """Simulate a drive in simulated time; with ``out_dir`` write the recording there.

    ``duration_s`` None runs until the drive is over (a route: until its end is reached and
    the car has stood, at most 1.6 x its estimated time).  ``progress`` None draws a bar on a
    terminal.  ``on_message`` sees every frame of both sides in bus order.
    """
    check_duration(duration_s)
    wall0 = time.perf_counter()
    source = SimSource(world, model, drive, seed)
    injector = fault_injector(faults, seed)
    emulator = Stm32Emulator(
        source, faults=injector, n_bins=n_bins, period_10us=source.lidar.period_10us
    )
    until_done = duration_s is None
    period_s = emulator.period_s
    last_bin_s = (n_bins - 1) * period_s / n_bins  # trailer of a revolution, after its start
    lidar_off_s = None
    if until_done:
        # a route/script: run until it is over, then finish the revolution in progress
        end_s = drive.duration_s * ROUTE_TIMEOUT_FACTOR + period_s
    else:
        # a fixed duration: no revolution is started that cannot end before it (so a clean
        # drive has no partial scan); resets from a fault spec move the schedule: not then
        assert duration_s is not None
        end_s = float(duration_s)
        last = math.floor((end_s - last_bin_s) / period_s + 1e-9)
        if (last + 1) * period_s <= end_s and not (injector and injector.reset_times()):
            lidar_off_s = last * period_s + last_bin_s
    times, kinds = _schedule(end_s, lidar_off_s)
    host = SimHost()
    meta = sim_meta(source, drive.name, n_bins, emulator.period_10us)
    writer = (
        RecordingWriter(Path(out_dir), world=world.to_json_dict(), meta=meta)
        if out_dir is not None
        else None
    )
    frames = host_frames = truth_rows = 0
    truth: list[tuple[float, float, float, float]] = []

    def put(msg: can.Message) -> None:
        nonlocal frames
        frames += 1
        host.observe(msg)  # the STM32's STATUS: deadman trip or restart -> re-arm
        if writer is not None:
            writer.on_message_received(msg)
        if on_message is not None:
            on_message(msg)

    t_end = end_s
    ending_at: float | None = None
    try:
        with Progress(int(end_s * 10), f"sim {world.name}", enabled=progress) as bar:
            shown = 0
            for t, kind in zip(times.tolist(), kinds.tolist()):
                if ending_at is not None and t > ending_at + 1e-9:
                    break
                for msg in emulator.advance(t):
                    put(msg)
                source.step(t)
                t_end = t
                if kind == _LIDAR_OFF:
                    emulator.lidar = False
                    continue
                if kind == _TRUTH:
                    x, y, yaw = source.pose()
                    truth_rows += 1
                    truth.append((t, x, y, yaw))
                    if writer is not None:
                        writer.write_truth(t, x, y, yaw)
                    if until_done and ending_at is None and drive.finished(t):
                        boot = emulator.boot_s
                        start = boot + math.floor((t - boot) / period_s + 1e-9) * period_s
                        ending_at = max(t, start + last_bin_s)
                    tenth = int(t * 10)
                    if tenth > shown:
                        bar.update(tenth - shown)
                        shown = tenth
                    continue
                cmd = source.host_command(t)
                assert cmd is not None
                for msg in host.messages(cmd, t, timestamp=t):
                    host_frames += 1
                    put(msg)
                    emulator.handle(msg, t_s=t)
            if ending_at is not None:
                t_end = ending_at
            elif not until_done:
                t_end = end_s
            for msg in emulator.advance(t_end):
                put(msg)
            for msg in emulator.flush():
                put(msg)
            bar.update(max(0, int(end_s * 10) - bar.done))
    finally:
        collisions = [dataclasses.asdict(c) for c in source.collisions]
        meta.update(
            {
                "duration_s": round(t_end, 6),
                "collisions": collisions,
                "emulator": emulator.stats(),
            }
        )
        if injector is not None:
            meta["faults"] = {"spec": faults, "report": _jsonable(injector.report())}
        if writer is not None:
            writer.meta = meta
            writer.stop()
        if out_dir is not None and source.obstacles is not None:
            (Path(out_dir) / "obstacles.csv").write_text(source.obstacles.csv_text())
    return OfflineResult(
        duration_s=t_end,
        wall_s=time.perf_counter() - wall0,
        frames=frames,
        host_frames=host_frames,
        truth_rows=truth_rows,
        collisions=collisions,
        emulator=emulator.stats(),
        out_dir=Path(out_dir) if out_dir is not None else None,
        source=source,
        truth=np.array(truth, dtype=np.float64).reshape(-1, 4),
        meta=meta,
    )


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    if hasattr(obj, "as_dict"):
        return _jsonable(obj.as_dict())
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj
