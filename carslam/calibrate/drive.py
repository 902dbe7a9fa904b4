"""One recorded drive folder, decoded through the daemon's gateway, as plain arrays.

:func:`load_drive` reads ``can.log`` (every frame of both sides), ``world.json`` (the walls,
optional) and ``meta.json`` (optional: the lidar mount, bin count and period, the wheelbase).
It never reads ``truth.csv`` (a real car has none) and it ignores everything ``meta.json`` says
about the *model* (``effects``, ``model_toml``, ``profile``, ``car``, ``seed``): the workflow
must find the effects from the measurements alone.

The frames go through :class:`carslam.odometry.gateway.Gateway` exactly as ``carslam map``
decodes a drive (decoder, E2E checks, scan reassembly, tick clock, pulse unwrapping), so a
damaged log (lost frames, resets, bad CRCs) is counted the same way and calibration runs on
what is good.  Times:

``t_s``
    the recording's clock (the candump timestamps; for the simulator: seconds since boot).
``boot_s``
    seconds since the STM32 booted, from the STM32's own tick (unwrapped within a clock epoch;
    exact when the log starts within 2 s of the boot, which a recording made by the host
    does; the gyro's bias drift runs on it).  A reset starts a new ``epoch`` at 0.

DRIVE_CMD rows are read as :class:`carslam.sim.drives.RecordedCommands` reads them
(``t_rel_s`` relative to the log's first frame, throttle, steering, enable); ``commands_t_s``
puts them on the recording's clock.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam import reference_car as car
from carslam.errors import CarslamError, InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: meta.json keys that describe the model the drive was simulated with: never read
MODEL_META_KEYS = ("effects", "model_toml", "profile", "car", "seed", "drive", "faults")


class NotADriveError(CarslamError):
    """The folder is not a recorded drive (no can.log, or no odometry in it)."""


@dataclass(frozen=True, eq=False)
class Scan:
    """One lidar revolution as the car sent it (the mount from meta.json, not corrected)."""

    t_s: float  #: header tick on the recording's clock (bin 0's nominal time)
    boot_s: float  #: the same on the STM32's time since boot
    epoch: int
    period_s: float
    ranges_m: FloatArray  #: (n,) metres; 0 where status != HIT
    status: npt.NDArray[np.uint8]  #: (n,) carslam.sensor.types.BinStatus
    complete: bool

    @property
    def n_bins(self) -> int:
        return int(self.ranges_m.shape[0])


@dataclass(eq=False)
class Drive:
    """A decoded recorded drive (see the module docstring)."""

    path: Path
    name: str
    # -- ODOMETRY, 100 Hz, one entry per sample kept by the gateway
    t_s: FloatArray
    boot_s: FloatArray
    epoch: IntArray
    dt_s: FloatArray  #: STM32-clock time since the previous sample (0 at an epoch start)
    gyro_dps: FloatArray  #: raw gyro, deg/s (LSB / 131), nothing removed
    wheel_speed_cm_s: FloatArray  #: the firmware's speed estimate (no sign)
    pulses_left: IntArray  #: cumulative unwrapped Hall pulses (over the whole drive)
    pulses_right: IntArray
    dpulses_left: IntArray  #: pulses since the previous sample
    dpulses_right: IntArray
    reverse: npt.NDArray[np.bool_]
    # -- DRIVE_CMD: (n, 4) t_rel_s, throttle_pct, steering_pct, enable; and their log time
    commands: FloatArray
    commands_t_s: FloatArray
    # -- STM32_STATUS
    status_t_s: FloatArray
    status_state: IntArray
    status_faults: IntArray
    # -- lidar
    scans: list[Scan]
    mount: tuple[float, float, float]
    n_bins: int
    # -- the rest
    world: Any  #: carslam.sim.world.World or None
    wheelbase_m: float
    rear_track_m: float
    pulse_m: float
    t0_s: float  #: timestamp of the log's first frame
    damage: dict[str, int] = field(default_factory=dict)
    gateway_stats: dict[str, Any] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.t_s.size else 0.0

    @property
    def n_odometry(self) -> int:
        return int(self.t_s.shape[0])

    def command_at(self, t_s: FloatArray) -> FloatArray:
        """(n, 3) throttle, steering, enable in force at recording times ``t_s``."""
        i = np.searchsorted(self.commands_t_s, np.asarray(t_s) + 1e-9, side="right") - 1
        out = np.zeros((np.size(t_s), 3))
        ok = i >= 0
        out[ok] = self.commands[i[ok], 1:4]
        return out

    def scan_times(self) -> FloatArray:
        return np.array([s.t_s for s in self.scans], dtype=np.float64)


def _meta(path: Path) -> dict[str, Any]:
    p = path / "meta.json"
    if not p.is_file():
        return {}
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise InputError(f"{p}: expected a JSON object")
    return {k: v for k, v in doc.items() if k not in MODEL_META_KEYS}


def _number(meta: dict[str, Any], key: str, default: float) -> float:
    v = meta.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise InputError(f"meta.json: {key} must be a positive number, got {v!r}")
    return float(v)


def load_drive(path: str | Path, world: Any = None) -> Drive:
    """Decode the drive folder ``path``; ``world`` (a World) replaces a missing world.json.

    Raises :class:`NotADriveError` for a folder that is not a drive, :class:`InputError` for
    malformed side files.
    """
    from carslam.config import build, section_class
    from carslam.io.drive import _mount_from_meta
    from carslam.odometry.gateway import Gateway
    from carslam.sim.drives import RecordedCommands
    from carslam.sim.world import load_world
    from firmware_protocol.recording import CAN_LOG, iter_messages
    from firmware_protocol.recording import RecordingError as _RecErr

    folder = Path(path)
    if not folder.is_dir():
        raise NotADriveError(f"{folder}: not a folder (a recorded drive is a folder with can.log)")
    log = folder / CAN_LOG
    if not log.is_file():
        raise NotADriveError(
            f"{folder}: not a recorded drive: no can.log in it (a drive folder holds can.log, "
            "usually world.json, maybe meta.json)"
        )
    meta = _meta(folder)
    can_cfg = _mount_from_meta(build(section_class("can"), {}, "can"), meta, folder / "meta.json")
    odo_cfg = build(section_class("odometry"), {}, "odometry")
    gw = Gateway(can_cfg, odo_cfg)

    odo: list[tuple[float, float, int, float, float, float, int, int, bool]] = []
    status: list[tuple[float, int, int]] = []
    scans: list[Scan] = []
    src = gw.source
    orig_odometry, orig_status, orig_scan = src.odometry, src.status, src.scan

    def odometry(**kw: Any) -> Any:
        s = orig_odometry(**kw)
        if s is not None:
            odo.append(
                (
                    s.t_s, s.stm_s, s.epoch, s.dt_s, math.degrees(s.gyro_z_rad_s),
                    float(kw["wheel_speed_cm_s"]), s.pulses_left_delta, s.pulses_right_delta,
                    s.reverse,
                )
            )  # fmt: skip
        return s

    def on_status(**kw: Any) -> Any:
        status.append((float(kw["host_rx_s"]), int(kw["state"]), int(kw["fault_flags"])))
        return orig_status(**kw)

    def on_scan(**kw: Any) -> Any:
        ls = orig_scan(**kw)
        scans.append(
            Scan(
                t_s=float(ls.t_s),
                boot_s=float(ls.meta.get("stm_s", math.nan)),
                epoch=int(ls.meta.get("epoch", 0)),
                period_s=float(kw["period_s"]),
                ranges_m=np.asarray(ls.ranges_m, dtype=np.float64),
                status=np.asarray(ls.status, dtype=np.uint8),
                complete=bool(kw["complete"]),
            )
        )
        return ls

    src.odometry = odometry  # type: ignore[method-assign]
    src.status = on_status  # type: ignore[method-assign]
    src.scan = on_scan  # type: ignore[method-assign]
    t0: float | None = None
    log_errors = 0
    try:
        from firmware_protocol.recording import ReadErrors

        errors = ReadErrors()
        for msg in iter_messages(log, strict=False, errors=errors):
            ts = float(msg.timestamp or 0.0)
            if t0 is None:
                t0 = ts
            gw.feed(msg, max(gw.newest_frame_s, ts))
        gw.finish()
        log_errors = errors.count
    except (_RecErr, OSError) as exc:
        raise NotADriveError(f"{folder}: can.log cannot be read: {exc}") from None
    if len(odo) < 10:
        raise NotADriveError(
            f"{folder}: not a recorded drive: can.log holds {len(odo)} ODOMETRY frames "
            "(a drive needs the car's odometry at 100 Hz)"
        )
    try:
        rc = RecordedCommands.from_log(log)
        commands = rc.rows
    except CarslamError:
        commands = np.zeros((0, 4))
    assert t0 is not None
    w = world
    if (folder / "world.json").is_file():
        try:
            w = load_world(folder / "world.json")
        except CarslamError as exc:
            raise InputError(f"{folder / 'world.json'}: {exc}") from None

    a = list(zip(*odo))
    dl = np.asarray(a[6], dtype=np.int64)
    dr = np.asarray(a[7], dtype=np.int64)
    stats = gw.stats()
    can_stats = stats.get("can", {})
    damage = {"log_errors": int(log_errors)}
    for key in (
        "crc_errors", "dlc_errors", "duplicates", "lost_frames", "error_frames", "stm32_resets",
        "scans_partial", "scans_dropped", "checksum_mismatches", "malformed_frames",
    ):  # fmt: skip
        damage[key] = int(can_stats.get(key, 0))
    damage["clock_resyncs"] = int(stats["tick_clock"]["resyncs"])
    damage["odometry_out_of_order"] = int(stats["source"].get("odometry_out_of_order", 0))
    n_bins = int(meta.get("lidar_n_bins", scans[0].n_bins if scans else 360))
    return Drive(
        path=folder,
        name=folder.name,
        t_s=np.asarray(a[0], dtype=np.float64),
        boot_s=np.asarray(a[1], dtype=np.float64),
        epoch=np.asarray(a[2], dtype=np.int64),
        dt_s=np.asarray(a[3], dtype=np.float64),
        gyro_dps=np.asarray(a[4], dtype=np.float64),
        wheel_speed_cm_s=np.asarray(a[5], dtype=np.float64),
        pulses_left=np.cumsum(dl),
        pulses_right=np.cumsum(dr),
        dpulses_left=dl,
        dpulses_right=dr,
        reverse=np.asarray(a[8], dtype=bool),
        commands=commands,
        commands_t_s=commands[:, 0] + t0,
        status_t_s=np.array([s[0] for s in status], dtype=np.float64),
        status_state=np.array([s[1] for s in status], dtype=np.int64),
        status_faults=np.array([s[2] for s in status], dtype=np.int64),
        scans=scans,
        mount=can_cfg.lidar_mount,
        n_bins=n_bins,
        world=w,
        wheelbase_m=_number(meta, "wheelbase_m", car.WHEELBASE_M),
        rear_track_m=_number(meta, "rear_track_m", car.REAR_TRACK_M),
        pulse_m=_number(meta, "pulse_m", car.WHEEL_CIRCUMFERENCE_M / car.MAGNETS_PER_WHEEL),
        t0_s=t0,
        damage=damage,
        gateway_stats=stats,
    )
