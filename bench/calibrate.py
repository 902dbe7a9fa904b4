"""``python -m bench calibrate``: the model-discrepancy workflow over a battery of hidden effects.

For every catalogue effect registered with the workflow (a random magnitude in the range a
real car shows, tests/calibrate/helpers.py), plus a negative control (the reference car), the
thesis car (encoder_scale 0.43) and a gyro outside the catalogue (w + 0.002 w|w|), it
simulates a ~150 s drive (the small world's tour at 0.7 x its speeds) and runs
:func:`carslam.calibrate.workflow.calibrate` on it, not told which effect is there.  Table:
effect, found (named exactly it, or the right verdict), what was named, the worst parameter
error, gap before/after, wall time of the workflow (target < 60 s for a 150 s drive).

``python -m bench calibrate [--effects a,b,...] [--seeds N] [--world NAME]``
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from bench._report import table, write_json
from carslam.calibrate import fitters
from carslam.calibrate.workflow import calibrate
from carslam.sim.drives import load_drive
from carslam.sim.effects import EFFECTS, make_effect
from carslam.sim.model import CarModel
from carslam.sim.runner import run_offline
from carslam.sim.world import load_world
from tests.calibrate.helpers import draw_effect, nonlinear_gyro

TARGET_WALL_S = 60.0
SPEED_FACTOR = 0.7  #: the tour slowed down to ~150 s


def slow_route(world: str, out: Path) -> Path:
    """The world's tour with every leg's speed x SPEED_FACTOR (a ~150 s drive)."""
    text = resources.files("carslam.sim").joinpath("drives", f"{world}.csv").read_text()
    rows = [r for r in csv.reader(io.StringIO(text)) if r and not r[0].startswith("#")]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["x", "y", "speed"])
    for r in rows[1:]:
        speed = float(r[2]) if len(r) > 2 else 0.5
        w.writerow([r[0], r[1], f"{speed * SPEED_FACTOR:.4f}"])
    out.write_text(buf.getvalue())
    return out


def record(out: Path, world: str, effects: dict[str, dict[str, float]], seed: int,
           route: Path) -> float:  # fmt: skip
    model = CarModel.from_profile("noisy", [make_effect(n, p) for n, p in effects.items()])
    res = run_offline(load_world(world), model, load_drive(route, model.car), seed=seed,
                      out_dir=out, progress=False)  # fmt: skip
    return float(res.duration_s)


def param_error(name: str, got: dict[str, float], want: dict[str, float]) -> float:
    errs = []
    for k, v in want.items():
        zero = 1.0 if (name, k) == ("gyro_scale", "scale") else 0.0
        errs.append(abs(got.get(k, np.nan) - v) / max(abs(v - zero), 1e-12))
    return float(max(errs)) if errs else 0.0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench calibrate")
    ap.add_argument("--effects", help="comma-separated effect names (default: all registered)")
    ap.add_argument("--seeds", type=int, default=1, help="drives per effect")
    ap.add_argument("--world", default="small")
    args = ap.parse_args(argv)
    fitters.load_plugins()
    names = (
        args.effects.split(",") if args.effects else [n for n in EFFECTS if n in fitters.FITTERS]
    )
    cases: list[tuple[str, dict[str, dict[str, float]], str]] = [("none", {}, "negative")]
    cases.append(("encoder_scale", {"encoder_scale": {"scale": 0.43}}, "thesis"))
    rng = np.random.default_rng(2026)
    for name in names:
        for _ in range(args.seeds):
            cases.append((name, {name: draw_effect(name, rng)}, "effect"))
    cases.append(("gyro w+0.002w|w|", {}, "outside"))
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        route = slow_route(args.world, Path(tmp) / "route.csv")
        base: Path | None = None
        for i, (label, effects, kind) in enumerate(cases):
            drive = Path(tmp) / f"d{i}"
            seed = int(rng.integers(10_000))
            if kind == "outside":
                assert base is not None
                nonlinear_gyro(base, drive)
                duration = float(rows[0]["drive_s"])
            else:
                duration = record(drive, args.world, effects, seed, route)
            if kind == "negative":
                base = drive
            t0 = time.perf_counter()
            rep = calibrate([drive], progress=False).report
            wall = time.perf_counter() - t0
            named = [e["name"] for e in rep["effects"]]
            if kind == "effect" or kind == "thesis":
                ((name, want),) = effects.items()
                found = named == [name] and rep["verdict"] == "effects_found"
                got = rep["effects"][0]["parameters"] if named == [name] else {}
                perr = param_error(name, got, want) if got else float("nan")
            elif kind == "negative":
                found = rep["verdict"] == "no_significant_discrepancy"
                perr = float("nan")
            else:
                found = (
                    rep["verdict"] == "unexplained_discrepancy"
                    and not any(n.startswith("gyro") for n in named)
                    and any(u["signal"] == "gyro" for u in rep["unexplained"])
                )
                perr = float("nan")
            gb, ga = rep["gap_before"], rep["gap_after"]
            rows.append(
                {
                    "effect": label if kind != "thesis" else "encoder_scale (thesis 0.43)",
                    "params": ",".join(
                        f"{k}={v:.4g}" for p in effects.values() for k, v in p.items()
                    ),
                    "found": found,
                    "named": ",".join(named) or "-",
                    "verdict": rep["verdict"],
                    "param_err": round(perr, 4) if perr == perr else "-",
                    "gap_before": round(gb, 3),
                    "gap_after": round(ga, 3),
                    "shrink": round(1 - ga / gb, 3) if gb > 0 else "-",
                    "drive_s": round(duration, 1),
                    "wall_s": round(wall, 1),
                }
            )
            print(table(rows[-1:]), flush=True)
    print(table(rows))
    worst = max(float(r["wall_s"]) for r in rows)
    misses = [r["effect"] for r in rows if not r["found"]]
    path = write_json("calibrate", {"target_wall_s": TARGET_WALL_S, "worst_wall_s": worst,
                                    "misses": misses, "runs": rows})  # fmt: skip
    print(f"worst wall {worst:.1f} s (target < {TARGET_WALL_S} s); misses: {misses or 'none'}; "
          f"{path}")  # fmt: skip
    return 0 if not misses and worst < TARGET_WALL_S else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
