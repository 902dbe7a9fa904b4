"""Fixtures of the fake-STM32 tests.

Bus-level tests (tests/stm32/test_bus_*.py) take the ``bus_pair`` fixture: two python-can
buses on one channel.  Normally these are ``virtual`` buses on a channel unique to the test;
with ``CARSLAM_TEST_INTERFACE=socketcan`` (and ``CARSLAM_TEST_CHANNEL``, default ``vcan0``)
the very same test bodies run on a real SocketCAN interface (python-can's back2back pattern),
e.g. inside the User-Mode-Linux guest that has a vcan0.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stm32_helpers import INTERFACE, RECORDERS, CandumpRecorder, open_bus, unique_channel


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(stm32_side, host_side): two buses that see each other's frames."""
    channel = unique_channel()
    a, b = open_bus(channel), open_bus(channel)
    if INTERFACE == "socketcan":
        RECORDERS[id(b)] = CandumpRecorder(channel)
    try:
        yield a, b
    finally:
        if (recorder := RECORDERS.pop(id(b), None)) is not None:
            recorder.cleanup()
        a.shutdown()
        b.shutdown()
