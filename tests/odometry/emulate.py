"""Offline fake-STM32 drives for gateway tests (imported by name)."""

from __future__ import annotations

import can
import numpy as np

from firmware_protocol.codec import encode
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import DriveCmd
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import Stm32Emulator

T0 = 1_700_000_000.0


def drive(
    seconds: float,
    *,
    faults: str | None = None,
    seed: int = 1,
    mode: str = "circle",
    jitter_s: float = 0.0,
    reset_at_s: float | None = None,
) -> tuple[list[can.Message], Stm32Emulator, FaultInjector | None, CircleSource]:
    """Run the emulator time-stepped with a host sending DRIVE_CMD every 20 ms.

    Returns the STM32's frames as the host receives them (with ``jitter_s`` of exponential
    receive latency, still in order), the emulator, the injector and the source.
    """
    src = CircleSource(mode=mode, seed=seed)
    throttle, steering = src.circle_command() if mode == "circle" else (0, 0)
    inj = FaultInjector(faults, seed=seed) if faults else None
    emu = Stm32Emulator(src, faults=inj, t0=T0)
    out: list[can.Message] = []
    counter = 0
    n = round(seconds / 0.01)
    for i in range(n + 1):
        t = i * 0.01
        if reset_at_s is not None and abs(t - reset_at_s) < 0.005:
            emu.reset()
        if i % 2 == 0:
            # enable after 0.1 s; after a reset the firmware wants enable 0 then 1 again
            rearm = reset_at_s is not None and reset_at_s <= t < reset_at_s + 0.1
            enable = 1 if t > 0.1 and not rearm else 0
            cmd = DriveCmd(
                throttle=throttle * enable,
                steering=steering * enable,
                enable=enable,
                counter=counter,
            )
            counter = (counter + 1) % 16
            emu.handle(encode(cmd, timestamp=T0 + t), t_s=t)
        out += emu.advance(t)
    out += emu.flush()
    if jitter_s:
        rng = np.random.default_rng(seed)
        last = -np.inf
        for m in out:
            m.timestamp = max(last, m.timestamp + float(rng.exponential(jitter_s)))
            last = m.timestamp
    return out, emu, inj, src
