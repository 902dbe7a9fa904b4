"""``carslam replay DIR [--speed X | --fast] [--serve tcp://127.0.0.1:PORT] --out OUT``.

The replay itself (the daemon on a private virtual bus, the files written) is
:func:`carslam.replay.replay_drive`; this module parses the arguments and prints the summary.
"""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path
from typing import Any

from carslam.config import load_config
from carslam.replay import replay_config, replay_drive, router_for

__all__ = ["add_subparser", "replay_config", "replay_drive", "router_for"]


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "replay",
        description=(
            "Replay a recorded drive folder (can.log [+ world.json, truth.csv, meta.json])"
            " through the daemon on a virtual bus and write trajectory.csv, online.csv,"
            " map.pgm, map.yaml, map.png and stats.json (with the CAN receive counters)."
        ),
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="recorded drive folder")
    p.add_argument("--out", required=True, type=Path, metavar="OUT", help="output folder")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, metavar="X", help="play X times real time")
    pace.add_argument(
        "--fast", action="store_true", help="as fast as the daemon takes it (default)"
    )
    p.add_argument(
        "--serve",
        metavar="tcp://127.0.0.1:PORT",
        help="serve the live ZeroMQ streams while playing (PUB there, ROUTER on PORT+1)",
    )
    p.add_argument("--config", type=Path, metavar="FILE", help="carslam TOML")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_do_replay)


def _do_replay(args: argparse.Namespace) -> int:
    config = load_config(args.config) if args.config is not None else None
    speed = None if args.fast or args.speed is None else float(args.speed)
    doc = asyncio.run(
        replay_drive(
            args.dir,
            args.out,
            config,
            speed=speed,
            serve=args.serve,
            progress=False if args.no_progress else None,
        )
    )
    c = doc["can"]
    print(
        f"replayed {doc['input_stats']['frames']} frames: {doc['scans']} scans to SLAM"
        f" ({doc['processed_scans']} processed), scans complete/partial/dropped"
        f" {c['scans_complete']}/{c['scans_partial']}/{c['scans_dropped']},"
        f" lost frames {c['lost_frames']}, CRC errors {c['crc_errors']}"
    )
    if "truth" in doc and "ate_rmse_m" in doc["truth"]:
        t = doc["truth"]
        print(
            f"  accuracy vs truth: ATE RMSE {t['ate_rmse_m']:.3f} m, mean position error"
            f" {t['avg_position_error_m']:.3f} m"
        )
    print(f"  wrote {args.out}/trajectory.csv online.csv map.pgm map.yaml map.png stats.json")
    return 0
