"""The explorer in a running daemon, over its ROUTER: a real daemon on python-can's virtual bus.

The fast test uses the daemon tests' harness (the fake STM32 standing still); the slow one the
simulated car in the office behind the fake STM32 in real time (carslam.explore.live): the
``explore`` request makes the car drive and the map grow, a human command pauses it, an
e-stop stops it and ``explore start`` does not clear the latch, ``stop`` stops the car, and
``carslam explore`` works against the daemon.
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "daemon"))

from harness import Harness, make_config

from carslam.cli import main as cli
from carslam.explore.live import LiveExplore
from carslam.teleop import TeleopCommand
from carslam.transport.client import StreamClient, explore_request

ROUTER = {"pub_endpoint": "tcp://127.0.0.1:*", "router_endpoint": "tcp://127.0.0.1:*"}


async def _ask(router: str, action: str) -> Any:
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(None, lambda: explore_request(router, action, timeout_s=5))


def test_explore_request_reaches_the_daemons_explorer_and_never_clears_an_estop(
    tmp_path: Path,
) -> None:
    async def main() -> None:
        cfg = make_config(transport={**ROUTER, "teleop_enabled": True}, explore={"enabled": True})
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            d = h.daemon
            assert d.explore is not None and d.server is not None
            router = d.server.endpoint
            r = await _ask(router, "status")
            assert r.accepted and r.state == "idle" and r.counters["commands"] == 0
            r = await _ask(router, "start")
            assert r.accepted and r.state in ("exploring", "starting")
            assert d.explore.counters["rearms"] == 1  # the daemon starts standing: re-armed
            assert not d.teleop.rearm_required
            d.take_command(TeleopCommand(seq=1, estop=True, client="laptop"))
            await asyncio.sleep(0.1)
            assert d.explore.state == "paused" and d.teleop.estop_latched
            r = await _ask(router, "start")
            assert not r.accepted and r.reason == "estop_latched" and r.state == "paused"
            await asyncio.sleep(0.1)
            assert d.teleop.estop_latched and d.explore.state == "paused"  # the latch holds
            assert d.stats()["explore"]["refused_starts"] == 1
            r = await _ask(router, "stop")
            assert r.accepted and r.state == "stopped"
            assert d.server.stats["explore_requests"] == 4
        assert h.daemon.explore is not None and h.daemon.explore.closed

    asyncio.run(main())


def test_explore_start_needs_teleop_on(tmp_path: Path) -> None:
    async def main() -> None:
        cfg = make_config(transport=ROUTER, explore={"enabled": True})  # teleop off (the default)
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            assert h.daemon.server is not None
            r = await _ask(h.daemon.server.endpoint, "start")
            assert not r.accepted and r.reason == "teleop_disabled" and r.state == "idle"

    asyncio.run(main())


def _moving(frames: list[Any]) -> list[Any]:
    return [f for f in frames if f.throttle != 0 and f.enable]


async def _wait(cond: Any, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        await asyncio.sleep(0.05)
    return bool(cond())


@pytest.mark.slow
def test_explore_on_the_live_daemon_drives_pauses_for_a_human_and_an_estop(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    async def main() -> None:
        async with LiveExplore(tmp_path / "live", world="office") as run:
            d, drv = run.daemon, run.daemon.explore
            loop = asyncio.get_running_loop()
            await asyncio.sleep(2.0)  # stand: the gyro bias is learnt, the first map made
            cov0 = await run.coverage()
            x0, y0, _ = run.true_pose()
            # 1. the command line client starts it; the car drives and the map grows
            rc = await loop.run_in_executor(
                None, lambda: cli(["explore", "--connect", run.pub, "start"])
            )
            assert rc == 0
            assert "explore start: accepted" in capsys.readouterr().out
            t_start = time.monotonic()
            assert await _wait(lambda: len(_moving(run.frames_since(t_start))) > 50, 15)
            assert await _wait(lambda: math.dist(run.true_pose()[:2], (x0, y0)) > 0.5, 15)
            cov1 = cov0
            end = time.monotonic() + 20
            while cov1 < cov0 + 0.1 and time.monotonic() < end:
                await asyncio.sleep(0.5)
                cov1 = await run.coverage()
            assert cov1 >= cov0 + 0.1, (cov0, cov1)  # the map grows (against the truth)
            # 2. a human's command pauses it, and the human's command is what the car gets
            human = StreamClient(run.pub, run.router)
            try:
                human.send_command(throttle_pct=0, enable=True)
                assert await _wait(lambda: drv.state == "paused", 2)
                t_human = time.monotonic()
                await asyncio.sleep(0.5)
                assert not _moving(run.frames_since(t_human + 0.1))
                assert drv.counters["human_overrides"] == 1
                # the human hands back: explore start from the same client (it holds the lease)
                human.explore("start")
                end = time.monotonic() + 5  # (the client polls off the daemon's loop)
                while time.monotonic() < end and not (
                    human.explore_status is not None and human.explore_status.accepted
                ):
                    await loop.run_in_executor(None, human.poll, 0.05)
                assert human.explore_status is not None and human.explore_status.accepted
                t_again = time.monotonic()
                assert await _wait(lambda: len(_moving(run.frames_since(t_again))) > 10, 15)
                # 3. an e-stop stops it; explore start does not clear the latch
                human.send_command(estop=True)
                assert await _wait(lambda: d.teleop.estop_latched, 2)
                t_estop = time.monotonic()
                assert drv.state == "paused"
                r = await run.request("start")
                assert not r.accepted and r.reason == "estop_latched"
                await asyncio.sleep(0.5)
                after = run.frames_since(t_estop + 0.05)
                assert after and all(f.estop == 1 and f.throttle == 0 for f in after)
                assert d.teleop.estop_latched
                # released by the client that pressed it: then explore start works again
                human.send_command(estop=False, enable=False)
                assert await _wait(lambda: not d.teleop.estop_latched, 2)
            finally:
                human.close()
            await asyncio.sleep(0.6)  # the human's lease runs out
            r = await run.request("start")
            assert r.accepted, r.reason
            t_resume = time.monotonic()
            assert await _wait(lambda: len(_moving(run.frames_since(t_resume))) > 10, 15)
            # 4. stop: the car stops at once (one neutral command, then nothing)
            r = await run.request("stop")
            assert r.accepted and r.state == "stopped"
            t_stop = time.monotonic()
            await asyncio.sleep(1.0)
            late = run.frames_since(t_stop + 0.06)
            assert late and not _moving(late)
            xs, ys, _ = run.true_pose()
            await asyncio.sleep(0.5)
            assert math.dist(run.true_pose()[:2], (xs, ys)) < 0.02  # it stands
            rc = await loop.run_in_executor(
                None, lambda: cli(["explore", "--connect", run.pub, "status", "--json"])
            )
            assert rc == 0 and '"state": "stopped"' in capsys.readouterr().out
            assert not run.sim.source.collisions
            assert run.sim.emulator.deadman_trips == 0
            st = drv.status()
            assert st["commands"] > 200 and st["update_errors"] == 0

    asyncio.run(main())
