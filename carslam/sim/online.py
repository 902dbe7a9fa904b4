"""Real time: the fake STM32 on a bus with :class:`SimSource` as its source.

:func:`firmware_protocol.stm32.run_on_bus` runs the emulator against a monotonic clock; the
simulated STM32 obeys every DRIVE_CMD on the bus, so the daemon's teleop (or the viewer's
keyboard) drives the simulated car exactly as it would drive the real one.  With a drive the
simulator also plays the host (:class:`carslam.sim.host.SimHost`, as offline) on its own thread
and a second bus handle (same channel): DRIVE_CMD every 20 ms, HOST_HEARTBEAT at 10 Hz, AUX_CMD
on change and every 500 ms; without one (``--drive live``) it only listens.  The host thread
steers on the source's pose snapshot (published under a lock after each step), never on the
state the integrator is writing.  A recording, when asked for, gets every frame the
emulator sends and every frame it receives (both directions), and the truth at 100 Hz on the
bus's wall clock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from carslam.io.meta import WALL_CLOCK
from carslam.sim.drives import AnyDrive
from carslam.sim.host import DRIVE_PERIOD_S, SimHost
from carslam.sim.model import CarModel
from carslam.sim.runner import check_duration, fault_injector, sim_meta
from carslam.sim.source import SimSource
from carslam.sim.world import World
from firmware_protocol.faults import FaultInjector
from firmware_protocol.recording import RecordingWriter
from firmware_protocol.stm32 import Stm32Emulator, run_on_bus

log = logging.getLogger(__name__)


def _host_loop(
    bus: can.BusABC,
    source: SimSource,
    stop: threading.Event,
    end_when_done: bool,
    counts: dict[str, int],
) -> None:
    """The simulated host (:class:`~carslam.sim.host.SimHost`) on the bus in real time.

    Every 20 ms: drain the bus handle (the STM32's frames arrive there too; a STATUS reporting
    a deadman FAILSAFE -- e.g. after a stall of this process -- or a restart makes the host
    re-arm with one enable = 0 command), take the drive's command for the source's latest
    pose snapshot, send the frames due.
    """
    host = SimHost()
    start = time.monotonic()
    k = 0
    while not stop.is_set():
        due = start + k * DRIVE_PERIOD_S
        wait = due - time.monotonic()
        if wait > 0 and stop.wait(wait):
            break
        msg = bus.recv(timeout=0.0)
        while msg is not None:
            host.observe(msg, host.clock_offset_s(start))
            msg = bus.recv(timeout=0.0)
        t_sim, _ = source.snapshot()
        cmd = source.host_command(t_sim)
        if cmd is None:
            return
        for m in host.messages(cmd, time.monotonic() - start, timestamp=time.time()):
            try:
                bus.send(m, timeout=0.01)
                counts["host_frames"] += 1
            except can.CanError as exc:
                counts["host_send_errors"] += 1
                log.debug("host send failed: %s", exc)
        counts["host_rearms"] = host.rearms
        if end_when_done and source.drive is not None and source.drive.finished(t_sim):
            stop.set()
        k += 1


def run_online(
    world: World,
    model: CarModel,
    drive: AnyDrive | None,
    *,
    bus_factory: Callable[[], can.BusABC],
    stop: threading.Event,
    seed: int = 0,
    duration_s: float | None = None,
    record_dir: str | Path | None = None,
    faults: str | FaultInjector | None = None,
    plot_path: str | Path | None = None,
    on_start: Callable[[SimSource, Stm32Emulator], object] | None = None,
    drive_name: str | None = None,
    command: str = "sim",
) -> dict[str, Any]:
    """Run until ``stop``, ``duration_s``, or (with a drive and no duration) the drive's end.

    ``faults``: a SPEC or a ready :class:`FaultInjector`.  ``drive`` None: the host is someone
    else on the bus (the daemon); ``on_start(source, emulator)`` is called before the run
    starts, for a caller that watches the car (the demo's pilot).  ``drive_name`` and
    ``command`` go into meta.json (``drive``, ``generator``).
    """
    check_duration(duration_s)
    source = SimSource(world, model, drive, seed)
    injector = faults if isinstance(faults, FaultInjector) else fault_injector(faults, seed)
    emulator = Stm32Emulator(source, faults=injector, period_10us=source.lidar.period_10us)
    truth: list[tuple[float, float, float, float]] = []
    writer: RecordingWriter | None = None
    name = drive_name or (drive.name if drive else "live")
    meta = sim_meta(
        source, name, emulator.n_bins, emulator.period_10us, command=command, clock=WALL_CLOCK
    )
    if record_dir is not None:
        writer = RecordingWriter(Path(record_dir), world=world.to_json_dict(), meta=meta)

    def on_truth(t_s: float, x: float, y: float, yaw: float) -> None:
        if plot_path is not None:  # kept in memory only for the plot
            truth.append((t_s, x, y, yaw))
        if writer is not None:
            writer.write_truth(emulator.t0 + t_s, x, y, yaw)

    source.truth_listener = on_truth
    counts = {"host_frames": 0, "host_send_errors": 0, "host_rearms": 0}
    if on_start is not None:
        on_start(source, emulator)
    stm_bus = bus_factory()
    host_bus = bus_factory() if drive is not None else None
    host_thread = None
    try:
        if host_bus is not None:
            host_thread = threading.Thread(
                target=_host_loop,
                args=(host_bus, source, stop, duration_s is None, counts),
                name="sim-host",
                daemon=True,
            )
            host_thread.start()
        bus_summary = run_on_bus(
            stm_bus,
            emulator,
            stop,
            duration_s=duration_s,
            on_sent=writer,
            on_received=writer,
        )
    finally:
        stop.set()
        if host_thread is not None:
            host_thread.join(timeout=2.0)
        for bus in (stm_bus, host_bus):
            if bus is not None:
                bus.shutdown()
        if writer is not None:
            meta.update(
                duration_s=round(emulator.t_s, 3),
                collisions=[c.__dict__ for c in source.collisions],
                emulator=emulator.stats(),
            )
            writer.meta = meta
            writer.stop()
    summary: dict[str, Any] = {
        "world": world.name,
        "drive": name,
        "profile": model.profile,
        "effects": [e.spec() for e in model.effects],
        "bus": bus_summary.as_dict(),
        "emulator": emulator.stats(),
        **counts,
        "collisions": len(source.collisions),
        "final_pose": [round(v, 4) for v in source.pose()],
        "record": str(record_dir) if record_dir is not None else None,
    }
    if plot_path is not None:
        from carslam.sim.plot import plot_run

        xy = np.array([(r[1], r[2]) for r in truth]).reshape(-1, 2)
        plot_run(plot_path, world, xy, source.pose(), source.last_scan(), model.car.lidar_mount)
        summary["plot"] = str(plot_path)
    return summary
