"""``carslam calibrate DATASET [DATASET ...] [--model M] [--world W] --out OUT [--seed S]``.

The model-discrepancy workflow (docs/calibrate.md, :mod:`carslam.calibrate.workflow`): finds
where the model and the recorded drives disagree, names the missing catalogue effects, writes
``OUT/report.json``, ``OUT/report.md``, ``OUT/model.toml`` (loadable by ``carslam sim
--model``) and PNG plots (with ``carslam[plot]``).  This module parses and prints only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DESCRIPTION = """\
Compare recorded drives with the car model, name the catalogue effects the model is missing,
add them and show the gap shrink (docs/calibrate.md). truth.csv is never read.

examples:
  carslam calibrate out/drive1 out/drive2 --out cal/
  carslam calibrate out/drive --model fitted.toml --world room.json --out cal/
"""


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "calibrate",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "datasets",
        nargs="+",
        metavar="DATASET",
        type=Path,
        help="recorded drive folders (can.log, usually world.json, maybe meta.json)",
    )
    p.add_argument(
        "--model",
        metavar="MODEL.toml",
        type=Path,
        help="the model to start from (default: the reference car, noisy profile)",
    )
    p.add_argument(
        "--world",
        metavar="WORLD.json",
        help="the room's walls, for folders without world.json (else: SLAM)",
    )
    p.add_argument("--out", metavar="OUT", type=Path, required=True, help="output folder")
    p.add_argument("--seed", metavar="S", type=int, default=0, help="seed of the SLAM fallback")
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    p.set_defaults(func=_do_calibrate)  # fmt: skip


def _do_calibrate(args: argparse.Namespace) -> int:
    from carslam.calibrate.workflow import calibrate, write_outputs
    from carslam.sim.model import CarModel, load_model
    from carslam.sim.world import load_world

    if args.seed < 0:
        print("carslam calibrate: --seed must be >= 0", file=sys.stderr)
        return 2
    model = load_model(args.model) if args.model is not None else CarModel.from_profile("noisy")
    world = load_world(args.world) if args.world is not None else None
    res = calibrate(
        args.datasets,
        model=model,
        world=world,
        seed=args.seed,
        progress=False if args.no_progress else None,
    )
    files = write_outputs(res, args.out)
    r = res.report
    print(f"verdict: {r['verdict']}   gap {r['gap_before']:.3g} -> {r['gap_after']:.3g}")
    for e in r["effects"]:
        params = ", ".join(f"{k}={v:.4g}" for k, v in e["parameters"].items())
        print(f"  effect {e['name']}: {params or 'on'}  (gap {e['gap_before']:.3g} -> "
              f"{e['gap_after']:.3g})")  # fmt: skip
    for u in r["unexplained"]:
        print(f"  unexplained {u['signal']}: {u['condition']}; {u['size']}")
    print(json.dumps({k: str(v) for k, v in files.items()}))
    return 0
