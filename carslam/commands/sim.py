"""``carslam sim``: the simulated car, offline to a recorded drive or live as the fake STM32.

::

    carslam sim --world office --offline --record out/      # recorded drive, fast
    carslam sim --world large --profile ideal --offline --record out/ --plot out/map.png
    carslam sim --world small --bus socketcan:vcan0          # real time; the sim drives
    carslam sim --world small --bus socketcan:vcan0 --drive live   # obey DRIVE_CMD from the bus

``--drive`` defaults to a built-in world's tour (a custom world needs one; ``live``: send
nothing, the car obeys the bus's DRIVE_CMD -- the daemon's teleop or the viewer's keyboard).
``--model`` loads a model file, ``--profile`` picks ideal/noisy, ``--effect NAME:k=v,...``
(repeatable) adds effect terms (docs/simulator.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from carslam.errors import SimulationError
from carslam.sim.drives import builtin_drives, load_drive
from carslam.sim.effects import EFFECTS
from carslam.sim.model import PROFILES, CarModel, resolve_model
from carslam.sim.world import World, builtin_worlds, load_world

log = logging.getLogger(__name__)

DESCRIPTION = """\
Simulate the reference car (docs/simulator.md): offline to a recorded drive as fast as it can,
or in real time as the fake STM32's sensor source on a CAN bus.

examples:
  carslam sim --world office --offline --record out/office
  carslam sim --world large --profile ideal --offline --record out/l --plot out/l.png
  carslam sim --world small --offline --record out/s --effect gyro_bias:bias_dps=0.4
  carslam sim --world small --bus socketcan:vcan0               (the sim drives its tour)
  carslam sim --world small --bus socketcan:vcan0 --drive live  (obey DRIVE_CMD on the bus)
"""


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sim",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--world",
        required=True,
        metavar="NAME|FILE",
        help=f"built-in ({', '.join(builtin_worlds())}) or world.json",
    )
    p.add_argument(
        "--drive",
        metavar="NAME|FILE|live",
        help=f"built-in ({', '.join(builtin_drives())}), a CSV (t,throttle,steering or "
        "x,y[,speed]), a recording (folder or can.log: its DRIVE_CMDs are replayed), or "
        "'live' (obey DRIVE_CMD from the bus); default: the world's tour",
    )
    p.add_argument("--profile", choices=PROFILES, help="ideal | noisy (default noisy)")
    p.add_argument(
        "--model",
        type=Path,
        metavar="MODEL.toml",
        help="car model file (TOML): profile, car, effects",
    )
    p.add_argument(
        "--effect",
        action="append",
        default=[],
        metavar="NAME:k=v,...",
        help=f"add an effect term (repeatable): {', '.join(EFFECTS)}",
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="noise seed (default 0)")
    p.add_argument(
        "--duration", type=float, metavar="S", help="seconds to simulate (default: the drive's)"
    )
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument(
        "--bus",
        metavar="virtual[:CH]|socketcan:CH",
        help="real time on a bus: virtual[:CHANNEL] or socketcan:CHANNEL (e.g. vcan0)",
    )
    mode.add_argument("--offline", action="store_true", help="simulated time, as fast as it can")
    p.add_argument(
        "--record", type=Path, metavar="DIR", help="write the recorded drive to this folder"
    )
    p.add_argument(
        "--plot", type=Path, metavar="FILE.png", help="write the map plot (PNG) here at the end"
    )
    p.add_argument(
        "--faults", metavar="SPEC", help="fault-injection SPEC between the STM32 and the bus"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_do_sim)


def _do_sim(args: argparse.Namespace) -> int:
    world = load_world(args.world)
    model = resolve_model(profile=args.profile, model_path=args.model, effect_specs=args.effect)
    drive_name = args.drive or _default_drive(args.world)
    if (
        drive_name != "live"
        and drive_name not in builtin_drives()
        and not Path(drive_name).exists()  # a drive CSV, a can.log or a recording folder
    ):
        raise SimulationError(
            f"no drive {drive_name!r}: give --drive NAME|FILE|DIR|live "
            f"(built-in: {', '.join(builtin_drives())})"
        )
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise SimulationError(
            f"--duration must be a positive number of seconds, got {args.duration}"
        )
    if args.plot is not None:
        from carslam.sim.plot import require_matplotlib

        require_matplotlib()  # fail before the run, not after it
    if args.offline:
        if drive_name == "live":
            raise SimulationError("--drive live needs a bus (--bus); offline there is no host")
        if args.record is None and args.plot is None:
            raise SimulationError(
                "--offline writes the recorded drive to --record DIR: give --record DIR "
                "(and/or --plot FILE.png); without either the run would produce nothing"
            )
        return _offline(args, world, model, drive_name)
    return _online(args, world, model, drive_name)


def _default_drive(world_arg: str) -> str:
    """The built-in world's tour; a custom world (any file, even office.json) has none."""
    if world_arg in builtin_worlds() and world_arg in builtin_drives():
        return world_arg
    raise SimulationError(
        f"--world {world_arg}: custom worlds have no built-in tour, give --drive "
        f"(a route or command script CSV, a recording, {', '.join(builtin_drives())} or live)"
    )


def _offline(args: argparse.Namespace, world: World, model: CarModel, drive_name: str) -> int:
    from carslam.sim.runner import run_offline

    drive = load_drive(drive_name, model.car)
    result = run_offline(
        world,
        model,
        drive,
        seed=args.seed,
        duration_s=args.duration,
        out_dir=args.record,
        faults=args.faults,
        progress=False if args.no_progress else None,
    )
    summary = result.summary()
    summary.update(world=world.name, drive=drive.name, profile=model.profile)
    summary["effects"] = [e.spec() for e in model.effects]
    if args.plot is not None:
        from carslam.sim.plot import plot_run

        plot_run(
            args.plot,
            world,
            result.truth[:, 1:3],
            result.source.pose(),
            result.source.last_scan(),
            model.car.lidar_mount,
            title=f"{world.name}: {drive.name}, {model.profile}, seed {args.seed}",
        )
        summary["plot"] = str(args.plot)
    print(json.dumps(summary, indent=1))
    for c in result.collisions:
        print(
            f"carslam sim: collision at t = {c['t_s']:.2f} s, "
            f"pose ({c['x_m']:.2f}, {c['y_m']:.2f}, {c['yaw_rad']:.2f})",
            file=sys.stderr,
        )
    return 0


def open_bus(spec: str) -> Any:
    """``virtual[:CHANNEL]`` or ``socketcan:CHANNEL`` -> a python-can bus (no config files)."""
    from firmware_protocol.bus import CanBusError
    from firmware_protocol.bus import open_bus as open_can_bus

    interface, _, channel = spec.partition(":")
    if interface not in ("virtual", "socketcan"):
        raise SimulationError(f"--bus {spec!r}: expected virtual[:CHANNEL] or socketcan:CHANNEL")
    if interface == "socketcan" and not channel:
        raise SimulationError("--bus socketcan needs a channel, e.g. socketcan:vcan0")
    try:
        return open_can_bus(interface, channel or "carslam")
    except CanBusError as exc:
        raise SimulationError(f"--bus {spec}: {exc}") from None


def _online(args: argparse.Namespace, world: World, model: CarModel, drive_name: str) -> int:
    from carslam.sim.online import run_online

    drive = None if drive_name == "live" else load_drive(drive_name, model.car)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        t0 = time.monotonic()
        summary = run_online(
            world,
            model,
            drive,
            bus_factory=lambda: open_bus(args.bus),
            stop=stop,
            seed=args.seed,
            duration_s=args.duration,
            record_dir=args.record,
            faults=args.faults,
            plot_path=args.plot,
        )
        summary["wall_s"] = round(time.monotonic() - t0, 3)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    print(json.dumps(summary, indent=1))
    return 0
