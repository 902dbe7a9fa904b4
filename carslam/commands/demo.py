"""``carslam demo`` (``make demo``): the whole system on one machine, no hardware.

::

    carslam demo [--duration 40] [--world office] [--drive office] [--out demo-out]
                 [--viewer auto|on|headless|off] [--faults SPEC] [--seed N] [--report FILE]
    carslam demo --decode-only [--duration 10] [--faults SPEC] [--record DIR]
    carslam demo --explore [--live] [--world NAME|FILE.json] [--duration S] [--out DIR]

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
import json
import sys
from pathlib import Path
from typing import Any, TextIO

from carslam.errors import ConfigError
from carslam.io.meta import emulator_meta
from carslam.sim.demo import (
    DEFAULT_OUT,
    run_demo,
    run_end_to_end,
)
from carslam.sim.runner import fault_injector
from firmware_protocol.stm32 import PERIOD_10US_5_5HZ

__all__ = ["add_subparser", "print_end_to_end", "print_summary", "run_demo", "run_end_to_end"]


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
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
    p.add_argument(
        "--live",
        action="store_true",
        help="with --explore: in real time, the daemon's own explorer started over its ROUTER",
    )
    p.set_defaults(func=_do_demo)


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
    if getattr(args, "live", False) and not getattr(args, "explore", False):
        raise ConfigError("--live goes with --explore (carslam demo --explore --live)")
    if getattr(args, "explore", False):
        from carslam.explore.demo import main as explore_main

        return explore_main(args)
    if not args.decode_only:
        return _do_end_to_end(args)
    if args.duration is None:
        args.duration = 10.0
    if not args.duration > 0:
        raise ConfigError(f"--duration must be positive, got {args.duration}")
    faults = fault_injector(args.faults, args.seed)
    meta = emulator_meta(
        "demo", "circle", seed=args.seed, n_bins=360, period_10us=PERIOD_10US_5_5HZ,
        faults=args.faults or None,
    )  # fmt: skip
    summary = run_demo(
        args.duration,
        faults=faults,
        seed=args.seed,
        record=args.record,
        meta=meta,
        out=None if args.quiet else sys.stdout,
    )
    print_summary(summary, sys.stdout)
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 1 if summary["problems"] else 0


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
    faults = fault_injector(args.faults, args.seed)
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
