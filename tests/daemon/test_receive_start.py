"""The loop's start: stale frames dropped before READY=1, the stall tracer, draining reads."""

from __future__ import annotations

import asyncio
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest

from carslam.daemon import receive
from carslam.daemon.receive import DrainingNotifier, discard_queued
from carslam.daemon.stalls import ENV, StallTracer


class QueuedBus(can.BusABC):
    """A bus holding ``n`` queued frames, with a file descriptor (or none)."""

    def __init__(self, n: int, fd: int | None = 99) -> None:
        self.queued = [can.Message(arbitration_id=0x100, data=bytes(8)) for _ in range(n)]
        self.fd = fd
        self.recv_calls = 0
        super().__init__(channel="q")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self.recv_calls += 1
        return (self.queued.pop(0) if self.queued else None), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def fileno(self) -> int:
        if self.fd is None:
            raise NotImplementedError
        return self.fd


def test_discard_queued_drops_what_waited_and_leaves_fdless_buses_alone() -> None:
    bus = QueuedBus(250)
    assert discard_queued(bus) == 250 and bus.queued == []
    assert discard_queued(QueuedBus(5, fd=None)) == 0  # python-can's thread delivers those
    assert discard_queued(QueuedBus(50), limit=10) == 10


def test_a_wakeup_reads_what_is_queued_up_to_its_limit() -> None:
    bus = QueuedBus(receive.MAX_FRAMES_PER_WAKEUP + 5)
    got: list[can.Message] = []
    notifier = DrainingNotifier.__new__(DrainingNotifier)  # no loop, no reader: the callback
    notifier.listeners = [got.append]
    notifier._loop = None
    notifier._on_message_available(bus)
    assert len(got) == receive.MAX_FRAMES_PER_WAKEUP  # then the loop's other work
    notifier._on_message_available(bus)
    assert len(got) == receive.MAX_FRAMES_PER_WAKEUP + 5 and bus.queued == []


def test_stall_tracer_names_the_callback_that_held_the_loop(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    def blocking_callback_of_ours() -> None:
        time.sleep(0.3)

    async def main() -> StallTracer:
        monkeypatch.setenv(ENV, "100")
        tracer = StallTracer.from_environment(asyncio.get_running_loop())
        assert tracer is not None and tracer.threshold_s == pytest.approx(0.1)
        tracer.start()
        await asyncio.sleep(0.2)
        assert tracer.reports == 0  # a loop that runs is not reported
        asyncio.get_running_loop().call_soon(blocking_callback_of_ours)
        await asyncio.sleep(0.3)
        tracer.stop()
        return tracer

    with caplog.at_level(logging.WARNING, logger="carslam.daemon.stalls"):
        tracer = asyncio.run(main())
    assert tracer.reports == 1  # one report per hold-up
    text = "\n".join(r.getMessage() for r in caplog.records if "late" in r.getMessage())
    assert "(event loop)" in text and "blocking_callback_of_ours" in text


@pytest.mark.parametrize("value", ["", "0", "soon"])
def test_stall_tracer_is_off_unless_asked(monkeypatch: pytest.MonkeyPatch, value: Any) -> None:
    monkeypatch.setenv(ENV, value)
    loop = asyncio.new_event_loop()
    try:
        assert StallTracer.from_environment(loop) is None
    finally:
        loop.close()


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="per-thread nice is Linux's")
def test_slam_threads_run_nicer_than_the_loop_and_pass_it_on() -> None:
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from carslam.daemon.slam_worker import lower_thread_priority

    def nice_of_this_thread() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    base = nice_of_this_thread()
    with ThreadPoolExecutor(1, initializer=lower_thread_priority, initargs=(5,)) as pool:
        worker = pool.submit(nice_of_this_thread).result()
        # a thread the SLAM thread starts (the filter's particle threads) inherits it
        child = pool.submit(lambda: ThreadPoolExecutor(1).submit(nice_of_this_thread).result())
        assert worker == min(base + 5, 19) and child.result() == worker
    assert nice_of_this_thread() == base  # the loop's thread is untouched


def test_frames_read_late_from_a_socket_hold_the_car(tmp_path: Any) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from harness import make_config

    from carslam.daemon.core import Daemon

    bus = QueuedBus(0)
    daemon = Daemon(make_config(), bus=bus, serve=False, state_dir=tmp_path)
    daemon._kernel_stamps = True  # what _start finds for a bus with a socket (SocketCAN)
    daemon.ready.set()
    late = can.Message(arbitration_id=0x7FF, data=bytes(8), timestamp=time.time() - 0.4)
    daemon._on_message(late)
    assert daemon.teleop.bus_late and daemon.stats()["teleop"]["bus_late"]
    assert daemon.stats()["daemon"]["rx_lag_max_s"] >= 0.4
    daemon._on_message(can.Message(arbitration_id=0x7FF, data=bytes(8), timestamp=time.time()))
    assert not daemon.teleop.bus_late
    # a bus without kernel stamps (python-can's virtual bus, a replay) never holds
    daemon._kernel_stamps = False
    daemon._on_message(late)
    assert not daemon.teleop.bus_late
    bus.shutdown()
