"""``meta.json`` of a recorded drive: the one set of keys, and the one function that writes them.

Every recorder (``carslam sim``, ``carslam fake-stm32``, ``carslam demo``) builds its
``meta.json`` with :func:`recording_meta`; :data:`META_KEYS` is the list of keys (docs/protocol.md
"Recorded data sets" lists the same, a test compares them).  Readers use only ``lidar_mount``
(:mod:`carslam.io.drive`, ``carslam replay``); the rest describes the run for people.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from carslam import __version__

#: every key a carslam recorder writes, with what it holds (insertion order = file order)
META_KEYS: dict[str, str] = {
    "generator": "what wrote the recording: `carslam <version> <command>`",
    "firmware_version": "the STM32 side: `carslam-sim` or `fake-stm32 (firmware_protocol.stm32)`",
    "protocol_version": "the CAN contract's version (STATUS.protocol_version)",
    "sensor_source": "the car behind the STM32: `sim`, `circle` or `stand`",
    "wheelbase_m": "the car's wheelbase",
    "rear_track_m": "rear track (simulator)",
    "pulse_m": "distance per encoder pulse (simulator)",
    "lidar_mount": "`[x_m, y_m, yaw_rad]` of the lidar from the rear-axle centre",
    "lidar_n_bins": "lidar bins per revolution",
    "lidar_period_10us": "lidar revolution period, 10 us units",
    "profile": "car model profile, `ideal` or `noisy` (simulator)",
    "car": "car parameters overridden by the model (simulator)",
    "effects": "`[{name, params...}]` effect terms of the model (simulator)",
    "model_toml": "the car model file, verbatim (simulator)",
    "seed": "seed of the sensor noise and the faults",
    "world": "world name (simulator)",
    "drive": "drive name (simulator; `live`: DRIVE_CMD from the bus, `teleop` in the demo)",
    "clock": "what can.log's timestamps count",
    "duration_s": "length of the run (simulator, written at the end)",
    "collisions": "the car's collisions with walls (simulator, written at the end)",
    "emulator": "the fake STM32's frame and command statistics (written at the end)",
    "faults": "`{spec, report}`: the injected faults and what was injected (with --faults)",
    "can_log": "`{frames, channel, timestamps_adjusted, timestamps_adjusted_max_s}`, written by"
    " `firmware_protocol.recording.RecordingWriter.stop()`",
}

#: the STM32 emulator's protocol version (docs/protocol.md)
PROTOCOL_VERSION = 1


def recording_meta(
    command: str,
    *,
    firmware_version: str,
    sensor_source: str,
    wheelbase_m: float,
    lidar_mount: Sequence[float],
    lidar_n_bins: int,
    lidar_period_10us: int,
    seed: int,
    clock: str,
    **more: Any,
) -> dict[str, Any]:
    """The ``meta.json`` of a recording made by ``carslam COMMAND``.

    ``more`` takes the other keys of :data:`META_KEYS`; an unknown key is a ValueError (it
    would be a key no document describes).  The keys come out in :data:`META_KEYS`' order.
    """
    unknown = sorted(set(more) - set(META_KEYS))
    if unknown:
        raise ValueError(f"meta.json keys not in META_KEYS: {', '.join(unknown)}")
    values: Mapping[str, Any] = {
        "generator": f"carslam {__version__} {command}",
        "firmware_version": firmware_version,
        "protocol_version": PROTOCOL_VERSION,
        "sensor_source": sensor_source,
        "wheelbase_m": wheelbase_m,
        "lidar_mount": [float(v) for v in lidar_mount],
        "lidar_n_bins": int(lidar_n_bins),
        "lidar_period_10us": int(lidar_period_10us),
        "seed": seed,
        "clock": clock,
        **more,
    }
    return {k: values[k] for k in META_KEYS if k in values}


def emulator_meta(
    command: str, sensor_source: str, *, seed: int, n_bins: int, period_10us: int
) -> dict[str, Any]:
    """``meta.json`` of a run of firmware_protocol's built-in car (``circle`` / ``stand``) on
    a real-time bus (``carslam fake-stm32``, ``carslam demo``)."""
    from firmware_protocol.source import LIDAR_MOUNT_X_M, WHEELBASE_M

    return recording_meta(
        command,
        firmware_version="fake-stm32 (firmware_protocol.stm32)",
        sensor_source=sensor_source,
        wheelbase_m=WHEELBASE_M,
        lidar_mount=[LIDAR_MOUNT_X_M, 0.0, 0.0],
        lidar_n_bins=n_bins,
        lidar_period_10us=period_10us,
        seed=seed,
        clock=WALL_CLOCK,
    )


#: ``clock`` of a recording made in real time on a bus
WALL_CLOCK = "wall clock (time.time()) of the bus"
#: ``clock`` of the offline simulator's recordings
SIM_CLOCK = "seconds of simulation time since the STM32 booted (t0 = 0)"
