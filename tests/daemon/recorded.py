"""Recorded drives made offline with the fake STM32 (imported by name from daemon tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware_protocol.codec import encode
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import DriveCmd
from firmware_protocol.recording import RecordingWriter
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import Stm32Emulator

T0 = 1_700_000_000.0


def make_recording(
    folder: Path,
    seconds: float,
    *,
    faults: str | None = None,
    seed: int = 1,
    jitter_s: float = 0.0003,
) -> dict[str, object]:
    """A circle drive: can.log (both directions, receive jitter), truth.csv, meta.json.

    Returns the fault injector's report (empty without faults) and the emulator's stats.
    """
    src = CircleSource(mode="circle", seed=seed)
    throttle, steering = src.circle_command()
    inj = FaultInjector(faults, seed=seed) if faults else None
    emu = Stm32Emulator(src, faults=inj, t0=T0)
    rng = np.random.default_rng(seed)
    msgs = []
    counter = 0
    n = round(seconds / 0.01)
    with RecordingWriter(folder, meta={"lidar_mount": [0.1, 0.0, 0.0], "wheelbase_m": 0.26}) as w:
        for i in range(n + 1):
            t = i * 0.01
            if i % 2 == 0:
                enable = 1 if t > 0.1 else 0
                cmd = DriveCmd(
                    throttle=throttle * enable,
                    steering=steering * enable,
                    enable=enable,
                    counter=counter,
                )
                counter = (counter + 1) % 16
                host = encode(cmd, timestamp=T0 + t)
                emu.handle(host, t_s=t)
                msgs.append(host)
            msgs += emu.advance(t)
            w.write_truth(T0 + t, src.x_m, src.y_m, src.yaw_rad)
        msgs += emu.flush()
        last = -np.inf
        for m in msgs:
            m.timestamp = max(last, m.timestamp + float(rng.exponential(jitter_s)))
            last = m.timestamp
            w(m)
    return {"faults": inj.report() if inj else {}, "emulator": emu.stats()}
