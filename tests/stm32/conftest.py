"""Fixtures of the fake-STM32 tests.

Bus-level tests (tests/stm32/test_bus_*.py) take the ``bus_pair`` fixture: two python-can
buses on one channel.  Normally these are ``virtual`` buses on a channel unique to the test;
with ``CARSLAM_TEST_INTERFACE=socketcan`` (and ``CARSLAM_TEST_CHANNEL``, default ``vcan0``)
the very same test bodies run on a real SocketCAN interface (python-can's back2back pattern),
e.g. inside the User-Mode-Linux guest that has a vcan0.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator

import can
import pytest

from firmware_protocol.codec import encode
from firmware_protocol.frames import DriveCmd
from firmware_protocol.stm32 import Stm32Emulator

INTERFACE = os.environ.get("CARSLAM_TEST_INTERFACE", "virtual")
CHANNEL = os.environ.get("CARSLAM_TEST_CHANNEL", "vcan0")
_unique = itertools.count()


def open_bus(channel: str) -> can.BusABC:
    return can.Bus(interface=INTERFACE, channel=channel, ignore_config=True)


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(stm32_side, host_side): two buses that see each other's frames."""
    channel = CHANNEL if INTERFACE != "virtual" else f"t-stm32-{os.getpid()}-{next(_unique)}"
    a, b = open_bus(channel), open_bus(channel)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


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
