"""``python run_with_stm32.py CHANNEL -- carslam run ARGS...``: a fake STM32 thread + the CLI.

The virtual bus is in-process only, so the signal tests run the fake STM32 (CircleSource,
driving nothing) in a thread of the same process as ``carslam run``, which owns the main thread
and its SIGTERM/SIGINT handlers.
"""

from __future__ import annotations

import sys
import threading

import can

from carslam.cli import main
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import Stm32Emulator, run_on_bus


def _stm32(channel: str, stop: threading.Event) -> None:
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        run_on_bus(bus, Stm32Emulator(CircleSource(mode="stand", seed=2)), stop)
    finally:
        bus.shutdown()


if __name__ == "__main__":
    channel = sys.argv[1]
    args = sys.argv[sys.argv.index("--") + 1 :]
    stop = threading.Event()
    threading.Thread(target=_stm32, args=(channel, stop), daemon=True).start()
    try:
        rc = main(args)
    finally:
        stop.set()
    sys.exit(rc)
