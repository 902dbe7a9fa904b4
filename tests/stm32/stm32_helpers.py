"""Helpers shared by the fake-STM32 tests (imported by name: no conftest imports)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable

import can

from firmware_protocol.bus import open_bus as protocol_open_bus
from firmware_protocol.codec import encode
from firmware_protocol.frames import DriveCmd
from firmware_protocol.stm32 import Stm32Emulator

#: bus-level tests: ``virtual`` normally, ``socketcan`` with CARSLAM_TEST_INTERFACE=socketcan
INTERFACE = os.environ.get("CARSLAM_TEST_INTERFACE", "virtual")
CHANNEL = os.environ.get("CARSLAM_TEST_CHANNEL", "vcan0")
_unique = itertools.count()


def open_bus(channel: str) -> can.BusABC:
    """A bus of the test interface, opened the way carslam opens buses."""
    return protocol_open_bus(INTERFACE, channel)


def unique_channel() -> str:
    """The channel bus tests use: a fresh virtual channel, or the SocketCAN interface."""
    return CHANNEL if INTERFACE != "virtual" else f"t-stm32-{os.getpid()}-{next(_unique)}"


class Host:
    """A host for offline tests: sends DRIVE_CMD every 20 ms from ``command(t_s)``."""

    def __init__(self) -> None:
        self.counter = 0

    def cmd(self, t_s: float, **fields: int) -> can.Message:
        msg = encode(DriveCmd(counter=self.counter, **fields), timestamp=t_s)
        self.counter = (self.counter + 1) % 16
        return msg


def run(
    emu: Stm32Emulator,
    until_s: float,
    command: Callable[[float], dict[str, int] | None] | None = None,
    host: Host | None = None,
    step_s: float = 0.02,
) -> list[can.Message]:
    """Advance ``emu`` to ``until_s`` in ``step_s`` steps; after each step send
    ``command(t)`` (a DriveCmd field dict, or None for no command)."""
    host = host or Host()
    out: list[can.Message] = []
    n0 = round(emu.t_s / step_s)
    for k in range(n0 + 1, round(until_s / step_s) + 1):
        t = k * step_s
        out += emu.advance(t)
        if command is not None:
            fields = command(t)
            if fields is not None:
                emu.handle(host.cmd(t, **fields))
    return out
