"""Exploration live, in real time: the daemon, the simulated car and a client, on one machine.

:class:`LiveExplore` runs, in one process, what runs on the car and beside it:

- the daemon (:class:`carslam.daemon.Daemon`, what ``carslam run`` runs, its explorer
  included) on an in-process python-can ``virtual`` bus, serving its ZeroMQ streams on
  127.0.0.1 with teleop on;
- the fake STM32 fed by the simulator (:class:`carslam.sim.demo.LiveSimulator`: the reference
  car's ``noisy`` profile in a world, moving obstacles included) in real time on the same bus,
  recorded with its truth;
- a listener on the bus that keeps every DRIVE_CMD the car got (:attr:`LiveExplore.drive`);
- clients: :meth:`LiveExplore.request` sends ``explore`` requests over the ROUTER exactly as
  ``carslam explore`` does (a new connection each, off the loop).

:func:`explore_live` is ``carslam demo --explore --live``: start exploring over the ROUTER
after the car stood still for :data:`STAND_S`, and measure what ``demo --explore`` measures
(coverage against the world's truth, collisions, the firmware's deadman trips, time to 95 %,
path length, finished, the explorer's CPU) until the explorer finished or ``duration_s``.
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from carslam.errors import CarslamError

#: stand still this long before exploring (the gyro bias is learnt at standstill)
STAND_S = 2.0
COVERAGE_PERIOD_S = 1.0
DRIVE_FRAMES_KEPT = 100_000


class LiveExplore:
    """``async with LiveExplore(out, world="office") as run: ...`` (see the module docstring).

    ``config``: sections to override in the daemon's configuration (``{"slam": {...}}``).
    """

    def __init__(
        self,
        out: str | Path,
        *,
        world: str = "office",
        seed: int = 0,
        config: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        self.out = Path(out)
        self.world_name = world
        self.seed = seed
        self.overrides = config or {}
        #: (monotonic time, DriveCmd) of every DRIVE_CMD on the bus (bounded)
        self.drive: collections.deque[tuple[float, Any]] = collections.deque(
            maxlen=DRIVE_FRAMES_KEPT
        )
        self._stop_listen = threading.Event()
        self.daemon: Any = None
        self.sim: Any = None

    async def __aenter__(self) -> LiveExplore:
        from carslam.config import config_from_mapping
        from carslam.daemon import Daemon
        from carslam.sim.demo import LiveSimulator
        from carslam.transport.config import free_port_pair, local_endpoints
        from firmware_protocol.bus import open_bus

        self.out.mkdir(parents=True, exist_ok=True)
        self.channel = f"carslam-explore-{os.getpid()}-{time.monotonic_ns()}"
        self.pub, self.router = local_endpoints(free_port_pair())
        data: dict[str, dict[str, Any]] = {
            "can": {"interface": "virtual", "channel": self.channel},
            "transport": {
                "pub_endpoint": self.pub,
                "router_endpoint": self.router,
                "teleop_enabled": True,
            },
            "daemon": {"save_period_s": 0.0, "seed": self.seed},
            "explore": {"enabled": True},
        }
        for name, values in self.overrides.items():
            data.setdefault(name, {}).update(values)
        cfg = config_from_mapping(data, "live explore")
        self._host_bus = open_bus("virtual", self.channel)
        self._listen_bus = open_bus("virtual", self.channel)
        self.daemon = Daemon(
            cfg, bus=self._host_bus, serve=True, state_dir=self.out / "state",
            notify=lambda **_k: False,
        )  # fmt: skip
        self._task = asyncio.create_task(self.daemon.run(), name="daemon")
        try:
            ready = asyncio.create_task(self.daemon.ready.wait())
            await asyncio.wait({ready, self._task}, return_when=asyncio.FIRST_COMPLETED)
            if self._task.done():
                await self._task
                raise CarslamError("the daemon stopped before it was ready")
            if self.daemon.explore is None:
                raise CarslamError("the daemon runs no explorer ([explore] enabled = false?)")
            self._listener = threading.Thread(target=self._listen, daemon=True)
            self._listener.start()
            self.sim = LiveSimulator(self.channel, self.world_name, self.seed, None,
                                     self.out / "recording")  # fmt: skip
            self.sim.start()
        except BaseException:
            await self._close()
            raise
        self.t0 = time.monotonic()
        return self

    def _listen(self) -> None:
        from firmware_protocol import codec
        from firmware_protocol.frames import DriveCmd

        while not self._stop_listen.is_set():
            msg = self._listen_bus.recv(timeout=0.05)
            if msg is None or msg.arbitration_id != DriveCmd.FRAME_ID:
                continue
            try:
                frame = codec.decode(msg)
            except Exception:
                continue
            self.drive.append((time.monotonic(), frame))

    # ------------------------------------------------------------------ what a client does
    async def request(self, action: str, timeout_s: float = 5.0) -> Any:
        """An ``explore`` request over the ROUTER (a new connection, off the loop): the reply."""
        from carslam.transport.client import explore_request

        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(
            None, lambda: explore_request(self.router, action, timeout_s=timeout_s)
        )

    # ------------------------------------------------------------------ what is measured
    def true_pose(self) -> tuple[float, float, float]:
        _, pose = self.sim.state()
        return (float(pose[0]), float(pose[1]), float(pose[2]))

    def frames_since(self, t_mono: float) -> list[Any]:
        return [f for t, f in list(self.drive) if t >= t_mono]

    async def coverage(self) -> float:
        """The daemon's map against the world's truth (:class:`TruthCoverage`), 0..1."""
        from carslam.explore.sim import TruthCoverage

        loop = asyncio.get_running_loop()
        if not hasattr(self, "_truth"):  # (all of it off the loop: it must not stall DRIVE_CMD)
            self._truth = await loop.run_in_executor(None, TruthCoverage, self.sim.world)
        grid = await loop.run_in_executor(self.daemon.slam.executor, self.daemon.explore._map)
        if grid is None:
            return 0.0
        return float(await loop.run_in_executor(None, self._truth.coverage, grid))

    async def __aexit__(self, *exc: object) -> None:
        await self._close()

    async def _close(self) -> None:
        self._stop_listen.set()
        if self.sim is not None:
            self.sim.close()
        if self.daemon is not None:
            self.daemon.request_stop()
            try:
                await asyncio.wait_for(asyncio.shield(self._task), 60)
            finally:
                self._host_bus.shutdown()
                if hasattr(self, "_listener"):
                    self._listener.join(timeout=2)
                self._listen_bus.shutdown()


async def _explore_live(
    world: str, duration_s: float, out: Path, seed: int, log: TextIO | None
) -> dict[str, Any]:
    async with LiveExplore(out, world=world, seed=seed) as run:
        if log is not None:
            log.write(
                f"explore live: the '{world}' world in real time; streams on {run.pub} "
                f"(carslam viewer --connect {run.pub}; carslam explore --connect {run.pub} "
                "status)\n"
            )
            log.flush()
        await asyncio.sleep(STAND_S)
        reply = await run.request("start")
        if not reply.accepted:
            raise CarslamError(f"the daemon refused explore start: {reply.reason}")
        drv = run.daemon.explore
        t_start = time.monotonic()
        cpu0 = drv.explorer.stats.cpu_s
        series: list[tuple[float, float]] = []
        path_m, last = 0.0, run.true_pose()
        next_cov = t_start
        while time.monotonic() - t_start < duration_s:
            await asyncio.sleep(0.1)
            if run.sim.errors:
                raise run.sim.errors[0]
            pose = run.true_pose()
            path_m += math.hypot(pose[0] - last[0], pose[1] - last[1])
            last = pose
            if time.monotonic() >= next_cov:
                next_cov += COVERAGE_PERIOD_S
                t = time.monotonic() - t_start
                series.append((t, await run.coverage()))
                if log is not None:
                    log.write(f"  t={t:5.1f}s  {drv.state:<10} coverage {series[-1][1]:.3f}\n")
                    log.flush()
            if drv.explorer.finished:
                break
        elapsed = time.monotonic() - t_start
        final = await run.coverage()
        series.append((elapsed, final))
        await run.request("stop")
        await asyncio.sleep(0.5)
        status = drv.status()
        cpu = drv.explorer.stats.cpu_s - cpu0
        emulator = run.sim.emulator
        doc = {
            "coverage": round(final, 4),
            "collisions": len(run.sim.source.collisions),
            "deadman_trips": int(emulator.deadman_trips) if emulator is not None else 0,
            "time_to_95_s": next((round(t, 2) for t, c in series if c >= 0.95), None),
            "path_length_m": round(path_m, 2),
            "finished": bool(drv.explorer.finished),
            "explore_cpu_cores": round(cpu / max(elapsed, 1e-9), 4),
        }
        details = {
            "world": world,
            "mode": "live (real time: daemon + fake STM32 + simulator)",
            "explored_s": round(elapsed, 2),
            "explorer": status,
            "daemon_cpu_pct": run.daemon.health.cpu_pct,
            "explore_commands_per_s": round(status["commands"] / max(elapsed, 1e-9), 1),
            "loop_longest_gap_s": round(run.daemon.tx.longest_gap_s, 4),
            "slam_processed": run.daemon.stats()["slam"].get("processed"),
            "coverage_series": [[round(t, 2), round(c, 4)] for t, c in series],
            "collision_poses": [
                [round(c.t_s, 2), round(c.x_m, 3), round(c.y_m, 3), round(c.yaw_rad, 3)]
                for c in run.sim.source.collisions
            ],
        }
        snap = await run.daemon.take_snapshot()
    from carslam.io.mapfiles import write_map_png

    (out / "explore.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    (out / "explore-details.json").write_text(json.dumps(details, indent=2) + "\n", "utf-8")
    _write_png(out / "map.png", snap, write_map_png)
    return doc


def _write_png(path: Path, snap: Any, write_map_png: Any) -> None:
    """The final map with the SLAM trajectory (nothing when no map was made)."""
    if snap.occupancy is None:
        return
    xy = snap.trajectory[:, :2] if len(snap.trajectory) else None
    write_map_png(path, snap.occupancy, snap.resolution_m, snap.origin_xy_m, xy)


def explore_live(
    world: str, duration_s: float, out: str | Path, *, seed: int = 0, log: TextIO | None = None
) -> dict[str, Any]:
    """``carslam demo --explore --live``: returns explore.json's content (also written)."""
    return asyncio.run(_explore_live(world, float(duration_s), Path(out), seed, log))
