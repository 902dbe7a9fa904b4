"""What the simulated host tells the car: command scripts and routes with a pure-pursuit driver.

A drive file is CSV; its header says which kind it is:

``t,throttle,steering``
    A *command script*: from time ``t`` (s, simulation clock) on, the host sends that throttle
    and steering instruction (percent, -100..100, integers after rounding) with enable = 1,
    until the next row; the last row ends the script (enable = 0 from then on).
``x,y[,speed]``
    A *route*: waypoints in the world frame (m) and an optional speed (m/s, default 0.5) for
    the leg that starts at each point.  The built-in pure-pursuit driver follows it
    (Coulter 1992, "Implementation of the Pure Pursuit Path Tracking Algorithm", CMU-RI-TR-92-01):
    the look-ahead point is the first route point at least ``L = max(0.45 m, 0.8 s * v)`` ahead
    of the rear axle along the route; steering ``delta = atan(2 l sin(alpha) / L)`` with
    ``alpha`` the look-ahead point's bearing in the car frame; throttle from the inverse of the
    throttle table for the leg's speed, slowed down in tight curves.  The driver sees the true
    pose (it is the simulator's autopilot, not the SLAM host).

Both kinds share one timeline: enable = 0 until ``STANDBY_S`` (the STM32 leaves BOOT on the
first enable = 0 command), then the script / route; a route first stands enabled until
``START_S`` (the host estimates the gyro bias at standstill), and stands for ``END_HOLD_S``
after the last waypoint.  Built-in drives (``carslam/sim/drives/*.csv``) are named like the
world they tour (``office``, ``small``, ``medium``, ``large``) plus ``circle`` (a command
script); :func:`load_drive` also takes a path.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError, SimulationError
from carslam.sim.model import CarParams

STANDBY_S = 0.5  #: enable = 0 until then
START_S = 1.5  #: routes: stand enabled until then
END_HOLD_S = 1.5  #: routes: stand after the last waypoint, then enable = 0
DEFAULT_SPEED_M_S = 0.5


@dataclass(frozen=True)
class DriveCommand:
    """One DRIVE_CMD's content."""

    throttle_pct: int
    steering_pct: int
    enable: bool


class Drive(Protocol):
    """A source of host commands."""

    name: str

    @property
    def duration_s(self) -> float:
        """Time at which the drive is over (estimated for routes)."""
        ...

    def command(self, t_s: float, pose: tuple[float, float, float]) -> DriveCommand: ...

    def finished(self, t_s: float) -> bool: ...


STAND = DriveCommand(0, 0, False)


class CommandScript:
    """A ``t,throttle,steering`` script (see the module docstring)."""

    def __init__(self, rows: npt.NDArray[np.float64], name: str = "script") -> None:
        self.name = name
        self.rows = rows  # (n, 3) sorted by t

    @property
    def duration_s(self) -> float:
        return float(self.rows[-1, 0])

    def command(self, t_s: float, pose: tuple[float, float, float]) -> DriveCommand:
        if t_s < STANDBY_S:
            return STAND
        i = int(np.searchsorted(self.rows[:, 0], t_s, side="right")) - 1
        if i < 0 or i >= len(self.rows) - 1:
            return STAND
        throttle, steering = self.rows[i, 1], self.rows[i, 2]
        return DriveCommand(round(float(throttle)), round(float(steering)), True)

    def finished(self, t_s: float) -> bool:
        return t_s >= self.duration_s


class RecordedCommands:
    """The DRIVE_CMD frames of a recorded drive, replayed open-loop at their times.

    Times are relative to the first frame of the log (for the simulator's own recordings:
    simulation time).  Each recorded command holds until the next one; before the first the
    car stands (enable = 0).  A frame with estop = 1 is replayed as enable = 0.  Re-simulating
    a recording with its own model and seed reproduces it byte for byte; with another model it
    shows what that model predicts for the same commands (the model-discrepancy workflow).
    """

    def __init__(self, rows: npt.NDArray[np.float64], name: str = "recorded") -> None:
        if rows.ndim != 2 or rows.shape[1] != 4 or len(rows) == 0:
            raise SimulationError(f"drive {name}: no DRIVE_CMD frames to replay")
        self.name = name
        self.rows = rows  # (n, 4): t_s, throttle, steering, enable

    @classmethod
    def from_log(cls, path: str | Path, name: str | None = None) -> RecordedCommands:
        """Read the DRIVE_CMD frames of a can.log (or a recording folder)."""
        from firmware_protocol.codec import decode
        from firmware_protocol.errors import ProtocolError
        from firmware_protocol.frames import DriveCmd
        from firmware_protocol.recording import CAN_LOG, RecordingError, iter_messages

        p = Path(path)
        log = p / CAN_LOG if p.is_dir() else p
        rows: list[tuple[float, float, float, float]] = []
        t_first: float | None = None
        try:
            for msg in iter_messages(log):
                if t_first is None:
                    t_first = msg.timestamp
                if msg.arbitration_id != DriveCmd.FRAME_ID or msg.is_error_frame:
                    continue
                try:
                    cmd = decode(msg)
                except ProtocolError:
                    continue  # a damaged frame: the STM32 would drop it too
                assert isinstance(cmd, DriveCmd)
                enable = float(bool(cmd.enable) and not cmd.estop)
                rows.append((msg.timestamp - t_first, cmd.throttle, cmd.steering, enable))
        except (RecordingError, OSError) as exc:
            raise InputError(str(exc)) from None
        label = name or (p.name if p.is_dir() else p.parent.name or p.stem)
        return cls(np.array(rows, dtype=np.float64).reshape(-1, 4), label)

    @property
    def duration_s(self) -> float:
        return float(self.rows[-1, 0]) + 0.02

    def command(self, t_s: float, pose: tuple[float, float, float]) -> DriveCommand:
        i = int(np.searchsorted(self.rows[:, 0], t_s + 1e-9, side="right")) - 1
        if i < 0:
            return STAND
        _, throttle, steering, enable = self.rows[i]
        return DriveCommand(round(float(throttle)), round(float(steering)), bool(enable))

    def finished(self, t_s: float) -> bool:
        return t_s >= self.duration_s


class RouteDriver:
    """Pure pursuit along a route (see the module docstring)."""

    def __init__(
        self,
        points: npt.NDArray[np.float64],
        speeds_m_s: npt.NDArray[np.float64],
        car: CarParams,
        name: str = "route",
    ) -> None:
        if len(points) < 2:
            raise SimulationError(f"route {name}: needs at least two waypoints")
        self.name = name
        self.points = points
        self.speeds = speeds_m_s
        self.car = car
        seg = np.hypot(*np.diff(points, axis=0).T)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])  # arc length at each point
        self.index = 0
        self.done_at_s: float | None = None
        legs = seg / np.maximum(speeds_m_s[:-1], 1e-3)
        self._estimate_s = START_S + float(np.sum(legs)) * 1.05 + END_HOLD_S

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    @property
    def duration_s(self) -> float:
        if self.done_at_s is not None:
            return self.done_at_s + END_HOLD_S
        return self._estimate_s

    def finished(self, t_s: float) -> bool:
        return self.done_at_s is not None and t_s >= self.done_at_s + END_HOLD_S

    def command(self, t_s: float, pose: tuple[float, float, float]) -> DriveCommand:
        if t_s < STANDBY_S or self.finished(t_s):
            return STAND
        if t_s < START_S:
            return DriveCommand(0, 0, True)
        if self.done_at_s is not None:
            return DriveCommand(0, 0, True)
        x, y, yaw = pose
        # progress: the nearest point within the next 3 m of route (never backwards)
        window = np.flatnonzero(self.s <= self.s[self.index] + 3.0)
        window = window[window >= self.index]
        d = np.hypot(self.points[window, 0] - x, self.points[window, 1] - y)
        self.index = int(window[int(np.argmin(d))])
        last = len(self.points) - 1
        if self.index >= last - 1 and float(np.hypot(*(self.points[last] - (x, y)))) < 0.3:
            self.done_at_s = t_s
            return DriveCommand(0, 0, True)
        speed = float(self.speeds[min(self.index, last)])
        lookahead = max(0.45, 0.8 * speed)
        ahead = np.flatnonzero(
            (self.s >= self.s[self.index]) & (np.hypot(*(self.points - (x, y)).T) >= lookahead)
        )
        target = self.points[int(ahead[0])] if ahead.size else self.points[last]
        dx, dy = target[0] - x, target[1] - y
        alpha = math.atan2(dy, dx) - yaw
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        dist = max(math.hypot(dx, dy), 1e-3)
        delta = math.atan2(2.0 * self.car.wheelbase_m * math.sin(alpha), dist)
        steering = max(-100.0, min(100.0, 100.0 * math.degrees(delta) / self.car.max_steering_deg))
        # slow down in tight curves (lateral acceleration <= 0.8 m/s^2) and near the end
        curvature = abs(2.0 * math.sin(alpha) / dist)
        if curvature > 1e-6:
            speed = min(speed, math.sqrt(0.8 / curvature))
        remaining = self.length_m - float(self.s[self.index])
        speed = min(speed, max(0.15, remaining))
        speed = max(speed, 0.15)
        throttle = self.car.speed_to_throttle_pct(speed)
        return DriveCommand(round(float(throttle)), round(float(steering)), True)


def builtin_drives() -> tuple[str, ...]:
    folder = resources.files("carslam.sim").joinpath("drives")
    return tuple(sorted(p.name[:-4] for p in folder.iterdir() if p.name.endswith(".csv")))


def _parse(text: str, source: str, car: CarParams, name: str) -> CommandScript | RouteDriver:
    reader = csv.reader(io.StringIO(text))
    rows: list[list[float]] = []
    header: list[str] | None = None
    for lineno, row in enumerate(reader, start=1):
        cells = [c.strip() for c in row]
        if not cells or not any(cells) or cells[0].startswith("#"):
            continue
        if header is None:
            header = [c.lower() for c in cells]
            if header not in (["t", "throttle", "steering"], ["x", "y"], ["x", "y", "speed"]):
                raise InputError(
                    f"{source}:{lineno}: header must be 't,throttle,steering' (command script) "
                    f"or 'x,y[,speed]' (route), got {','.join(cells)!r}"
                )
            continue
        if len(cells) != len(header):
            raise InputError(f"{source}:{lineno}: expected {len(header)} values, got {len(cells)}")
        try:
            values = [float(c) for c in cells]
        except ValueError:
            raise InputError(f"{source}:{lineno}: not a number in {','.join(cells)!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"{source}:{lineno}: values must be finite")
        rows.append(values)
    if header is None or not rows:
        raise InputError(f"{source}: no header or no rows")
    data = np.array(rows, dtype=np.float64)
    if header[0] == "t":
        if np.any(np.diff(data[:, 0]) <= 0):
            bad = int(np.flatnonzero(np.diff(data[:, 0]) <= 0)[0]) + 2
            raise InputError(f"{source}: row {bad}: times must increase")
        if np.any(np.abs(data[:, 1:]) > 100):
            raise InputError(f"{source}: throttle and steering must be within -100..100")
        if len(data) < 2:
            raise InputError(f"{source}: a command script needs at least two rows")
        return CommandScript(data, name)
    speeds = data[:, 2] if data.shape[1] == 3 else np.full(len(data), DEFAULT_SPEED_M_S)
    if np.any(speeds <= 0):
        raise InputError(f"{source}: speeds must be positive")
    return RouteDriver(data[:, :2], speeds, car, name)


AnyDrive = CommandScript | RouteDriver | RecordedCommands


def load_drive(name_or_path: str | Path, car: CarParams | None = None) -> AnyDrive:
    """A built-in drive by name, a drive CSV file, or a recording (folder or ``.log``) whose
    DRIVE_CMD frames are replayed; a fresh driver state each call."""
    car = car or CarParams()
    text = str(name_or_path)
    if text in builtin_drives():
        ref = resources.files("carslam.sim").joinpath("drives", f"{text}.csv")
        return _parse(ref.read_text(encoding="utf-8"), f"drive {text}", car, text)
    path = Path(text)
    if path.is_dir() or (path.is_file() and path.suffix in (".log", ".asc", ".blf", ".trc")):
        return RecordedCommands.from_log(path)
    if not path.is_file():
        raise SimulationError(
            f"unknown drive {text!r}: not a built-in ({', '.join(builtin_drives())}) "
            "and no such file"
        )
    return _parse(path.read_text(encoding="utf-8"), str(path), car, path.stem)
