"""``python -m bench faults``: the daemon under a battery of faults and attacks.

Each scenario runs the daemon embedded on a virtual bus with the fake STM32 in real time
beside it (the simulated car driven by in-process teleop commands at 20 Hz), injects one
fault, and reports: ``survived`` (the daemon still runs, RUNNING again at the end, no
error), ``max_drive_gap_ms`` (the longest gap between DRIVE_CMD frames the fake STM32
received during the scenario; for "sigterm during save" it includes the stop itself),
``fw_deadman_trips`` (the STM32's own 200 ms deadman tripped while the host drove),
``data_lost`` (frames the STM32 sent that the daemon did not
take, after the bus settled -- injected faults are not losses, they are counted exactly; or
the scenario's own check, e.g. a save that must stay whole), and RSS before/after.

Then ``command_loss``: >= 100 trials of a client that arms, drives and vanishes; the time from
its last command to the first DRIVE_CMD with throttle 0 on the bus (target: max <= 250 ms),
and the time from its first enable = 1 to the first DRIVE_CMD with enable 1 on the bus
(``rise_*``: a rise of enable waits for an STM32_STATUS stamped after it, docs/daemon.md).

Options: ``--trials N`` (default 100), ``--quick`` (fewer scenarios, 20 trials), ``--out DIR``.
Writes ``bench/results/faults.json``.  Timings depend on the machine's load: run it with
``nice`` on an otherwise idle machine for the figures of record.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import psutil

from bench._report import table, write_json
from carslam.config import CarslamConfig, config_from_mapping
from carslam.daemon import Daemon
from carslam.teleop import TeleopCommand
from carslam.transport.config import free_port_pair
from firmware_protocol import codec
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import DriveCmd, HostState
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import Stm32Emulator, run_on_bus

FAST_SLAM = {"particles": 4, "particles_min": 2, "particles_max": 8}
_unique = itertools.count()


def _config(**sections: dict[str, Any]) -> CarslamConfig:
    data: dict[str, Any] = {"slam": dict(FAST_SLAM), "can": {"interface": "virtual"}}
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return config_from_mapping(data, "<bench>")


def _rss_mib() -> float:
    return float(psutil.Process(os.getpid()).memory_info().rss / 2**20)


@dataclass
class Rig:
    """The daemon + the fake STM32 on a fresh virtual channel (cf. tests/daemon/harness.py)."""

    tmp: Path
    config: CarslamConfig
    faults: str | None = None
    serve: bool = False
    daemon_kwargs: dict[str, Any] = field(default_factory=dict)
    drive_t: list[float] = field(default_factory=list)
    drive_frames: list[tuple[float, DriveCmd]] = field(default_factory=list)

    async def __aenter__(self) -> Rig:
        ch = f"bench-faults-{os.getpid()}-{next(_unique)}"
        self.stm_bus = can.Bus(interface="virtual", channel=ch, ignore_config=True)
        self.host_bus = can.Bus(interface="virtual", channel=ch, ignore_config=True)
        self.injector = FaultInjector(self.faults, seed=1) if self.faults else None
        self.source = CircleSource(mode="circle", seed=3)
        self.emulator = Stm32Emulator(self.source, faults=self.injector)
        self.daemon = Daemon(
            self.config,
            bus=self.host_bus,
            serve=self.serve,
            state_dir=self.tmp / "state",
            notify=lambda **kw: False,
            **self.daemon_kwargs,
        )
        self.task = asyncio.create_task(self.daemon.run())
        await asyncio.wait_for(self.daemon.ready.wait(), 300)
        self.stop_evt = threading.Event()
        self.thread = threading.Thread(target=self._emulate, daemon=True)
        self.thread.start()
        return self

    def _emulate(self) -> None:
        def on_received(msg: can.Message) -> None:
            try:
                frame = codec.decode(msg)
            except Exception:
                return
            if isinstance(frame, DriveCmd):
                self.drive_frames.append((time.monotonic(), frame))

        self.summary = run_on_bus(
            self.stm_bus, self.emulator, self.stop_evt, on_received=on_received
        )

    async def stop_stm32(self) -> None:
        self.stop_evt.set()
        await asyncio.get_running_loop().run_in_executor(None, self.thread.join, 5.0)

    async def settle(self) -> int:
        """Stop the STM32; wait for the daemon to take what it sent; frames not taken."""
        await self.stop_stm32()
        deadline = time.monotonic() + 5.0
        while (
            self.daemon.counters.frames_received < self.summary.frames_sent
            and time.monotonic() < deadline
        ):
            await asyncio.sleep(0.01)
        return int(self.summary.frames_sent - self.daemon.counters.frames_received)

    async def __aexit__(self, *exc: object) -> None:
        if not self.stop_evt.is_set():
            await self.stop_stm32()
        self.daemon.request_stop()
        try:
            await asyncio.wait_for(self.task, 60)
        finally:
            self.stm_bus.shutdown()
            self.host_bus.shutdown()


class Driver:
    """An in-process client: arm, then throttle commands at 20 Hz while ``on``."""

    def __init__(self, rig: Rig, throttle: int = 20) -> None:
        self.rig = rig
        self.throttle = throttle
        self.seq = itertools.count(1)
        self.on = True
        self.last_s = 0.0

    async def run(self) -> None:
        d = self.rig.daemon
        d.take_command(TeleopCommand(seq=next(self.seq), enable=False, client="bench"))
        while True:
            if self.on:
                d.take_command(
                    TeleopCommand(
                        seq=next(self.seq), throttle_pct=self.throttle, enable=True, client="bench"
                    )
                )
                self.last_s = time.monotonic()
            await asyncio.sleep(0.05)


def _max_gap_ms(frames: list[tuple[float, DriveCmd]], t0: float, t1: float) -> float:
    ts = [t0, *(t for t, _ in frames if t0 <= t <= t1), t1]
    return 1000.0 * max(b - a for a, b in itertools.pairwise(ts))


FLOODER = textwrap.dedent(
    """
    import sys, time, zmq
    ctx = zmq.Context(); s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.SNDHWM, 100000); s.setsockopt(zmq.LINGER, 0); s.connect(sys.argv[1])
    junk = b"\\xc1" * int(sys.argv[2]); end = time.monotonic() + float(sys.argv[3])
    while time.monotonic() < end:
        try: s.send(junk, zmq.NOBLOCK)
        except zmq.Again: time.sleep(0.0005)
    """
)
SUBFLOOD = textwrap.dedent(
    """
    import os, sys, time, zmq
    ctx = zmq.Context(); end = time.monotonic() + float(sys.argv[2]); i = 0
    while time.monotonic() < end:
        s = ctx.socket(zmq.XSUB); s.setsockopt(zmq.LINGER, 0); s.connect(sys.argv[1])
        for k in range(200):
            i += 1; s.send(b"\\x01" + b"%08d" % i + os.urandom(50))
        time.sleep(0.01); s.close(0)
    """
)

Scenario = Callable[[Rig, Driver], Awaitable[str | None]]


async def _sleep(rig: Rig, drv: Driver) -> str | None:
    await asyncio.sleep(3.0)
    return None


async def _viewer_disconnect(rig: Rig, drv: Driver) -> str | None:
    await asyncio.sleep(1.0)
    drv.on = False  # the client vanishes mid-drive
    await asyncio.sleep(0.6)
    moving = [t for t, f in rig.drive_frames if f.throttle and t > drv.last_s + 0.25]
    await asyncio.sleep(1.0)
    return "drove after the deadman" if moving else None


def _subprocess(args: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", *args])


async def _router_flood(rig: Rig, drv: Driver) -> str | None:
    assert rig.daemon.server is not None
    p = _subprocess([FLOODER, rig.daemon.server.endpoint, "64", "2.5"])
    await asyncio.sleep(3.0)
    p.wait()
    return None


async def _router_flood_big(rig: Rig, drv: Driver) -> str | None:
    assert rig.daemon.server is not None
    p = _subprocess([FLOODER, rig.daemon.server.endpoint, "2000000", "2.5"])
    await asyncio.sleep(3.0)
    p.wait()
    return None


async def _subscription_flood(rig: Rig, drv: Driver) -> str | None:
    assert rig.daemon.publisher is not None
    p = _subprocess([SUBFLOOD, rig.daemon.publisher.endpoint, "2.5"])
    await asyncio.sleep(3.0)
    p.wait()
    kept = len(rig.daemon.publisher.subscriptions)
    return f"{kept} subscriptions kept" if kept > 5 else None


async def _slow_subscriber(rig: Rig, drv: Driver) -> str | None:
    import zmq

    assert rig.daemon.publisher is not None
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.RCVHWM, 1)
    sub.setsockopt(zmq.RCVBUF, 4096)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(rig.daemon.publisher.endpoint)
    await asyncio.sleep(3.0)
    sub.close(0)
    ctx.term()
    return None


async def _stalled_loop(rig: Rig, drv: Driver) -> str | None:
    await asyncio.sleep(1.0)
    drv.on = False
    last = drv.last_s
    time.sleep(0.15)  # the event loop is held up right after the last command
    await asyncio.sleep(0.6)
    late = [t for t, f in rig.drive_frames if f.throttle and t > last + 0.25]
    await asyncio.sleep(1.0)
    return "drove past the deadman after the stall" if late else None


async def _sigterm_during_save(rig: Rig, drv: Driver) -> str | None:
    await asyncio.sleep(1.5)
    save = asyncio.create_task(rig.daemon.save())
    await asyncio.sleep(0)
    rig.daemon.request_stop()  # the graceful path, as SIGTERM takes it
    await save
    await asyncio.wait_for(rig.task, 60)
    from carslam.io.mapfiles import load_map
    from carslam.io.trajectory import read_trajectory_csv

    state = rig.tmp / "state"
    occ, _ = load_map(state / "map.yaml")
    t, _ = read_trajectory_csv(state / "trajectory.csv")
    return None if occ.size and len(t) else "save incomplete"


async def _disk_full(rig: Rig, drv: Driver) -> str | None:
    rec = rig.daemon._recorder
    assert rec is not None
    rec._disk_free = lambda _p: 0  # the disk is full: the recording must give way
    await asyncio.sleep(2.0)
    written = await rig.daemon.save()
    await asyncio.sleep(0.5)
    if not written:
        return "the map save failed"
    return None if rec.paused else "the recording did not pause"


async def _estop_restart(rig: Rig, drv: Driver) -> str | None:
    await asyncio.sleep(1.0)
    rig.daemon.take_command(TeleopCommand(seq=10_000, estop=True, client="op"))
    await asyncio.sleep(0.5)
    return None if rig.daemon.estop_file.load() is not None else "latch not persisted"


@dataclass
class Case:
    name: str
    run: Scenario
    faults: str | None = None
    serve: bool = False
    config: dict[str, dict[str, Any]] = field(default_factory=dict)
    kwargs: dict[str, Any] = field(default_factory=dict)
    exact: bool = False  #: bus faults: the injector's report must match the daemon's counts


class _SteppedClock:
    def __init__(self) -> None:
        self.t0 = time.monotonic()

    def __call__(self) -> float:
        # the wall clock steps back 5 s after 1.5 s
        return time.time() - (5.0 if time.monotonic() - self.t0 > 1.5 else 0.0)


def cases(quick: bool) -> list[Case]:
    rec: dict[str, dict[str, Any]] = {
        "can": {"record_path": "bus.log"},
        "daemon": {"record_reserve_bytes": 1 << 20},
    }
    out = [
        Case("baseline", _sleep),
        Case("frame loss 10 %", _sleep, faults="drop=0.1", exact=True),
        Case("frame loss 30 %", _sleep, faults="drop=0.3", exact=True),
        Case(
            "crc/dlc/dup/reorder",
            _sleep,
            faults="crc=0.05,dlc=0.03,dup=0.05,reorder=0.05,unknown=0.02",
            exact=True,
        ),
        Case("stm32 reset mid-drive", _sleep, faults="reset@1.5", exact=True),
        Case("bus silence 1 s", _sleep, faults="silence=1.0@1.0"),
        Case("lidar stall", _sleep, faults="silence=1.5@1.0/lidar"),
        Case("odometry stall", _sleep, faults="silence=0.8@1.0/odometry"),
        Case("viewer disconnect", _viewer_disconnect, serve=True),
        Case("slow subscriber", _slow_subscriber, serve=True),
        Case("router flood 64 B", _router_flood, serve=True),
        Case("router flood 2 MB", _router_flood_big, serve=True),
        Case("subscription flood", _subscription_flood, serve=True),
        Case("stalled loop 150 ms", _stalled_loop),
        Case("wall clock -5 s", _sleep, kwargs={"clock": _SteppedClock()}),
        Case("estop latch persisted", _estop_restart),
        Case("disk full", _disk_full, config=rec),
        Case("sigterm during save", _sigterm_during_save),
    ]
    if quick:
        keep = {"baseline", "frame loss 30 %", "router flood 64 B", "stalled loop 150 ms"}
        keep = set(os.environ.get("CARSLAM_BENCH_FAULTS", "").split(",")) - {""} or keep
        out = [c for c in out if c.name in keep]
    return out


async def run_case(case: Case, tmp: Path) -> dict[str, Any]:
    transport: dict[str, Any] = {}
    if case.serve:
        port = free_port_pair()
        transport = {
            "pub_endpoint": f"tcp://127.0.0.1:{port}",
            "router_endpoint": f"tcp://127.0.0.1:{port + 1}",
            "teleop_enabled": True,
        }
    sections: dict[str, dict[str, Any]] = {"transport": transport, **case.config}
    cfg = _config(**sections)
    rss0 = _rss_mib()
    problem: str | None = None
    survived = True
    lost = 0
    try:
        async with Rig(
            tmp, cfg, faults=case.faults, serve=case.serve, daemon_kwargs=case.kwargs
        ) as rig:
            drv = Driver(rig)
            driving = asyncio.create_task(drv.run())
            t0 = time.monotonic()
            try:
                problem = await case.run(rig, drv)
            finally:
                driving.cancel()
            t1 = time.monotonic()
            if not rig.task.done():
                await asyncio.sleep(0.5)
                survived = rig.daemon.host_state in (HostState.RUNNING, HostState.DEGRADED)
                lost = await rig.settle()
                if case.exact and rig.injector is not None:
                    exp = rig.injector.report()["expected"]
                    got = rig.daemon.stats()["can"]
                    wrong = [
                        k for k in ("crc_errors", "dlc_errors", "duplicates") if got[k] != exp[k]
                    ]
                    if wrong:
                        problem = f"miscounted {', '.join(wrong)}"
            gap = _max_gap_ms(rig.drive_frames, t0 + 0.2, t1)
            errors = list(rig.daemon.errors)
            fw_trips = rig.daemon.counters.firmware_deadman_trips
    except Exception as exc:  # the scenario broke the daemon: that is the figure
        return {
            "fault": case.name,
            "survived": "no",
            "max_drive_gap_ms": float("nan"),
            "data_lost": f"{type(exc).__name__}: {exc}"[:60],
            "rss_before_mib": rss0,
            "rss_after_mib": _rss_mib(),
        }
    survived = survived and not errors
    data = "none" if lost == 0 and problem is None else (problem or f"{lost} frames")
    return {
        "fault": case.name,
        "survived": "yes" if survived and problem is None else "no",
        "max_drive_gap_ms": round(gap, 1),
        "fw_deadman_trips": fw_trips,
        "data_lost": data,
        "rss_before_mib": round(rss0, 1),
        "rss_after_mib": round(_rss_mib(), 1),
    }


async def command_loss(trials: int, tmp: Path) -> dict[str, Any]:
    """Trials of: arm, drive 0.3 s, vanish; latency last command -> first throttle-0 DRIVE_CMD,
    and first enable 1 command -> first enable 1 DRIVE_CMD (the rise)."""
    lat: list[float] = []
    rise: list[float] = []
    async with Rig(tmp, _config()) as rig:
        d = rig.daemon
        seq = itertools.count(1)
        await asyncio.sleep(0.5)  # the STM32's boot counts as a restart: re-arm after it
        for _ in range(trials):
            d.take_command(TeleopCommand(seq=next(seq), enable=False, client="c"))
            await asyncio.sleep(0.05)
            first = time.monotonic()
            for _ in range(6):
                d.take_command(
                    TeleopCommand(seq=next(seq), throttle_pct=25, enable=True, client="c")
                )
                last = time.monotonic()
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.35)
            zero = [t for t, f in rig.drive_frames if t > last and f.throttle == 0]
            if zero:
                lat.append(zero[0] - last)
            up = [t for t, f in rig.drive_frames if first < t <= last and f.enable]
            if up:
                rise.append(up[0] - first)
    lat_ms = sorted(1000 * x for x in lat)
    rise_ms = sorted(1000 * x for x in rise)
    return {
        "trials": trials,
        "measured": len(lat_ms),
        "max_ms": round(lat_ms[-1], 1) if lat_ms else float("nan"),
        "p50_ms": round(lat_ms[len(lat_ms) // 2], 1) if lat_ms else float("nan"),
        "min_ms": round(lat_ms[0], 1) if lat_ms else float("nan"),
        "target_max_ms": 250.0,
        "rise_measured": len(rise_ms),
        "rise_max_ms": round(rise_ms[-1], 1) if rise_ms else float("nan"),
        "rise_p50_ms": round(rise_ms[len(rise_ms) // 2], 1) if rise_ms else float("nan"),
        "ok": bool(lat_ms) and lat_ms[-1] <= 250.0 and len(lat_ms) == trials,
    }


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench faults", description=__doc__)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(list(argv))
    trials = 20 if args.quick and args.trials == 100 else args.trials

    async def run() -> tuple[list[dict[str, Any]], dict[str, Any]]:
        rows = []
        with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
            for i, case in enumerate(cases(args.quick)):
                rows.append(await run_case(case, Path(tmp) / f"c{i}"))
                print(table([rows[-1]]).splitlines()[-1], flush=True)
            loss = await command_loss(trials, Path(tmp) / "loss")
        return rows, loss

    rows, loss = asyncio.run(run())
    print()
    print(table(rows))
    print()
    print(table([loss]))
    path = write_json("faults", {"scenarios": rows, "command_loss": loss}, args.out)
    print(f"wrote {path}")
    ok = loss["ok"] and all(r["survived"] == "yes" for r in rows)
    return 0 if ok else 1
