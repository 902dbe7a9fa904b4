"""``carslam demo``'s two runs, the end-to-end system and the decode-only first stage.

The command line (:mod:`carslam.commands.demo`) parses the arguments and prints what
:func:`run_end_to_end` and :func:`run_demo` return; docs/architecture.md and the command's own
help describe what they run.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import can
import numpy as np

from carslam.errors import CarslamError
from carslam.io.meta import open_recording
from carslam.sim.drives import DriveCommand, load_drive
from carslam.sim.host import DRIVE_PERIOD_S, SimHost
from carslam.transport.config import free_port_pair, local_endpoints
from carslam.transport.pilot import ScriptedPilot
from firmware_protocol.bus import open_bus
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import Odometry, Stm32State, Stm32Status
from firmware_protocol.receiver import FrameEvent, FrameReceiver
from firmware_protocol.scan import ReassembledScan
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import BusRunSummary, Stm32Emulator, run_on_bus

if TYPE_CHECKING:
    from carslam.sim.source import SimSource

STAND_S = 0.5  #: enable = 0 this long first: BOOT -> IDLE
#: receiver counters the demo compares with the fault injector's ``expected``
CHECKED = ("crc_errors", "dlc_errors", "duplicates", "unknown_ids", "stm32_resets")


@dataclass
class HostSide:
    """The demo's host: :class:`SimHost` sends, a :class:`FrameReceiver` decodes what it saw."""

    sender: SimHost = field(default_factory=SimHost)
    receiver: FrameReceiver = field(default_factory=FrameReceiver)
    frames: int = 0
    sent: int = 0
    scans_complete: int = 0
    scans_partial: int = 0
    last_odometry: Odometry | None = None
    last_status: Stm32Status | None = None
    last_scan: ReassembledScan | None = None
    distance_m: float = 0.0
    _last_pulses: int | None = None
    #: the monotonic time ``due``'s ``now_s`` counts from (None: frames are on that clock)
    mono_start_s: float | None = None

    def due(self, cmd: DriveCommand, now_s: float) -> list[can.Message]:
        """The frames the host sends at ``now_s`` (call every 20 ms), stamped wall-clock."""
        msgs = self.sender.messages(cmd, now_s, time.time())
        self.sent += len(msgs)
        return msgs

    def take(self, msg: can.Message) -> None:
        self.frames += 1
        start_s = self.mono_start_s  # from the frames' wall-clock stamps to the clock of ``due``
        offset_s = 0.0 if start_s is None else self.sender.clock_offset_s(start_s)
        self.sender.observe(msg, offset_s)  # BOOT / FAILSAFE: the re-arm (enable = 0 once)
        for ev in self.receiver.feed(msg):
            self._event(ev)

    def _event(self, ev: object) -> None:
        if isinstance(ev, ReassembledScan):
            self.last_scan = ev
            if ev.complete:
                self.scans_complete += 1
            else:
                self.scans_partial += 1
        elif isinstance(ev, FrameEvent):
            f = ev.frame
            if isinstance(f, Odometry):
                if self._last_pulses is not None:
                    self.distance_m += ((f.pulses_left - self._last_pulses) % 256) * 0.0204
                self._last_pulses = f.pulses_left
                self.last_odometry = f
            elif isinstance(f, Stm32Status):
                if f.state == Stm32State.BOOT:
                    self._last_pulses = None  # the pulse counters restart
                self.last_status = f

    def flush(self) -> None:
        for ev in self.receiver.flush():
            self._event(ev)


def _line(t_s: float, fps: float, host: HostSide) -> str:
    st = host.last_status
    state = Stm32State(st.state).name if st else "-"
    o = host.last_odometry
    odo = (
        f"gyro {o.gyro_z_dps:+6.1f} deg/s  speed {o.wheel_speed_m_s:4.2f} m/s  "
        f"pulses L/R {o.pulses_left:3d}/{o.pulses_right:3d}  tick {o.tick_ms:4d}"
        if o
        else "no odometry yet"
    )
    s = host.receiver.stats.as_dict()
    scan = host.last_scan
    near = ""
    if scan is not None:
        valid = scan.ranges_mm[(~scan.missing) & (scan.ranges_mm > 0)]
        if valid.size:
            near = f" nearest {valid.min() / 1000:.2f} m"
    return (
        f"t={t_s:5.1f}s  {fps:5.0f} frames/s  {state:<8}  {odo}  "
        f"scans {host.scans_complete}+{host.scans_partial} partial{near}  "
        f"crc {s['crc_errors']} dup {s['duplicates']} lost {s['lost_frames']} "
        f"unknown {s['unknown_ids']} resets {s['stm32_resets']}"
    )


def run_demo(
    duration_s: float,
    *,
    faults: FaultInjector | None = None,
    seed: int = 0,
    record: Path | None = None,
    meta: dict[str, Any] | None = None,
    out: TextIO | None = None,
) -> dict[str, Any]:
    """Run the demo; print progress to ``out`` (None: silent); return the summary dict."""
    source = CircleSource(seed=seed)
    throttle, steering = source.circle_command()
    emulator = Stm32Emulator(source, faults=faults)
    channel = f"carslam-demo-{os.getpid()}-{time.monotonic_ns()}"
    writer = open_recording(record, source.world(), meta or {}) if record else None
    stm32_bus = open_bus("virtual", channel)
    host_bus = open_bus("virtual", channel)
    if writer is not None:
        truth = writer
        emulator.on_odometry = lambda t_s: truth.write_truth(emulator.t0 + t_s, *source.pose())
    stop = threading.Event()
    result: dict[str, BusRunSummary] = {}
    errors: list[BaseException] = []

    def stm32_thread() -> None:
        try:
            result["bus"] = run_on_bus(stm32_bus, emulator, stop, duration_s=duration_s)
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)
            stop.set()

    host = HostSide()

    th = threading.Thread(target=stm32_thread, name="fake-stm32", daemon=True)
    th.start()
    t_start = time.monotonic()
    host.mono_start_s = t_start
    next_tick = 0.0
    next_print, frames_at_print = 1.0, 0
    try:
        while th.is_alive():
            t = time.monotonic() - t_start
            if t >= next_tick:
                # the client's side: stand until the STM32 is IDLE (after boot, a reset or a
                # FAILSAFE), then drive the circle; SimHost adds the daemon's rules
                st = host.last_status
                ready = st is not None and st.state in (Stm32State.IDLE, Stm32State.DRIVING)
                cmd = DriveCommand(throttle, steering, t >= STAND_S and ready)
                for tx in host.due(cmd, next_tick):
                    host_bus.send(tx)
                    if writer is not None:
                        writer(tx)
                next_tick += DRIVE_PERIOD_S
                if next_tick <= t:  # the loop stalled: one tick, not a burst
                    next_tick = t + DRIVE_PERIOD_S
            if t >= next_print:
                if out is not None:
                    out.write(_line(t, host.frames - frames_at_print, host) + "\n")
                    out.flush()
                frames_at_print = host.frames
                next_print += 1.0
            wait = min(next_tick, next_print) - (time.monotonic() - t_start)
            msg = host_bus.recv(timeout=max(0.0, min(wait, 0.01)))
            while msg is not None:
                if writer is not None:
                    writer(msg)
                host.take(msg)
                msg = host_bus.recv(timeout=0.0)
    finally:
        stop.set()
        th.join(timeout=5)
        while (msg := host_bus.recv(timeout=0.05)) is not None:
            if writer is not None:
                writer(msg)
            host.take(msg)
        host.flush()
        stm32_bus.shutdown()
        host_bus.shutdown()
        if writer is not None:
            writer.stop()
    if errors:
        raise errors[0]
    bus = result.get("bus")
    rx = host.receiver.stats.as_dict()
    summary: dict[str, Any] = {
        "duration_s": round(time.monotonic() - t_start, 3),
        "frames_received": host.frames,
        "frames_sent_by_host": host.sent,
        "frames_per_s": round(host.frames / max(duration_s, 1e-9), 1),
        "scans_complete": host.scans_complete,
        "scans_partial": host.scans_partial,
        "distance_from_pulses_m": round(host.distance_m, 3),
        "true_pose": [round(v, 4) for v in source.pose()],
        "stm32_state": Stm32State(host.last_status.state).name if host.last_status else None,
        "receive_stats": rx,
        "stm32": emulator.stats(),
        "stm32_bus": bus.as_dict() if bus else None,
    }
    problems: list[str] = []
    if host.scans_complete == 0 and faults is None:
        problems.append("no complete scan was reassembled")
    if summary["stm32_state"] != "DRIVING" and faults is None:
        problems.append(f"the STM32 ended in state {summary['stm32_state']}, not DRIVING")
    if faults is not None:
        report = faults.report()
        summary["faults"] = report
        for key in CHECKED:
            want, got = report["expected"][key], rx.get(key)
            if want != got:
                problems.append(f"receiver counted {key} {got}, the injector {want}")
        if report["ambiguous_gaps"] == 0:
            for key in ("counter_values_missing", "lost_frames"):
                want, got = report["expected"][key], rx.get(key)
                if want != got:
                    problems.append(f"receiver counted {key} {got}, the injector {want}")
    elif any(rx.get(k) for k in ("crc_errors", "dlc_errors", "duplicates", "lost_frames")):
        problems.append("receive errors on a clean bus")
    summary["problems"] = problems
    return summary


# ---------------------------------------------------------------------------------------------
# stage two: the end-to-end demo (simulator + fake STM32 + daemon + viewer)

#: where the end-to-end demo writes by default
DEFAULT_OUT = Path("out/demo")
#: accuracy the end-to-end demo must reach against the simulator's truth (ATE RMSE, m)
MAX_ATE_RMSE_M = 0.3


def _display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _viewer_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("carslam.commands.viewer") is not None


class LiveSimulator:
    """The simulated car behind the fake STM32 on the bus, in real time, recorded (both
    directions): :func:`carslam.sim.online.run_online` on a thread, with the daemon as the host.
    """

    def __init__(
        self,
        channel: str,
        world_name: str,
        seed: int,
        faults: FaultInjector | None,
        record: Path,
    ) -> None:
        from carslam.sim.model import resolve_model
        from carslam.sim.world import load_world

        self.world = load_world(world_name)
        self.model = resolve_model(profile="noisy")
        self.channel, self.seed, self.faults, self.record = channel, seed, faults, record
        self.source: SimSource | None = None
        self.emulator: Stm32Emulator | None = None
        self.stop = threading.Event()
        self.started = threading.Event()
        self.summary: dict[str, Any] | None = None
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, name="demo-sim", daemon=True)

    def _on_start(self, source: SimSource, emulator: Stm32Emulator) -> None:
        self.source, self.emulator = source, emulator
        self.started.set()

    def _run(self) -> None:
        from carslam.sim.online import run_online

        try:
            self.summary = run_online(
                self.world,
                self.model,
                None,
                bus_factory=lambda: open_bus("virtual", self.channel),
                stop=self.stop,
                seed=self.seed,
                record_dir=self.record,
                faults=self.faults,
                on_start=self._on_start,
                drive_name="teleop",
                command="demo",
            )
        except BaseException as exc:  # reported by the main thread
            self.errors.append(exc)
        finally:
            self.started.set()

    def start(self) -> None:
        self.thread.start()
        self.started.wait(60.0)
        if self.errors:
            raise self.errors[0]
        if self.source is None:
            raise CarslamError("the simulator did not start")

    def state(self) -> tuple[float, tuple[float, float, float]]:
        """The car's simulation time and true pose (what the pilot steers by)."""
        assert self.source is not None
        return self.source.t_s, self.source.pose()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)


def _start_viewer(
    pub: str, out: Path, duration_s: float, mode: str
) -> subprocess.Popen[bytes] | None:
    """The viewer: a window with a display, else headless into OUT/viewer.png (if it exists)."""
    if mode == "off" or not _viewer_available():
        return None
    cmd = [sys.executable, "-m", "carslam.cli", "viewer", "--connect", pub, "--view-only"]
    if mode == "headless" or (mode == "auto" and not _display_available()):
        cmd += ["--headless", "--out", str(out / "viewer.png"), "--duration", f"{duration_s:.1f}"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _accuracy(out: Path, record: Path) -> dict[str, Any]:
    from carslam.evaluate.truth import evaluate_truth
    from carslam.io.trajectory import read_trajectory_csv
    from firmware_protocol.recording import Recording

    t_est, est = read_trajectory_csv(out / "trajectory.csv")
    truth = Recording.open(record).truth
    if truth is None or len(truth) == 0 or len(t_est) == 0:
        return {"error": "no trajectory or no truth"}
    t_truth = np.asarray(truth["t"], dtype=np.float64)
    poses = np.column_stack([truth["x"], truth["y"], truth["yaw"]]).astype(np.float64)
    res = evaluate_truth(t_est, est, t_truth, poses)
    return dict(res.__dict__)


async def _end_to_end(
    out: Path,
    *,
    world: str,
    drive: str,
    duration_s: float,
    seed: int,
    faults: FaultInjector | None,
    viewer: str,
    record: Path | None,
    log: TextIO | None,
) -> dict[str, Any]:
    from carslam.config import config_from_mapping
    from carslam.daemon import Daemon

    out.mkdir(parents=True, exist_ok=True)
    record = record if record is not None else out / "recording"
    channel = f"carslam-demo-{os.getpid()}-{time.monotonic_ns()}"
    port = free_port_pair()
    pub, router = local_endpoints(port)
    cfg = config_from_mapping(
        {
            "can": {"interface": "virtual", "channel": channel},
            "transport": {"pub_endpoint": pub, "router_endpoint": router, "teleop_enabled": True},
            "daemon": {"save_period_s": 10.0, "seed": seed},
        },
        "demo",
    )
    say = (lambda text: (log.write(text + "\n"), log.flush())) if log is not None else None
    if say:
        say("demo: loading the SLAM kernels (the first run compiles them) ...")
    # The simulator's kernels are loaded before the daemon starts, not by the simulator's
    # thread after READY=1: loading them (numba's cache, LLVM) holds the GIL for tenths of a
    # second, which the daemon's loop would wait for between its DRIVE_CMD ticks
    from carslam.sim import kernels as sim_kernels

    await asyncio.to_thread(sim_kernels.warm_up)
    host_bus = open_bus("virtual", channel)
    daemon = Daemon(cfg, bus=host_bus, serve=True, state_dir=out, notify=lambda **_k: False)
    task = asyncio.create_task(daemon.run(), name="daemon")
    sim: LiveSimulator | None = None
    pilot: ScriptedPilot | None = None
    viewer_proc: subprocess.Popen[bytes] | None = None
    t_start = time.monotonic()
    try:
        ready = asyncio.create_task(daemon.ready.wait())
        await asyncio.wait({ready, task}, return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            await task
            raise CarslamError("the daemon stopped before it was ready")
        sim = LiveSimulator(channel, world, seed, faults, record)
        await asyncio.to_thread(sim.start)  # it waits for the simulator: not on the loop
        viewer_proc = _start_viewer(pub, out, duration_s + 3.0, viewer)
        route = load_drive(drive, sim.model.car)
        pilot = ScriptedPilot(pub, router, route, sim.state, duration_s)
        pilot.start()
        if say:
            say(
                f"demo: driving the '{drive}' route in the '{world}' world for up to "
                f"{duration_s:.0f} s; streams on {pub} (carslam viewer --connect {pub})"
            )
        next_print = time.monotonic() + 1.0
        while not pilot.done.is_set():
            await asyncio.sleep(0.05)
            if sim.errors:
                raise sim.errors[0]
            if say and time.monotonic() >= next_print:
                next_print += 2.0
                st = daemon.stats()
                _, (x, y, _) = sim.state()
                mx, my, _ = daemon.last_pose_map
                say(
                    f"  t={time.monotonic() - t_start:5.1f}s  {daemon.host_state.name:<8} "
                    f"truth ({x:5.2f}, {y:5.2f})  slam ({mx:5.2f}, {my:5.2f}) [own frame]  "
                    f"scans {st['can']['scans_complete']}+{st['can']['scans_partial']}  "
                    f"processed {st['slam']['processed']}  particles {st['slam']['particles']}  "
                    f"lost {st['can']['lost_frames']}  CPU {st['cpu_pct']:.0f}%"
                )
        await asyncio.sleep(1.0)  # let the car stop and the last scans through
        sim.close()
        await daemon.drain(timeout_s=60.0)
        stats = daemon.stats()
    finally:
        if pilot is not None:
            pilot.stop.set()
        if sim is not None and sim.thread.is_alive():
            sim.close()
        daemon.request_stop()  # the final save writes map.* and trajectory.csv into OUT
        try:
            await asyncio.wait_for(asyncio.shield(task), 60)
        finally:
            host_bus.shutdown()
            if viewer_proc is not None:
                try:
                    viewer_proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    viewer_proc.terminate()
    assert sim is not None and pilot is not None
    assert sim.source is not None and sim.emulator is not None
    if pilot.errors:
        raise pilot.errors[0]
    accuracy = _accuracy(out, record)
    summary: dict[str, Any] = {
        "world": world,
        "drive": drive,
        "duration_s": round(time.monotonic() - t_start, 2),
        "driven_s": round(sim.emulator.t_s, 2),
        "out": str(out),
        "files": sorted(p.name for p in out.iterdir() if p.is_file()),
        "recording": str(record),
        "teleop_commands": pilot.commands,
        "pilot_rearms": pilot.rearms,
        "collisions": len(sim.source.collisions),
        "accuracy": accuracy,
        "scans_complete": stats["can"]["scans_complete"],
        "scans_partial": stats["can"]["scans_partial"],
        "receive_stats": stats["can"],
        "daemon": stats,
        "viewer": ("none" if viewer_proc is None else f"exit {viewer_proc.returncode}"),
    }
    problems: list[str] = []
    if "ate_rmse_m" not in accuracy:
        problems.append(f"no accuracy: {accuracy.get('error')}")
    elif accuracy["ate_rmse_m"] > MAX_ATE_RMSE_M:
        problems.append(f"ATE RMSE {accuracy['ate_rmse_m']:.3f} m > {MAX_ATE_RMSE_M} m")
    if stats["slam"]["processed"] == 0:
        problems.append("SLAM processed no scan")
    if faults is None and any(
        stats["can"].get(k) for k in ("crc_errors", "dlc_errors", "duplicates", "lost_frames")
    ):
        problems.append("receive errors on a clean bus")
    if faults is not None:
        rep = faults.report()
        summary["faults"] = rep
        for key in CHECKED:
            if rep["expected"][key] != stats["can"].get(key):
                problems.append(
                    f"daemon counted {key} {stats['can'].get(key)}, injected {rep['expected'][key]}"
                )
    summary["problems"] = problems
    return summary


def run_end_to_end(
    out: Path = DEFAULT_OUT,
    *,
    world: str = "office",
    drive: str = "office",
    duration_s: float = 40.0,
    seed: int = 0,
    faults: FaultInjector | None = None,
    viewer: str = "auto",
    record: Path | None = None,
    log: TextIO | None = None,
) -> dict[str, Any]:
    """Simulator + fake STM32 + daemon (+ viewer): drive, map, save, compare with the truth."""
    return asyncio.run(
        _end_to_end(
            out,
            world=world,
            drive=drive,
            duration_s=duration_s,
            seed=seed,
            faults=faults,
            viewer=viewer,
            record=record,
            log=log,
        )
    )
