"""``carslam demo`` (``make demo``): the fake STM32 decoded live, no hardware, no display.

::

    carslam demo [--duration 10] [--faults SPEC] [--seed N] [--record DIR] [--quiet]

Stage one of the end-to-end demo.  In one process, on an in-process python-can ``virtual``
bus:

- the fake STM32 (:class:`firmware_protocol.stm32.Stm32Emulator` with the built-in
  :class:`~firmware_protocol.source.CircleSource`) runs in real time in a thread
  (:func:`~firmware_protocol.stm32.run_on_bus`), optionally behind a fault injector;
- the host side sends what the daemon will send -- DRIVE_CMD every 20 ms (enable = 0 for the
  first 0.5 s and whenever the STM32 reports BOOT or FAILSAFE, so that it returns to IDLE;
  otherwise the command that drives the circle),
  HOST_HEARTBEAT at 10 Hz and AUX_CMD every 500 ms -- and decodes everything it receives
  with :class:`firmware_protocol.receiver.FrameReceiver`, the pipeline every consumer uses.

Once a second it prints frames/s, the STM32 state, the last odometry in physical units, the
scans reassembled and the receive statistics; at the end a summary, and with ``--faults`` a
check that the receiver counted exactly what the injector reports.  The exit status is 0 when
the pipeline worked (scans reassembled, the car drove, counts consistent), 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import can

from carslam.commands.fake_stm32 import open_recording, parse_faults, recording_meta
from carslam.errors import ConfigError
from firmware_protocol.codec import encode
from firmware_protocol.faults import FaultInjector
from firmware_protocol.frames import (
    AuxCmd,
    DriveCmd,
    HostHeartbeat,
    HostState,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.receiver import FrameEvent, FrameReceiver
from firmware_protocol.scan import ReassembledScan
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import BusRunSummary, Stm32Emulator, run_on_bus

DRIVE_PERIOD_S = 0.020
HEARTBEAT_PERIOD_S = 0.100
AUX_PERIOD_S = 0.500
STAND_S = 0.5  #: enable = 0 this long first: BOOT -> IDLE
#: receiver counters the demo compares with the fault injector's ``expected``
CHECKED = ("crc_errors", "dlc_errors", "duplicates", "unknown_ids", "stm32_resets")


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the fake STM32 on a virtual bus, decoded live (make demo)",
        description=(
            "The fake STM32 on an in-process virtual bus, driven round a circle by a host "
            "side that decodes everything live with FrameReceiver; prints frames/s, "
            "odometry, scans and receive statistics once a second.  No hardware, no display."
        ),
    )
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds (10)")
    p.add_argument("--faults", metavar="SPEC", default=None, help="faults to inject")
    p.add_argument("--seed", type=int, default=0, help="seed of sensor noise and faults")
    p.add_argument("--record", type=Path, default=None, metavar="DIR", help="record the drive")
    p.add_argument("--report", type=Path, default=None, metavar="FILE", help="summary as JSON")
    p.add_argument("--quiet", action="store_true", help="only the summary")
    p.set_defaults(func=_do_demo)


@dataclass
class HostSide:
    """What the demo's host saw."""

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

    def take(self, msg: can.Message) -> None:
        self.frames += 1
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
    counters = {DriveCmd: 0, HostHeartbeat: 0, AuxCmd: 0}
    cpu0 = time.process_time()

    def send(frame: DriveCmd | HostHeartbeat | AuxCmd) -> None:
        msg = encode(frame, timestamp=time.time())
        msg.is_rx = False
        host_bus.send(msg)
        host.sent += 1
        if writer is not None:
            writer(msg)

    th = threading.Thread(target=stm32_thread, name="fake-stm32", daemon=True)
    th.start()
    t_start = time.monotonic()
    next_drive = next_hb = next_aux = 0.0
    next_print, frames_at_print = 1.0, 0
    try:
        while th.is_alive():
            t = time.monotonic() - t_start
            if t >= next_drive:
                # like the daemon: enable = 0 until the STM32 is IDLE (after boot, a reset
                # or a FAILSAFE), then drive
                st = host.last_status
                ready = st is not None and st.state in (Stm32State.IDLE, Stm32State.DRIVING)
                enable = int(t >= STAND_S and ready)
                c = counters[DriveCmd]
                send(DriveCmd(throttle=throttle, steering=steering, enable=enable, counter=c))
                counters[DriveCmd] = (c + 1) % 16
                next_drive += DRIVE_PERIOD_S
            if t >= next_hb:
                elapsed = max(t, 1e-3)
                load = min(0xFFFF, int(1000 * (time.process_time() - cpu0) / elapsed))
                c = counters[HostHeartbeat]
                send(HostHeartbeat(host_state=HostState.RUNNING, cpu_load=load, counter=c))
                counters[HostHeartbeat] = (c + 1) % 16
                next_hb += HEARTBEAT_PERIOD_S
            if t >= next_aux:
                c = counters[AuxCmd]
                send(AuxCmd(headlights=1, counter=c))
                counters[AuxCmd] = (c + 1) % 16
                next_aux += AUX_PERIOD_S
            if t >= next_print:
                if out is not None:
                    out.write(_line(t, host.frames - frames_at_print, host) + "\n")
                    out.flush()
                frames_at_print = host.frames
                next_print += 1.0
            wait = min(next_drive, next_hb, next_aux, next_print) - (time.monotonic() - t_start)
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
