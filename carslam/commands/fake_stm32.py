"""``carslam fake-stm32``: the fake STM32 in real time on a CAN bus.

::

    carslam fake-stm32 --interface socketcan --channel vcan0 \\
        [--faults SPEC] [--source circle|stand] [--room WxH | --world NAME|FILE.json] \\
        [--duration S] [--seed N] [--record DIR]

Runs :class:`firmware_protocol.stm32.Stm32Emulator` with a built-in
:class:`~firmware_protocol.source.CircleSource` (``--source``, ``--room``) or, with ``--world``,
the simulator's car (:class:`carslam.sim.SimSource`) in a world ``carslam demo --world`` takes
(a built-in name such as ``office``, or a world.json) until Ctrl-C / SIGTERM or
``--duration``; it obeys DRIVE_CMD from the bus exactly like the firmware (BOOT until the
first enable=0 command, 200 ms deadman, estop latch).  SIGUSR1 resets the STM32, SIGUSR2 makes
it a watchdog reset.  ``--faults`` takes the SPEC of :mod:`firmware_protocol.faults`
(docs/fake-stm32.md).  At the end it prints what it sent, received and injected; ``--report
FILE`` also writes that as JSON (keys ``emulator``, ``bus``, ``faults``, ``recording``), the
ground truth for reliability tests (``recording``: frames written to can.log and how many
out-of-order timestamps the writer had to adjust; null without ``--record``).
``--record DIR`` writes a recorded drive of everything it sent and received (can.log,
world.json, truth.csv at 100 Hz, meta.json; with ``--world`` also obstacles.csv when the world
has moving obstacles).  With ``--world`` the report and meta.json also hold ``world`` and the
car's ``collisions`` with the world's walls (the simulator's truth).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from carslam.errors import ConfigError
from carslam.io.meta import WALL_CLOCK, emulator_meta, open_recording
from firmware_protocol.bus import open_bus
from firmware_protocol.faults import FaultInjector, FaultSpec, FaultSpecError
from firmware_protocol.source import WALL_CLEARANCE_M, CircleSource, SensorSource
from firmware_protocol.stm32 import PERIOD_10US_5_5HZ, Stm32Emulator, run_on_bus

if TYPE_CHECKING:
    from carslam.sim.source import SimSource
    from firmware_protocol.recording import RecordingWriter

log = logging.getLogger(__name__)

INTERFACES = ("virtual", "socketcan")
CIRCLE_RADIUS_M = 1.0  #: the built-in car's circle round the room's centre
DEFAULT_SOURCE, DEFAULT_ROOM = "circle", "6x4"  #: the built-in car when neither is given


def parse_faults(text: str | None) -> FaultSpec | None:
    if not text:
        return None
    try:
        return FaultSpec.parse(text)
    except FaultSpecError as exc:
        raise ConfigError(f"--faults: {exc}") from None


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "fake-stm32",
        description=(
            "Run the fake STM32 in real time on a CAN bus: ODOMETRY 100 Hz, lidar 5.5 Hz in "
            "segments, STATUS 10 Hz; it obeys DRIVE_CMD like the firmware (BOOT until the "
            "first enable=0 command, 200 ms deadman, estop latch).  SIGUSR1 resets it, "
            "SIGUSR2 is a watchdog reset, Ctrl-C/SIGTERM stops it and prints a summary."
        ),
        epilog=(
            "fault SPEC example: drop=0.05,crc=0.01,dup=0.01,reorder=0.02,dlc=0.01,"
            "unknown=0.01,silence=2.0@10.0,reset@20.0 (see docs/fake-stm32.md)"
        ),
    )
    p.add_argument(
        "--interface", choices=INTERFACES, default="socketcan", help="python-can interface"
    )
    p.add_argument("--channel", default="vcan0", help="CAN channel (default vcan0)")
    p.add_argument("--bitrate", type=int, default=None, help="bit rate, if the interface sets it")
    p.add_argument("--faults", metavar="SPEC", default=None, help="faults to inject")
    p.add_argument(
        "--source",
        choices=("circle", "stand"),
        default=None,
        help="built-in car: obeys DRIVE_CMD in its room (circle, the default) or stands still",
    )
    p.add_argument(
        "--room",
        default=None,
        metavar="WxH",
        help="the built-in car's room, width x height in metres, with its pillar (default 6x4)",
    )
    p.add_argument(
        "--world",
        default=None,
        metavar="NAME|FILE.json",
        help="instead of the built-in car: the simulator's car in this world (a built-in, e.g. "
        "office, or a world.json), obeying DRIVE_CMD; not with --source/--room",
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S s")
    p.add_argument("--seed", type=int, default=0, help="seed of sensor noise and faults")
    p.add_argument("--n-bins", type=int, default=360, help="lidar bins per revolution")
    p.add_argument("--no-noise", action="store_true", help="exact sensor values")
    p.add_argument("--record", type=Path, default=None, metavar="DIR", help="record the drive")
    p.add_argument("--report", type=Path, default=None, metavar="FILE", help="summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no summary on stdout")
    p.set_defaults(func=_do_fake_stm32)


@contextmanager
def _signals(stop: threading.Event, resets: list[bool]) -> Iterator[None]:
    """SIGINT/SIGTERM stop, SIGUSR1/SIGUSR2 request a (watchdog) reset.  Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handlers: dict[int, Callable[[int, Any], None]] = {
        signal.SIGINT: lambda _s, _f: stop.set(),
        signal.SIGTERM: lambda _s, _f: stop.set(),
        signal.SIGUSR1: lambda _s, _f: resets.append(False),
        signal.SIGUSR2: lambda _s, _f: resets.append(True),
    }
    old = {sig: signal.signal(sig, h) for sig, h in handlers.items()}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def parse_room(text: str) -> tuple[float, float]:
    """``--room WxH`` (metres, e.g. ``12x8``) -> (width_m, height_m)."""
    parts = text.lower().split("x")
    try:
        width_m, height_m = (float(v) for v in parts)
    except ValueError:
        raise ConfigError(
            f"--room must be WIDTHxHEIGHT in metres (e.g. 12x8), got {text!r}"
        ) from None
    if not (3.0 <= width_m <= 50.0 and 3.0 <= height_m <= 50.0):
        raise ConfigError(f"--room sides must be 3..50 m, got {text!r}")
    return width_m, height_m


def check_room(source: CircleSource, text: str) -> None:
    """The pillar scales with the room but the circle does not: a circling car whose circle
    comes closer than ``WALL_CLEARANCE_M`` to the pillar is refused (it would collide with it
    within a lap); a standing car needs no clearance."""
    if source.mode != "circle":
        return
    clearance_m = source.pillar_clearance_m()
    if clearance_m < WALL_CLEARANCE_M:
        raise ConfigError(
            f"--room must keep the car's {CIRCLE_RADIUS_M:g} m circle "
            f"{WALL_CLEARANCE_M:g} m from the pillar, got {text!r} "
            f"(it comes within {clearance_m:.2f} m)"
        )


def make_source(
    kind: str, seed: int, noise: bool, room_m: tuple[float, float] = (6.0, 4.0)
) -> CircleSource:
    return CircleSource(mode=kind, seed=seed, noise=noise, room_m=room_m, radius_m=CIRCLE_RADIUS_M)


def recording_meta(
    sensor_source: str, seed: int, n_bins: int, period_10us: int, spec: FaultSpec | None
) -> dict[str, Any]:
    """``meta.json`` of a fake-stm32 recording (:func:`carslam.io.meta.recording_meta`)."""
    return emulator_meta(
        "fake-stm32",
        sensor_source,
        seed=seed,
        n_bins=n_bins,
        period_10us=period_10us,
        faults=str(spec) if spec else None,
    )


@dataclass
class Car:
    """The car behind the fake STM32: its sensor source and what a recording says of it.

    ``sim`` is the simulator's source with ``--world`` (None: the built-in car)."""

    source: SensorSource
    world: dict[str, Any]  #: the recording's world.json
    meta: dict[str, Any]  #: the recording's meta.json (completed at the end)
    period_10us: int
    sim: SimSource | None = None

    def install_truth(self, emulator: Stm32Emulator, writer: RecordingWriter) -> None:
        """The truth at 100 Hz into ``writer``, on the bus's wall clock."""
        if self.sim is not None:
            self.sim.truth_listener = lambda t_s, x, y, yaw: writer.write_truth(
                emulator.t0 + t_s, x, y, yaw
            )
            return
        pose = self.source.pose  # type: ignore[attr-defined]  # (CircleSource)

        def on_odometry(t_s: float) -> None:
            writer.write_truth(emulator.t0 + t_s, *pose())

        emulator.on_odometry = on_odometry

    def outcome(self) -> dict[str, Any]:
        """With ``--world``: ``world`` (name) and the car's ``collisions`` with its walls."""
        if self.sim is None:
            return {}
        return {
            "world": self.sim.world.name,
            "collisions": [dataclasses.asdict(c) for c in self.sim.collisions],
        }


def built_in_car(args: argparse.Namespace, spec: FaultSpec | None) -> Car:
    kind, room = args.source or DEFAULT_SOURCE, args.room or DEFAULT_ROOM
    source = make_source(kind, args.seed, not args.no_noise, parse_room(room))
    check_room(source, room)
    period_10us = PERIOD_10US_5_5HZ
    meta = recording_meta(kind, args.seed, args.n_bins, period_10us, spec)
    return Car(source, source.world(), meta, period_10us)


def world_car(args: argparse.Namespace, spec: FaultSpec | None) -> Car:
    """``--world``: the simulator's car (:class:`carslam.sim.SimSource`, no drive of its own:
    it obeys the bus), profile ``noisy`` (``ideal`` with ``--no-noise``), the model's lidar
    rate.  Imported here: the simulator loads numba, the built-in car does not need it."""
    if args.source is not None or args.room is not None:
        given = " and ".join(f"--{k}" for k in ("source", "room") if getattr(args, k) is not None)
        raise ConfigError(
            f"--world and {given} are mutually exclusive: --world runs the simulator's car in "
            "that world, --source/--room the built-in car in its room; give one"
        )
    from carslam.sim.model import CarModel
    from carslam.sim.runner import sim_meta
    from carslam.sim.source import SimSource
    from carslam.sim.world import load_world

    world = load_world(args.world)
    model = CarModel.from_profile("ideal" if args.no_noise else "noisy")
    sim = SimSource(world, model, None, args.seed)
    period_10us = sim.lidar.period_10us
    meta = sim_meta(sim, "live", args.n_bins, period_10us, command="fake-stm32", clock=WALL_CLOCK)
    if spec:
        meta["faults"] = {"spec": str(spec)}
    return Car(sim, world.to_json_dict(), meta, period_10us, sim=sim)


def _do_fake_stm32(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be positive, got {args.duration}")
    if not 3 <= args.n_bins <= 765:
        raise ConfigError(f"--n-bins must be 3..765, got {args.n_bins}")
    spec = parse_faults(args.faults)
    car = world_car(args, spec) if args.world is not None else built_in_car(args, spec)
    faults = FaultInjector(spec, seed=args.seed) if spec else None
    emulator = Stm32Emulator(
        car.source, faults=faults, n_bins=args.n_bins, period_10us=car.period_10us
    )
    stop = threading.Event()
    resets: list[bool] = []
    writer = open_recording(args.record, car.world, car.meta) if args.record else None
    if writer is not None:
        car.install_truth(emulator, writer)

    def on_tick() -> None:
        while resets:
            emulator.reset(watchdog=resets.pop(0))

    bus = open_bus(args.interface, args.channel, bitrate=args.bitrate)
    try:
        with _signals(stop, resets):
            if not args.quiet:
                print(
                    f"fake-stm32: running on {args.interface}:{args.channel} (pid {os.getpid()}; "
                    "SIGUSR1 reset, SIGUSR2 watchdog reset, Ctrl-C stop)",
                    file=sys.stderr,
                    flush=True,
                )
            summary = run_on_bus(
                bus,
                emulator,
                stop,
                duration_s=args.duration,
                on_sent=writer,
                on_received=writer,
                on_tick=on_tick,
            )
    finally:
        bus.shutdown()
        if writer is not None:
            if car.sim is not None:
                writer.meta["duration_s"] = round(emulator.t_s, 3)
                writer.meta["collisions"] = car.outcome()["collisions"]
                if car.sim.obstacles is not None:
                    (args.record / "obstacles.csv").write_text(car.sim.obstacles.csv_text())
            writer.meta["emulator"] = emulator.stats()
            if faults is not None:
                writer.meta["faults"] = {"spec": str(spec), "report": faults.report()}
            writer.stop()
    report = {
        "interface": args.interface,
        "channel": args.channel,
        "bus": summary.as_dict(),
        "emulator": emulator.stats(),
        "faults": faults.report() if faults else None,
        "recording": writer.log_report() if writer is not None else None,
        **car.outcome(),
    }
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    if not args.quiet:
        print_summary(report, sys.stdout)
    return 0


def print_summary(report: dict[str, Any], out: Any) -> None:
    emu, bus = report["emulator"], report["bus"]
    w = out.write
    w(
        f"fake-stm32 on {report['interface']}:{report['channel']}: {bus['duration_s']:.1f} s, "
        f"state {emu['state']}, {bus['frames_sent']} frames sent "
        f"({bus['send_errors']} refused by the bus), {bus['frames_received']} received\n"
    )
    for name, n in emu["frames_sent"].items():
        w(f"  sent {name:<20} {n}\n")
    for name, n in emu["rx_valid"].items():
        w(f"  received {name:<16} {n}\n")
    for name, n in emu["rx_dropped"].items():
        w(f"  dropped host frames ({name}) {n}\n")
    w(
        f"  deadman trips {emu['deadman_trips']}, estops {emu['estops']}, resets {emu['resets']} "
        f"(watchdog {emu['watchdog_resets']}), clamped commands {emu['commands_clamped']}\n"
    )
    if "world" in report:
        w(f"  world {report['world']}: {len(report['collisions'])} collisions with its walls\n")
    rec = report.get("recording")
    if rec:
        w(
            f"  recorded {rec['frames']} frames on {rec['channel']}, "
            f"{rec['timestamps_adjusted']} out-of-order timestamps adjusted "
            f"(max {rec['timestamps_adjusted_max_s']:.6f} s)\n"
        )
    faults = report.get("faults")
    if faults:
        w(f"  faults {faults['spec']} (seed {faults['seed']}):\n")
        for kind, per in faults["injected"].items():
            detail = ", ".join(f"{k} {v}" for k, v in per.items())
            w(f"    {kind:<8} {sum(per.values()):>6}  ({detail})\n")
        exp = faults["expected"]
        w("    a receiver should count: " + ", ".join(f"{k} {v}" for k, v in exp.items()) + "\n")
