"""A rise of enable waits for an STM32_STATUS stamped after it: an STM32 reset the daemon has
not read yet never drives on a client's enable 1 (the daemon on a virtual bus with the fake
STM32 in real time)."""

from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Harness

from carslam.daemon import Daemon
from carslam.teleop import TeleopCommand
from firmware_protocol.frames import Stm32Status
from firmware_protocol.source import CircleSource

pytestmark = pytest.mark.slow

#: how late the "loaded" daemon reads STATUS frames (below one STATUS period, as in the
#: loaded test guest where the BOOT status was read after the client's enable 1)
STATUS_LATE_S = 0.08


class LateStatus:
    """The daemon reads every STM32_STATUS ``late_s`` after it arrived (in order, with its
    receive timestamp): a loaded machine, as far as the teleop rules see the bus."""

    def __init__(self, daemon: Daemon, late_s: float) -> None:
        self.daemon = daemon
        self.late_s = late_s
        self.real_feed = daemon.gateway.feed
        self.loop = asyncio.get_running_loop()
        self._passing = False
        daemon.gateway.feed = self.feed  # type: ignore[method-assign]

    def feed(self, msg: can.Message, now_s: float) -> Any:
        if msg.arbitration_id == Stm32Status.FRAME_ID and not self._passing:
            self.loop.call_later(self.late_s, self._process, msg)
            return [], []
        return self.real_feed(msg, now_s)

    def _process(self, msg: can.Message) -> None:
        self._passing = True
        try:
            self.daemon._on_message(msg)
        finally:
            self._passing = False


def _first_enable(h: Harness, after_s: float) -> float | None:
    return next((r.t_mono for r in h.drive_frames() if r.t_mono > after_s and r.frame.enable), None)


def test_a_reset_read_late_never_drives_on_the_clients_enable_1(tmp_path: Path) -> None:
    async def main() -> None:
        src = CircleSource(mode="circle", seed=4)
        throttle, steering = src.circle_command()
        async with Harness(tmp_path, source=src) as h:
            d, car = h.daemon, h.emulator.source
            assert isinstance(car, CircleSource)

            await h.run_for(0.3)
            # the daemon starts with re-arm required
            await h.client(0.1, throttle, steering, enable=False)
            t_go = time.monotonic()
            await h.client(0.5, throttle, steering)
            first = _first_enable(h, t_go)
            assert first is not None and first - t_go < 0.15 + 0.03  # 30 ms slack: busy CI
            assert car.v_m_s > 0

            await h.run_for(0.4)  # the client pauses: the daemon's deadman stops the car
            assert not any(r.frame.enable for r in h.drive_frames()[-5:])
            resets = d.gateway.stm32_state().resets  # the first BOOT seen counts as one
            late = LateStatus(d, STATUS_LATE_S)
            h.stm32_actions.append(lambda emu: emu.reset())
            while h.emulator.resets == 0:
                await asyncio.sleep(0.001)
            t_reset = time.monotonic()
            # the client resumes right after the reset, after the daemon's next enable 0 (which
            # takes the fresh STM32 from BOOT to IDLE) and before the BOOT status is read
            await asyncio.sleep(0.025)
            assert d.gateway.stm32_state().resets == resets  # not read yet
            await h.client(0.6, throttle, steering)
            assert d.gateway.stm32_state().resets == resets + 1 and d.teleop.rearm_required
            assert _first_enable(h, t_reset) is None  # no enable 1 on the bus ...
            assert not [t for t in h.driving_seen if t > t_reset]  # ... the STM32 never drove
            assert car.v_m_s == 0

            d.gateway.feed = late.real_feed  # type: ignore[method-assign]
            await asyncio.sleep(STATUS_LATE_S + 0.02)  # the delayed STATUS frames are read
            await h.client(0.1, throttle, steering, enable=False)  # the re-arm
            t_rearm = time.monotonic()
            await h.client(0.6, throttle, steering)
            first = _first_enable(h, t_rearm)
            assert first is not None and first - t_rearm < 0.15 + 0.03
            assert car.v_m_s > 0 and [t for t in h.driving_seen if t > t_rearm]
            stats = d.stats()["teleop"]
            assert stats["rise_holds"] >= 2 and stats["rise_refusals"] == 0
            assert 0.0 <= stats["rise_wait_max_s"] < 0.15
            print(f"rise latency: {first - t_rearm:.3f} s; {stats}")

    asyncio.run(main())


def test_an_estop_goes_out_at_once_while_a_rise_waits(tmp_path: Path) -> None:
    async def main() -> None:
        async with Harness(tmp_path) as h:
            d = h.daemon
            await h.run_for(0.3)
            d.take_command(TeleopCommand(seq=1, enable=False))
            await asyncio.sleep(0.05)
            LateStatus(d, 1.0)  # no STATUS read for a second: the rise cannot be confirmed
            await asyncio.sleep(0.03)
            d.take_command(TeleopCommand(seq=2, throttle_pct=20, enable=True))
            await asyncio.sleep(0.05)
            assert d.teleop.rise_waiting
            t_estop = time.monotonic()
            d.take_command(TeleopCommand(seq=3, estop=True))
            await asyncio.sleep(0.1)
        estops = [r.t_mono for r in h.drive_frames() if r.frame.estop and r.t_mono > t_estop]
        assert estops and estops[0] - t_estop < 0.02 + 0.03  # the next 20 ms tick
        assert not any(r.frame.enable for r in h.drive_frames())

    asyncio.run(main())
