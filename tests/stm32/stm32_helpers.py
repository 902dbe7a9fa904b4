"""Helpers shared by the fake-STM32 tests (imported by name: no conftest imports)."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import can

from firmware_protocol.bus import open_bus as protocol_open_bus
from firmware_protocol.codec import encode
from firmware_protocol.frames import DriveCmd
from firmware_protocol.stm32 import HOST_IDS, Stm32Emulator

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


def raw_receivers(channel: str) -> int:
    """CAN_RAW sockets bound to ``channel`` that receive every frame (the kernel's receive
    lists; -1: no procfs view)."""
    try:
        rows = [line.split() for line in Path("/proc/net/can/rcvlist_all").read_text().splitlines()]
    except OSError:
        return -1
    return sum(1 for r in rows if len(r) >= 7 and r[0] == channel and r[-1] == "raw")


def wait_for_raw_receivers(
    channel: str,
    n: int,
    timeout_s: float = 20.0,
    alive: Callable[[], bool] | None = None,
) -> None:
    """Wait until ``n`` CAN_RAW receivers are bound to ``channel`` (receivers started in other
    processes, e.g. candump, must be listening before the first frame); ``alive()`` false
    means the receiver died first.  Without a procfs view it gives them a second instead."""
    deadline = time.monotonic() + timeout_s
    while (count := raw_receivers(channel)) < n:
        if count < 0:
            time.sleep(1.0)
            return
        assert alive is None or alive(), f"a receiver on {channel} exited before it bound"
        assert time.monotonic() < deadline, f"only {count} of {n} receivers bound on {channel}"
        time.sleep(0.02)


class CandumpRecorder:
    """The host side's receiver on SocketCAN: ``candump -L`` in a process of its own.

    In the one-CPU User-Mode-Linux guest a SocketCAN receive through python-can costs about a
    millisecond a frame, so a host side reading the fake STM32's ~780 frames/s in the very
    process that runs the emulator starves it, and its frames go out late.  candump (C, its own
    process) keeps up, as it does for an engineer checking a bus by hand.  Started before the
    emulator (it records everything from then on, like the host's bus queue on ``virtual``);
    :meth:`messages` stops it once the bus has been quiet for ``quiet_s`` and returns what it
    saw, without the host's own frames (a python-can bus does not receive its own sends).
    """

    def __init__(self, channel: str, rcvbuf_bytes: int = 8 * 1024 * 1024) -> None:
        self.channel = channel
        self._dir = tempfile.TemporaryDirectory(prefix="candump-")
        self.path = Path(self._dir.name) / "candump.log"
        before = raw_receivers(channel)
        with self.path.open("wb") as fh:
            self._proc = subprocess.Popen(
                ["candump", "-r", str(rcvbuf_bytes), "-L", channel], stdout=fh
            )
        wait_for_raw_receivers(channel, before + 1, alive=lambda: self._proc.poll() is None)

    def messages(self, quiet_s: float = 0.3, timeout_s: float = 30.0) -> list[can.Message]:
        """Stop candump after ``quiet_s`` without its log growing; the frames it logged."""
        deadline = time.monotonic() + timeout_s
        size, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            now_size = self.path.stat().st_size
            if now_size != size:
                size, since = now_size, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                break
            time.sleep(0.05)
        self.close()
        with can.CanutilsLogReader(str(self.path)) as reader:
            return [m for m in reader if m.arbitration_id not in HOST_IDS]

    def cleanup(self) -> None:
        """Stop candump and remove its log."""
        self.close()
        self._dir.cleanup()

    def close(self) -> None:
        """Stop candump (its log stays for :meth:`messages`)."""
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGINT)
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


#: the SocketCAN host buses' recorders (``bus_pair`` starts one per test), by ``id(bus)``
RECORDERS: dict[int, CandumpRecorder] = {}
