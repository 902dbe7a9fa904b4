"""A daemon on a virtual bus with the fake STM32 running in real time beside it.

Imported by name from the daemon tests (no conftest imports).  ``Harness`` opens two buses on
a fresh ``virtual`` channel, runs :class:`carslam.daemon.Daemon` on one (no signal handlers,
sd_notify recorded) and :func:`firmware_protocol.stm32.run_on_bus` on the other in a thread,
and records every host frame the fake STM32 received with its arrival time.  ``stm32_actions``
run in the fake STM32's thread at its next loop turn (e.g. ``lambda emu: emu.reset()``);
``driving_seen`` holds the loop turns (monotonic times) at which it was in state DRIVING.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from carslam.config import CarslamConfig, config_from_mapping
from carslam.daemon import Daemon
from carslam.teleop import TeleopCommand
from firmware_protocol import codec
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import DriveCmd, Stm32State
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import Stm32Emulator, run_on_bus

_unique = itertools.count()

#: a small, fast filter for tests (the SLAM tests cover the filter itself)
FAST_SLAM = {"particles": 4, "particles_min": 2, "particles_max": 8}


def unique_channel() -> str:
    return f"t-daemon-{os.getpid()}-{next(_unique)}"


def make_config(**sections: dict[str, Any]) -> CarslamConfig:
    data: dict[str, Any] = {"slam": dict(FAST_SLAM), "can": {"interface": "virtual"}}
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return config_from_mapping(data, "<test>")


@dataclass
class Received:
    """A host frame as the fake STM32 got it."""

    t_mono: float
    frame: Any


@dataclass
class Harness:
    tmp: Path
    config: CarslamConfig = field(default_factory=make_config)
    faults: str | None = None
    fault_seed: int = 1
    source: Any = None
    serve: bool = False
    daemon_kwargs: dict[str, Any] = field(default_factory=dict)
    notes: list[dict[str, Any]] = field(default_factory=list)
    host_frames: list[Received] = field(default_factory=list)
    stm32_actions: list[Any] = field(default_factory=list)
    driving_seen: list[float] = field(default_factory=list)
    _seq: int = 0  #: the last sequence number :meth:`client` sent

    async def __aenter__(self) -> Harness:
        self.channel = unique_channel()
        self.stm_bus = can.Bus(interface="virtual", channel=self.channel, ignore_config=True)
        self.host_bus = can.Bus(interface="virtual", channel=self.channel, ignore_config=True)
        self.injector = FaultInjector(self.faults, seed=self.fault_seed) if self.faults else None
        src = self.source if self.source is not None else CircleSource(mode="stand", seed=3)
        self.emulator = Stm32Emulator(src, faults=self.injector)
        self.daemon = Daemon(
            self.config,
            bus=self.host_bus,
            serve=self.serve,
            state_dir=self.tmp / "state",
            notify=self._note,
            **self.daemon_kwargs,
        )
        self.task = asyncio.create_task(self.daemon.run())
        await asyncio.wait_for(self.daemon.ready.wait(), 120)
        self.stop_emulator = threading.Event()
        self.pause_host_rx = False
        self.thread = threading.Thread(target=self._emulate, daemon=True)
        self.thread.start()
        return self

    def _note(self, **kw: Any) -> bool:
        self.notes.append(kw)
        return True

    def _emulate(self) -> None:
        def on_received(msg: can.Message) -> None:
            try:
                frame = codec.decode(msg)
            except Exception:
                return
            self.host_frames.append(Received(time.monotonic(), frame))

        def on_tick() -> None:
            while self.stm32_actions:
                self.stm32_actions.pop(0)(self.emulator)
            if self.emulator.state == Stm32State.DRIVING:
                self.driving_seen.append(time.monotonic())

        self.summary = run_on_bus(
            self.stm_bus,
            self.emulator,
            self.stop_emulator,
            on_received=on_received,
            on_tick=on_tick,
        )

    def drive_frames(self) -> list[Received]:
        return [r for r in self.host_frames if isinstance(r.frame, DriveCmd)]

    async def run_for(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    async def client(
        self,
        seconds: float,
        throttle_pct: int,
        steering_pct: int,
        *,
        enable: bool = True,
        period_s: float = 0.02,
    ) -> None:
        """A teleop client for ``seconds``: one command every ``period_s`` (the daemon's
        ``take_command``, as the command server hands them over), sequence numbers counting on
        across calls."""
        for _ in range(round(seconds / period_s)):
            self._seq += 1
            self.daemon.take_command(
                TeleopCommand(
                    seq=self._seq,
                    throttle_pct=throttle_pct,
                    steering_pct=steering_pct,
                    enable=enable,
                )
            )
            await asyncio.sleep(period_s)

    async def stop_stm32(self) -> None:
        self.stop_emulator.set()
        await asyncio.get_running_loop().run_in_executor(None, self.thread.join, 5.0)

    async def __aexit__(self, *exc: object) -> None:
        await self.stop_stm32()
        self.daemon.request_stop()
        try:
            await asyncio.wait_for(self.task, 60)
        finally:
            self.stm_bus.shutdown()
            self.host_bus.shutdown()
