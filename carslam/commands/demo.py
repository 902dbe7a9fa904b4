"""``carslam demo`` (``make demo``): the whole system on one machine, no hardware.

::

    carslam demo [--duration 40] [--world office] [--drive office] [--out demo-out]
                 [--viewer auto|on|headless|off] [--faults SPEC] [--seed N] [--report FILE]
    carslam demo --decode-only [--duration 10] [--faults SPEC] [--record DIR]

End to end (the default), in one process on an in-process python-can ``virtual`` bus:

- the simulator (:class:`carslam.sim.SimSource`, the reference car's ``noisy`` profile in a
  built-in world) behind the fake STM32 (:class:`firmware_protocol.stm32.Stm32Emulator`) in
  real time, optionally behind a fault injector, recorded with its ground truth into
  ``OUT/recording`` (a recording ``carslam replay`` and ``carslam map`` read);
- the daemon (:class:`carslam.daemon.Daemon`, exactly what ``carslam run`` runs) on the same
  bus, serving its ZeroMQ streams on 127.0.0.1;
- a pilot: a teleop client that drives a built-in route (pure pursuit on the simulator's pose)
  by sending commands over ZeroMQ at 20 Hz, as the viewer's keyboard would;
- the viewer, when it is installed: a window when a display is present, otherwise headless
  into ``OUT/viewer.png``.

It ends with ``OUT/map.png`` (+ ``map.pgm``/``map.yaml`` for ROS map_server),
``OUT/trajectory.csv`` and an accuracy report against the simulator's truth (ATE RMSE, mean
position and yaw error; ``OUT/demo.json`` with ``--report``), after well under a minute of
driving.  Exit status 0 when the map and trajectory match the truth (ATE RMSE <= 0.3 m) and
the receive counts are consistent, 1 otherwise.

``--decode-only`` is the first stage: the fake STM32 decoded live, no daemon.  In one
process, on an in-process python-can ``virtual`` bus:

- the fake STM32 (:class:`firmware_protocol.stm32.Stm32Emulator` with the built-in
  :class:`~firmware_protocol.source.CircleSource`) runs in real time in a thread
  (:func:`~firmware_protocol.stm32.run_on_bus`), optionally behind a fault injector;
- the host side is the simulator's host, :class:`carslam.sim.host.SimHost` (the daemon's
  :class:`~carslam.teleop.TeleopController` with the contract's periods, the one host-side
  sender carslam has): every 20 ms it gets the circle command (enable = 0 for the first
  0.5 s and until the STM32 reports IDLE or DRIVING after a BOOT or FAILSAFE) and sends what
  the daemon sends -- DRIVE_CMD every 20 ms, HOST_HEARTBEAT at 10 Hz, AUX_CMD on change and
  every 500 ms, numbered with their alive counters, with the daemon's re-arm rules -- and it
  decodes everything it receives with :class:`firmware_protocol.receiver.FrameReceiver`, the
  pipeline every consumer uses.

Once a second it prints frames/s, the STM32 state, the last odometry in physical units, the
scans reassembled and the receive statistics; at the end a summary, and with ``--faults`` a
check that the receiver counted exactly what the injector reports.  The exit status is 0 when
the pipeline worked (scans reassembled, the car drove, counts consistent), 1 otherwise.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import can
import numpy as np

from carslam.commands.fake_stm32 import open_recording, parse_faults, recording_meta
from carslam.errors import CarslamError, ConfigError
from carslam.sim.drives import DriveCommand
from carslam.sim.host import DRIVE_PERIOD_S, SimHost
from carslam.transport.config import free_port_pair
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import Odometry, Stm32State, Stm32Status
from firmware_protocol.receiver import FrameEvent, FrameReceiver
from firmware_protocol.scan import ReassembledScan
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import BusRunSummary, Stm32Emulator, run_on_bus

STAND_S = 0.5  #: enable = 0 this long first: BOOT -> IDLE
#: receiver counters the demo compares with the fault injector's ``expected``
CHECKED = ("crc_errors", "dlc_errors", "duplicates", "unknown_ids", "stm32_resets")


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="simulator + fake STM32 + daemon + viewer: drive, map, compare with the truth",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="seconds of driving (end to end: 40; --decode-only: 10)",
    )
    p.add_argument("--world", default="office", help="built-in world (office)")
    p.add_argument("--drive", default="office", help="built-in route the pilot drives (office)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR", help="output folder")
    p.add_argument(
        "--viewer",
        choices=("auto", "on", "headless", "off"),
        default="auto",
        help="auto: a window with a display, else headless into OUT/viewer.png",
    )
    p.add_argument("--decode-only", action="store_true", help="stage one: live decode only")
    p.add_argument("--faults", metavar="SPEC", default=None, help="faults to inject")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="record the drive (end to end: OUT/recording by default)",
    )
    p.add_argument("--report", type=Path, default=None, metavar="FILE", help="summary as JSON")
    p.add_argument("--quiet", action="store_true", help="only the summary")
    p.add_argument(
        "--explore",
        action="store_true",
        help="the car explores --world (NAME or FILE.json) by itself: OUT/explore.json + map.png",
    )
    p.set_defaults(func=_do_demo)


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

    def due(self, cmd: DriveCommand, now_s: float) -> list[can.Message]:
        """The frames the host sends at ``now_s`` (call every 20 ms), stamped wall-clock."""
        msgs = self.sender.messages(cmd, now_s, time.time())
        self.sent += len(msgs)
        return msgs

    def take(self, msg: can.Message) -> None:
        self.frames += 1
        self.sender.observe(msg)  # BOOT / FAILSAFE: the re-arm (enable = 0 once)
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
    stm32_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    host_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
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


def print_summary(summary: dict[str, Any], out: TextIO) -> None:
    w = out.write
    rx = summary["receive_stats"]
    w(
        f"demo: {summary['duration_s']:.1f} s, {summary['frames_received']} frames received "
        f"({summary['frames_per_s']:.0f}/s), {summary['frames_sent_by_host']} sent by the host\n"
    )
    w(
        f"  scans: {summary['scans_complete']} complete, {summary['scans_partial']} partial, "
        f"{rx['scans_dropped']} dropped, {rx['checksum_mismatches']} checksum mismatches\n"
    )
    w(
        f"  STM32 state {summary['stm32_state']}; distance from Hall pulses "
        f"{summary['distance_from_pulses_m']:.2f} m; true pose (x, y, yaw) {summary['true_pose']}\n"
    )
    w("  receive stats: " + ", ".join(f"{k} {v}" for k, v in rx.items() if v) + "\n")
    if "faults" in summary:
        exp = summary["faults"]["expected"]
        w("  injected (expected counts): " + ", ".join(f"{k} {v}" for k, v in exp.items()) + "\n")
    if summary["problems"]:
        for p in summary["problems"]:
            w(f"  PROBLEM: {p}\n")
    else:
        w("  OK: the receive pipeline decoded the fake STM32 as expected\n")


def _do_demo(args: argparse.Namespace) -> int:
    if getattr(args, "explore", False):
        from carslam.explore.demo import main as explore_main

        return explore_main(args)
    if not args.decode_only:
        return _do_end_to_end(args)
    if args.duration is None:
        args.duration = 10.0
    if not args.duration > 0:
        raise ConfigError(f"--duration must be positive, got {args.duration}")
    spec = parse_faults(args.faults)
    faults = FaultInjector(spec, seed=args.seed) if spec else None
    meta_args = argparse.Namespace(source="circle", seed=args.seed, n_bins=360)
    summary = run_demo(
        args.duration,
        faults=faults,
        seed=args.seed,
        record=args.record,
        meta=recording_meta(meta_args, spec),
        out=None if args.quiet else sys.stdout,
    )
    print_summary(summary, sys.stdout)
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 1 if summary["problems"] else 0


# ---------------------------------------------------------------------------------------------
# stage two: the end-to-end demo (simulator + fake STM32 + daemon + viewer)

#: where the end-to-end demo writes by default
DEFAULT_OUT = Path("out/demo")
#: the pilot's command period (the viewer sends at >= 20 Hz too)
PILOT_PERIOD_S = 0.05
#: accuracy the end-to-end demo must reach against the simulator's truth (ATE RMSE, m)
MAX_ATE_RMSE_M = 0.3


def _display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _viewer_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("carslam.commands.viewer") is not None


class _Simulator:
    """The simulated car behind the fake STM32, in real time, recorded (both directions)."""

    def __init__(
        self,
        channel: str,
        world_name: str,
        seed: int,
        faults: FaultInjector | None,
        record: Path,
    ) -> None:
        from carslam.sim.model import resolve_model
        from carslam.sim.runner import recording_meta as sim_meta
        from carslam.sim.source import SimSource
        from carslam.sim.world import load_world
        from firmware_protocol.recording import RecordingWriter

        self.world = load_world(world_name)
        self.model = resolve_model(profile="noisy")
        self.source = SimSource(self.world, self.model, None, seed)
        self.emulator = Stm32Emulator(self.source, faults=faults)
        self.source.lidar.period_s = self.emulator.period_s
        meta = sim_meta(self.source, "teleop", self.emulator.n_bins, self.emulator.period_10us)
        meta["clock"] = "wall clock (time.time()) of the bus"
        self.writer = RecordingWriter(record, world=self.world.to_json_dict(), meta=meta)
        writer = self.writer
        emulator = self.emulator
        self.source.truth_listener = lambda t, x, y, yaw: writer.write_truth(
            emulator.t0 + t, x, y, yaw
        )
        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self.stop = threading.Event()
        self.summary: BusRunSummary | None = None
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, name="demo-sim", daemon=True)

    def _run(self) -> None:
        try:
            self.summary = run_on_bus(
                self.bus, self.emulator, self.stop, on_sent=self.writer, on_received=self.writer
            )
        except BaseException as exc:  # reported by the main thread
            self.errors.append(exc)

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.shutdown()
        self.writer.meta.update(
            duration_s=round(self.emulator.t_s, 3),
            collisions=[c.__dict__ for c in self.source.collisions],
            emulator=self.emulator.stats(),
        )
        self.writer.stop()


class _Pilot:
    """A teleop client following a built-in route (pure pursuit on the simulator's pose).

    It talks to the daemon exactly as the viewer does: commands over ZeroMQ to the ROUTER,
    20 Hz; it stops commanding (enable 0) after ``duration_s`` or at the route's end.
    """

    def __init__(self, pub: str, router: str, drive_name: str, sim: _Simulator, duration_s: float):
        from carslam.sim.drives import load_drive

        self.pub, self.router = pub, router
        self.drive = load_drive(drive_name, sim.model.car)
        self.sim = sim
        self.duration_s = duration_s
        self.stop = threading.Event()
        self.done = threading.Event()
        self.commands = 0
        self.rearms = 0
        self._rearmed_at = -1
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, name="demo-pilot", daemon=True)

    def _run(self) -> None:
        from carslam.transport.client import StreamClient

        try:
            with StreamClient(self.pub, self.router) as client:
                t0 = self.sim.source.t_s
                next_s = time.monotonic()
                while not self.stop.is_set():
                    t = self.sim.source.t_s - t0
                    if t >= self.duration_s or self.drive.finished(t):
                        break
                    cmd = self.drive.command(t, self.sim.source.pose())
                    enable = bool(cmd.enable) and not self._rearm_asked(client)
                    client.send_command(
                        throttle_pct=int(cmd.throttle_pct) if enable else 0,
                        steering_pct=int(cmd.steering_pct) if enable else 0,
                        enable=enable,
                    )
                    self.commands += 1
                    next_s += PILOT_PERIOD_S
                    while (wait := next_s - time.monotonic()) > 0:
                        client.poll(wait)
                for _ in range(5):  # stand: enable 0 (the deadman would do it in 250 ms)
                    client.send_command(enable=False)
                    client.poll(0.02)
        except BaseException as exc:
            self.errors.append(exc)
        finally:
            self.done.set()

    def _rearm_asked(self, client: Any) -> bool:
        """The daemon wants enable 0 then 1 (after an STM32 restart or its deadman)."""
        diag = client.diag
        if diag is None or diag.seq == self._rearmed_at:
            return False
        teleop = diag.data.get("teleop", {})
        if teleop.get("rearm_required"):
            self._rearmed_at = diag.seq
            self.rearms += 1
            return True
        return False

    def start(self) -> None:
        self.thread.start()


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
    pub, router = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}"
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
    host_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    daemon = Daemon(cfg, bus=host_bus, serve=True, state_dir=out, notify=lambda **_k: False)
    task = asyncio.create_task(daemon.run(), name="daemon")
    sim: _Simulator | None = None
    pilot: _Pilot | None = None
    viewer_proc: subprocess.Popen[bytes] | None = None
    t_start = time.monotonic()
    try:
        ready = asyncio.create_task(daemon.ready.wait())
        await asyncio.wait({ready, task}, return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            await task
            raise CarslamError("the daemon stopped before it was ready")
        sim = _Simulator(channel, world, seed, faults, record)
        sim.start()
        viewer_proc = _start_viewer(pub, out, duration_s + 3.0, viewer)
        pilot = _Pilot(pub, router, drive, sim, duration_s)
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
                x, y, _ = sim.source.pose()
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


def print_end_to_end(summary: dict[str, Any], out: TextIO) -> None:
    w = out.write
    a = summary["accuracy"]
    rx = summary["receive_stats"]
    d = summary["daemon"]
    w(
        f"demo: drove {summary['driven_s']:.1f} s in the '{summary['world']}' world "
        f"({summary['teleop_commands']} teleop commands over ZeroMQ, "
        f"{summary['collisions']} collisions)\n"
    )
    w(
        f"  CAN: {rx['frames']} frames, scans {rx['scans_complete']} complete / "
        f"{rx['scans_partial']} partial / {rx['scans_dropped']} dropped, lost {rx['lost_frames']},"
        f" CRC errors {rx['crc_errors']}\n"
    )
    w(
        f"  SLAM: {d['slam']['scans']} scans, {d['slam']['processed']} processed, "
        f"{d['slam']['particles']} particles, {d['daemon']['scans_dropped_queue']} dropped from "
        f"the queue\n"
    )
    if "ate_rmse_m" in a:
        w(
            f"  accuracy vs the simulator's truth: ATE RMSE {a['ate_rmse_m']:.3f} m, mean "
            f"position error {a['avg_position_error_m']:.3f} m, final "
            f"{a['final_position_error_m']:.3f} m, mean yaw error "
            f"{a['avg_yaw_error_deg']:.2f} deg\n"
        )
    out_dir = summary["out"]
    w(f"  map: {out_dir}/map.png (ROS: {out_dir}/map.pgm + map.yaml)\n")
    w(f"  trajectory: {out_dir}/trajectory.csv; recording: {summary['recording']}\n")
    w(f"  replay it: carslam replay {summary['recording']} --out {out_dir}/replay\n")
    if summary["problems"]:
        for p in summary["problems"]:
            w(f"  PROBLEM: {p}\n")
    else:
        w(
            "  OK: the receive pipeline decoded the fake STM32 as expected; the map and the "
            "trajectory match the truth\n"
        )


def _do_end_to_end(args: argparse.Namespace) -> int:
    duration = 40.0 if args.duration is None else float(args.duration)
    if not duration > 0:
        raise ConfigError(f"--duration must be positive, got {duration}")
    spec = parse_faults(args.faults)
    faults = FaultInjector(spec, seed=args.seed) if spec else None
    summary = run_end_to_end(
        args.out,
        world=args.world,
        drive=args.drive,
        duration_s=duration,
        seed=args.seed,
        faults=faults,
        viewer=args.viewer,
        record=args.record,
        log=None if args.quiet else sys.stdout,
    )
    print_end_to_end(summary, sys.stdout)
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(summary, indent=2, default=str) + "\n", encoding="utf-8")
    return 0 if not summary["problems"] else 1
