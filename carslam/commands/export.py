"""``carslam export DIR [--map MAPDIR] --mcap OUT.mcap``: a recorded drive as one MCAP file.

DIR is a recorded drive folder (can.log, world.json and truth.csv when present), MAPDIR the
output of ``carslam map`` / ``carslam replay`` on it (trajectory.csv, map.yaml/pgm).  The MCAP
has the live bridge's topics on the drive's own time line, plus ``/can/<FRAME>``, ``/truth``
and the world's walls (docs/foxglove.md).  A damaged log exports what is good and the command
says what it skipped.  Needs the extra ``carslam[foxglove]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from carslam.config import load_config


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "export",
        description=(
            "Export a recorded drive folder (can.log [+ world.json, truth.csv, meta.json]) and,"
            " with --map, the output of carslam map / replay on it, as one MCAP file with the"
            " Foxglove topics /can/<FRAME>, /odom, /tf, /scan, /diagnostics, /map, /path,"
            " /pose, /truth, /world (docs/foxglove.md)."
        ),
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="recorded drive folder")
    p.add_argument(
        "--map", type=Path, metavar="MAPDIR", help="output folder of carslam map / replay on DIR"
    )
    p.add_argument("--mcap", required=True, type=Path, metavar="OUT.mcap", help="file to write")
    p.add_argument("--config", type=Path, metavar="FILE", help="carslam TOML (can, odometry)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_do_export)


def _do_export(args: argparse.Namespace) -> int:
    from carslam.foxglove.export import export_drive

    config = load_config(args.config) if args.config is not None else None
    report = export_drive(args.dir, args.mcap, map_dir=args.map, config=config)
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
        return 0
    span = (report.end_s or 0.0) - (report.start_s or 0.0)
    print(
        f"exported {report.frames_read} frames ({span:.1f} s of driving) to {report.out}"
        f" in {report.wall_s:.2f} s"
    )
    for topic, n in report.topics.items():
        print(f"  {topic:<22} {n:>7} messages")
    skipped = {k: v for k, v in report.skipped.items() if v and k != "reordered"}
    reordered = report.skipped.get("reordered") or {}
    if skipped or reordered:
        print("  skipped: " + ", ".join(f"{k} {v}" for k, v in skipped.items()))
        if reordered:
            print("  stamped at the previous time (out of order): " + json.dumps(reordered))
        for line in report.log_errors_first[:5]:
            print(f"    {line}")
    else:
        print("  nothing skipped")
    return 0
