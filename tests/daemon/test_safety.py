"""Teleop safety of the live daemon under attack and faults.

A flood on the ROUTER, a restart with the e-stop latched, a stalled loop, a stepped wall clock:
the daemon embedded on a virtual bus with the fake STM32 in real time beside it
(tests/daemon/harness.py); every figure is judged on the host frames the fake STM32 received,
stamped on its own monotonic clock.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Harness, make_config

from bench.faults import SUBFLOOD  # the fault battery's subscription churn
from carslam.teleop import TeleopCommand
from carslam.transport.client import StreamClient
from carslam.transport.config import free_port_pair
from firmware_protocol.frames import DriveCmd, HostHeartbeat

pytestmark = pytest.mark.slow

FLOODER = textwrap.dedent(
    """
    import sys, time, zmq
    router, size, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    ctx = zmq.Context()
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.SNDHWM, 100000)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(router)
    junk = b"\\xc1" * size
    end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < end:
        try:
            s.send(junk, zmq.NOBLOCK)
            n += 1
        except zmq.Again:
            time.sleep(0.0005)
    print(n)
    """
)


def _gaps(frames: list[Any], t0: float, t1: float) -> float:
    """The longest gap between frames from ``t0`` to ``t1`` (the window's ends count)."""
    ts = [t0, *(r.t_mono for r in frames if t0 <= r.t_mono <= t1), t1]
    return max(b - a for a, b in itertools.pairwise(ts))


def _serve_config(**teleop: Any) -> tuple[Any, str, str]:
    port = free_port_pair()
    pub, router = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}"
    cfg = make_config(
        transport={"pub_endpoint": pub, "router_endpoint": router, "teleop_enabled": True},
        daemon={"watchdog_period_s": 0.1},
        teleop=teleop,
    )
    return cfg, pub, router


def _drive(pub: str, router: str, seconds: float, sent: list[float], estop_at_s: float) -> None:
    """A second, honest client: arm, drive at 20 Hz, press the e-stop after ``estop_at_s``."""
    with StreamClient(pub, router) as client:
        client.send_command(enable=False)
        t0 = time.monotonic()
        for i in itertools.count(1):
            if time.monotonic() - t0 >= seconds:
                break
            estop = time.monotonic() - t0 >= estop_at_s
            client.send_command(throttle_pct=30, enable=not estop, estop=estop)
            sent.append(time.monotonic())
            while time.monotonic() < t0 + 0.05 * i:
                client.poll(max(0.0, t0 + 0.05 * i - time.monotonic()))


@pytest.mark.parametrize("size", [64, 2_000_000])
def test_router_flood_keeps_cadence_other_client_and_estop(tmp_path: Path, size: int) -> None:
    """A junk flood from one peer: DRIVE_CMD / HOST_HEARTBEAT keep their cadence, another
    client still drives and its e-stop gets through, the watchdog is fed.

    The cadence is judged against the same daemon's cadence without the flood, measured just
    before in the same run (a shared machine adds its own jitter): at most 60 ms, or the
    baseline's longest gap + 50 ms when the machine alone already exceeds that.
    """

    async def main() -> None:
        cfg, pub, router = _serve_config()
        loop = asyncio.get_running_loop()
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            await h.run_for(0.3)
            t_base = time.monotonic()
            await loop.run_in_executor(None, _drive, pub, router, 1.5, [], 10.0)
            t_base_end = time.monotonic()
            flood = subprocess.Popen(
                [sys.executable, "-c", FLOODER, router, str(size), "3.0"],
                stdout=subprocess.PIPE,
                text=True,
            )
            await h.run_for(0.5)
            t_flood = time.monotonic()
            n_wd = sum(1 for n in h.notes if "WATCHDOG" in n)
            sent: list[float] = []
            await loop.run_in_executor(None, _drive, pub, router, 1.5, sent, 1.0)
            t_end = time.monotonic()
            out, _ = await loop.run_in_executor(None, flood.communicate)
            wd_during = sum(1 for n in h.notes if "WATCHDOG" in n) - n_wd
            assert h.daemon.teleop.estop_latched  # the other client's e-stop got through
            stats = dict(h.daemon.server.stats)
        drives = h.drive_frames()
        hbs = [r for r in h.host_frames if isinstance(r.frame, HostHeartbeat)]
        base = _gaps(drives, t_base, t_base_end)
        bound = max(0.06, base + 0.05)
        assert _gaps(drives, t_flood, t_end) <= bound, (base, stats)
        assert _gaps(hbs, t_flood, t_end) <= 0.1 + bound - 0.02
        assert any(r.frame.throttle == 30 and r.frame.enable for r in drives if r.t_mono > t_flood)
        assert any(r.frame.estop for r in drives if r.t_mono > t_flood)
        assert wd_during >= 0.5 * (t_end - t_flood) / 0.1  # the watchdog kept being fed
        if size < 1000:
            assert int(out) > 1000 and stats.get("dropped_rate_limited", 0) > 0, (out, stats)

    asyncio.run(main())


def test_estop_latch_survives_graceful_restart_and_a_kill(tmp_path: Path) -> None:
    async def main() -> None:
        async with Harness(tmp_path) as h:
            await h.run_for(0.2)
            h.daemon.take_command(TeleopCommand(seq=1, enable=False, client="op"))
            h.daemon.take_command(TeleopCommand(seq=2, throttle_pct=20, enable=True, client="op"))
            await h.run_for(0.1)
            h.daemon.take_command(TeleopCommand(seq=3, estop=True, client="op"))
            await h.run_for(0.1)
            # a SIGKILL now would lose nothing: the latch is on disk the moment it is taken
            from carslam.daemon.estop import EstopLatchFile

            assert EstopLatchFile(tmp_path / "state" / "estop.json").load() is not None
        # graceful stop (the SIGTERM path), then a new daemon on the same state directory
        for _ in range(2):
            async with Harness(tmp_path) as h2:
                assert h2.daemon.teleop.estop_latched and h2.daemon.teleop.rearm_required
                await h2.run_for(0.2)
                # someone else "re-arms" (enable 0 then 1): the car must not drive
                h2.daemon.take_command(TeleopCommand(seq=1, enable=False, client="x"))
                for seq in range(2, 12):
                    h2.daemon.take_command(
                        TeleopCommand(seq=seq, throttle_pct=40, enable=True, client="x")
                    )
                    await h2.run_for(0.04)
            assert not any(r.frame.enable for r in h2.drive_frames())
            assert all(r.frame.estop for r in h2.drive_frames())
        # only an explicit release clears it, and a daemon still starts needing a re-arm
        async with Harness(tmp_path) as h3:
            h3.daemon.take_command(TeleopCommand(seq=1, enable=False, client="op"))
            assert not h3.daemon.teleop.estop_latched
        async with Harness(tmp_path) as h4:
            assert not h4.daemon.teleop.estop_latched and h4.daemon.teleop.rearm_required

    asyncio.run(main())


def test_subscription_flood_with_churn_does_not_stall_the_loop(tmp_path: Path) -> None:
    """Clients connecting, sending hundreds of junk subscriptions and leaving, 100 times a
    second: every libzmq call on the XPUB slows to milliseconds.  The PUB socket is served by
    its own thread, so DRIVE_CMD keeps its 20 ms cadence (it stalled 3.3 s on the loop)."""

    async def main() -> None:
        cfg, pub, _router = _serve_config()
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            await h.run_for(0.5)
            flood = subprocess.Popen([sys.executable, "-c", SUBFLOOD, pub, "2.5"])
            try:
                t0 = time.monotonic()
                h.daemon.take_command(TeleopCommand(seq=1, enable=False))
                for seq in range(2, 60):
                    h.daemon.take_command(TeleopCommand(seq=seq, throttle_pct=20, enable=True))
                    await h.run_for(0.05)
                t1 = time.monotonic()
            finally:
                flood.wait(timeout=30)
            assert h.daemon.publisher is not None
            refused = h.daemon.publisher.diag().get("subscriptions_refused", 0)
        gap = _gaps(h.drive_frames(), t0 + 0.5, t1)
        assert refused > 1000, refused  # the flood reached the socket
        assert gap <= 0.06, f"longest DRIVE_CMD gap {gap * 1000:.0f} ms under the flood"

    asyncio.run(main())


RESTART_CLIENT = textwrap.dedent(
    """
    import asyncio, json, sys
    sys.path.insert(0, sys.argv[1])
    from pathlib import Path
    from harness import Harness, make_config
    from carslam.transport.client import StreamClient
    tmp, port, press = Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "press"
    pub, router = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}"
    cfg = make_config(
        transport={"pub_endpoint": pub, "router_endpoint": router, "teleop_enabled": True}
    )
    async def main():
        async with Harness(tmp, config=cfg, serve=True) as h:
            await h.run_for(0.3)
            with StreamClient(pub, router) as client:  # the new ROUTER's first peer
                if press:
                    client.send_command(estop=True)
                    await h.run_for(0.3)
                else:
                    client.send_command(enable=False)  # a release, then drive
                    for _ in range(15):
                        client.send_command(throttle_pct=30, enable=True)
                        await h.run_for(0.04)
            teleop = h.daemon.teleop
            result = dict(
                latched=teleop.estop_latched, by=teleop.estop_by,
                refused=teleop.counters.refused_release,
                enabled=sum(1 for r in h.drive_frames() if r.frame.enable),
            )
        print(json.dumps(result))
    asyncio.run(main())
    """
)


def test_latch_outlives_a_restart_over_the_router_without_curve(tmp_path: Path) -> None:
    """Without CURVE a client is its connection; libzmq gives the first peer of every fresh
    ROUTER process the same routing id (006b8b4567), so after a restart the first client to
    connect -- anyone -- looked like the one that pressed the e-stop, and its enable 0 released
    it (found end to end on vcan0, tests/hil/guest_daemon.py).  Each daemon is a process of its
    own here, as on the car; the identity is tagged per run now."""
    port = free_port_pair()

    def run(mode: str) -> dict[str, Any]:
        argv = [sys.executable, "-c", RESTART_CLIENT, str(Path(__file__).resolve().parent)]
        argv += [str(tmp_path), str(port), mode]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=120, check=False)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return dict(json.loads(proc.stdout.strip().splitlines()[-1]))

    pressed = run("press")
    assert pressed["latched"], pressed
    after = run("drive")
    assert after["latched"] and after["refused"] >= 1 and after["enabled"] == 0, (pressed, after)


def test_kill_minus_9_keeps_the_latch(tmp_path: Path) -> None:
    """A real SIGKILL: a daemon process latches, is killed, a new one starts latched."""
    script = textwrap.dedent(
        f"""
        import asyncio, sys, time
        sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
        from pathlib import Path
        from harness import Harness
        from carslam.teleop import TeleopCommand
        async def main():
            async with Harness(Path(sys.argv[1])) as h:
                h.daemon.take_command(TeleopCommand(seq=1, estop=True, client="op"))
                print("latched", flush=True)
                await asyncio.sleep(60)
        asyncio.run(main())
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "latched"
    finally:
        proc.kill()
        proc.wait()

    async def main() -> None:
        async with Harness(tmp_path) as h:
            assert h.daemon.teleop.estop_latched and h.daemon.teleop.rearm_required

    asyncio.run(main())


def test_deadman_counts_from_arrival_across_a_stalled_loop(tmp_path: Path) -> None:
    async def main() -> None:
        cfg, pub, router = _serve_config()
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            await h.run_for(0.3)
            client = StreamClient(pub, router)
            try:
                client.send_command(enable=False)
                for _ in range(20):
                    client.send_command(throttle_pct=30, enable=True)
                    await asyncio.sleep(0.04)
                await asyncio.sleep(0.04)
                client.send_command(throttle_pct=30, enable=True)
                last = time.monotonic()
                time.sleep(0.15)  # the loop stalls with the last command waiting in the socket
                await h.run_for(0.5)
            finally:
                client.close()
        moving = [r for r in h.drive_frames() if r.frame.enable and r.frame.throttle == 30]
        assert moving
        assert moving[-1].t_mono - last < 0.25 + 0.03, moving[-1].t_mono - last

    asyncio.run(main())


def test_a_loop_that_keeps_coming_late_stops_the_car_earlier(tmp_path: Path) -> None:
    """The loop is held up 70 ms of every 90 (other work on a starved CPU): the deadman's
    throttle-0 frame comes that late too, so the deadman must fire earlier for the car to
    stop within 250 ms of the client's last command."""

    async def hog() -> None:
        while True:
            time.sleep(0.07)
            await asyncio.sleep(0.02)

    async def main() -> tuple[float, list[Any]]:
        cfg, pub, router = _serve_config()
        async with Harness(tmp_path, config=cfg, serve=True) as h:
            await h.run_for(0.3)
            task = asyncio.get_running_loop().create_task(hog())
            client = StreamClient(pub, router)
            try:
                client.send_command(enable=False)
                await asyncio.sleep(0.05)
                for _ in range(30):
                    client.send_command(throttle_pct=30, enable=True)
                    last = time.monotonic()
                    await asyncio.sleep(0.05)
                await asyncio.sleep(0.6)
            finally:
                task.cancel()
                client.close()
            assert h.daemon.teleop.tick_lateness_s > 0.04
            return last, h.drive_frames()

    for _ in range(3):  # three clients vanishing at different phases of the hold-ups
        last, drives = asyncio.run(main())
        moving = [r for r in drives if r.frame.enable and r.frame.throttle == 30]
        assert moving, "the car never drove"
        stop = next(r for r in drives if r.t_mono > moving[-1].t_mono)
        assert stop.frame.throttle == 0 and stop.t_mono > last
        assert stop.t_mono - last <= 0.25, f"throttle 0 {1000 * (stop.t_mono - last):.0f} ms late"


class SteppedClock:
    """The wall clock, stepped back by ``step_s`` once :attr:`stepped` is set (NTP, an RTC)."""

    def __init__(self, step_s: float) -> None:
        self.step_s = step_s
        self.stepped = False

    def __call__(self) -> float:
        return time.time() - (self.step_s if self.stepped else 0.0)


def test_wall_clock_step_back_keeps_cadence_and_deadman(tmp_path: Path) -> None:
    async def main() -> None:
        clock = SteppedClock(5.0)
        async with Harness(tmp_path, daemon_kwargs={"clock": clock}) as h:
            await h.run_for(0.3)
            h.daemon.take_command(TeleopCommand(seq=1, enable=False))
            for seq in range(2, 12):
                h.daemon.take_command(TeleopCommand(seq=seq, throttle_pct=25, enable=True))
                await h.run_for(0.04)
            clock.stepped = True
            last = time.monotonic()
            await h.run_for(1.0)
        drives = h.drive_frames()
        assert _gaps(drives, last - 0.2, last + 0.9) <= 0.06
        assert sum(1 for r in drives if last < r.t_mono < last + 0.9) >= 0.8 * 0.9 / 0.02
        moving = [r for r in drives if r.frame.enable]
        assert moving and moving[-1].t_mono - last < 0.25 + 0.03
        assert isinstance(moving[-1].frame, DriveCmd)

    asyncio.run(main())
