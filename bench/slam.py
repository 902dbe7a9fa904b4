"""SLAM accuracy and cost: ``carslam map`` + ``carslam eval`` on the real logs and the simulator.

``python -m bench.slam [--only intel,aces,sim-small,...] [--particles N] [--max-scans N]``

Each run is one child process (``python -m bench.slam --worker NAME ...``) so that its peak RSS
is its own: the child maps the input with the product defaults (30 particles unless
``--particles``), evaluates the trajectory and prints one JSON line; the parent measures the
wall time, prints a table and writes ``bench/results/slam.json``.

Runs:

- ``intel``, ``aces``: the full Freiburg logs (via :mod:`carslam.datasets`), scored with the
  Kümmerle relations metric.
- ``sim-small``, ``sim-medium``, ``sim-large``: the simulator's worlds driven with the noisy
  profile, recorded offline (``carslam sim --offline --record``, in its own child process,
  not counted in the mapping run's wall time or RSS) and mapped through the CAN decoding path;
  scored with the average position error against ``truth.csv`` (ATE RMSE alongside).  A run
  whose input cannot be produced is reported as unavailable.

Targets (met / not met in the table): Intel <= 0.025 m and <= 0.8 deg mean relation error and
<= 18 ms CPU per processed scan at 30 particles; ACES <= 0.040 m; sim small / medium / large
<= 0.05 / 0.08 / 0.10 m average position error; every run <= 100 MB peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench._report import table, write_json

REPO = Path(__file__).resolve().parents[1]

RUNS = ("intel", "aces", "sim-small", "sim-medium", "sim-large")
PARTICLES = 30
RSS_LIMIT_MB = 100.0

#: name -> list of (label, metric key, limit); a run meets its targets if all hold
TARGETS: dict[str, list[tuple[str, str, float]]] = {
    "intel": [
        ("trans<=0.025m", "trans_error_m_mean", 0.025),
        ("rot<=0.8deg", "rot_error_deg_mean", 0.8),
        ("cpu<=18ms", "cpu_ms_per_processed_scan", 18.0),
    ],
    "aces": [("trans<=0.040m", "trans_error_m_mean", 0.040)],
    "sim-small": [("pos<=0.05m", "avg_position_error_m", 0.05)],
    "sim-medium": [("pos<=0.08m", "avg_position_error_m", 0.08)],
    "sim-large": [("pos<=0.10m", "avg_position_error_m", 0.10)],
}

COLUMNS = [
    "dataset",
    "particles",
    "scans",
    "processed",
    "trans_err_m",
    "rot_err_deg",
    "pos_err_m/ATE_m",
    "cpu_ms/scan",
    "peak_rss_mb",
    "rss_filter/files/check",
    "wall_s",
    "targets",
    "met",
]


# -- child ----------------------------------------------------------------------------------


def _worker(
    name: str, out: Path, particles: int, seed: int, max_scans: int | None, drive: Path | None
) -> int:
    from carslam.commands.eval import run_eval
    from carslam.config import build, section_class
    from carslam.datasets import dataset_files
    from carslam.errors import CarslamError
    from carslam.io.inputs import open_input
    from carslam.mapping.config import CAR_MOTION_NOISE
    from carslam.mapping.offline import run_map, slam_config_with

    out.mkdir(parents=True, exist_ok=True)
    # the real logs with the defaults (GMapping's motion noise for their wheel odometry); the
    # simulator's drives with the car's configuration (its gyro + Hall odometry)
    car = name.startswith("sim-")
    overrides = CAR_MOTION_NOISE if car else {}
    slam = slam_config_with(build(section_class("slam"), overrides, "slam"), particles=particles)
    relations: Path | None = None
    truth: Path | None = None
    if name in ("intel", "aces"):
        log, relations = dataset_files(name)
        source = open_input(log)
    else:
        if drive is None:
            raise SystemExit(f"{name}: --drive DIR is required")
        truth = drive / "truth.csv"
        source = open_input(drive)
    run = run_map(source, out / "map", slam, seed=seed, max_scans=max_scans, progress=False)
    result: dict[str, Any] = {"name": name, **run.stats}
    result.pop("slam_config", None)
    result.pop("input_stats", None)
    try:
        numbers, _ = run_eval(out / "map", relations=relations, truth=truth)
    except CarslamError as exc:  # e.g. --max-scans leaves no relation inside the stretch
        result["eval_error"] = str(exc)
    else:
        result.update(numbers)
    print(json.dumps(result, default=str))
    return 0


# -- parent ---------------------------------------------------------------------------------


def _pm(mean: Any, std: Any, digits: int) -> str:
    if mean is None:
        return "-"
    return f"{mean:.{digits}f}+-{std:.{digits}f}"


def _row(name: str, r: dict[str, Any]) -> dict[str, Any]:
    checks: list[tuple[str, bool]] = []
    for label, key, limit in TARGETS.get(name, []):
        value = r.get(key)
        checks.append((label, value is not None and float(value) <= limit))
    rss = r.get("peak_rss_mb")
    checks.append((f"rss<={RSS_LIMIT_MB:.0f}MB", rss is not None and float(rss) <= RSS_LIMIT_MB))
    failed = [label for label, ok in checks if not ok]
    pos = r.get("avg_position_error_m")
    ate = r.get("ate_rmse_m")
    cpu = r.get("cpu_ms_per_processed_scan")
    return {
        "dataset": name,
        "particles": r.get("particles", "-"),
        "scans": r.get("scans", "-"),
        "processed": r.get("processed_scans", "-"),
        "trans_err_m": _pm(r.get("trans_error_m_mean"), r.get("trans_error_m_std"), 4),
        "rot_err_deg": _pm(r.get("rot_error_deg_mean"), r.get("rot_error_deg_std"), 3),
        "pos_err_m/ATE_m": "-" if pos is None else f"{pos:.4f}/{ate:.4f}",
        "cpu_ms/scan": "-" if cpu is None else f"{cpu:.2f}",
        "peak_rss_mb": "-" if rss is None else f"{rss:.1f}",
        "rss_filter/files/check": "/".join(
            f"{float(v):.0f}" for v in (r.get("peak_rss_mb_by_phase") or {}).values()
        )
        or "-",
        "wall_s": f"{r.get('wall_s_parent', 0.0):.1f}",
        "targets": ", ".join(label for label, _ in checks),
        "met": "met" if not failed else "NOT met: " + ", ".join(failed),
    }


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH", "")]))
    return env


def _tail(proc: subprocess.CompletedProcess[str]) -> str:
    lines = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
    return " | ".join(lines) or f"exit {proc.returncode}"


def _record_sim(name: str, drive: Path, seed: int) -> str | None:
    """Record the simulator world of ``name`` offline (noisy profile); an error text or None."""
    if (drive / "can.log").is_file():
        return None
    world = name.removeprefix("sim-")
    cmd = [sys.executable, "-m", "carslam.cli", "sim", "--world", world, "--drive", world]
    cmd += ["--profile", "noisy", "--offline", "--record", str(drive), "--seed", str(seed)]
    cmd += ["--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=REPO, check=False)
    return None if proc.returncode == 0 else f"simulator: {_tail(proc)}"


def _run_child(
    name: str, work: Path, particles: int, seed: int, max_scans: int | None
) -> dict[str, Any]:
    drive: Path | None = None
    sim_wall = 0.0
    if name.startswith("sim-"):
        drive = work / name / "drive"
        t0 = time.perf_counter()
        error = _record_sim(name, drive, seed)
        sim_wall = time.perf_counter() - t0
        if error is not None:
            return {"name": name, "error": error}
    cmd = [
        sys.executable,
        "-m",
        "bench.slam",
        "--worker",
        name,
        "--out",
        str(work / name),
        "--particles",
        str(particles),
        "--seed",
        str(seed),
    ]
    if max_scans is not None:
        cmd += ["--max-scans", str(max_scans)]
    if drive is not None:
        cmd += ["--drive", str(drive)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=REPO, check=False)
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"name": name, "error": _tail(proc)}
    result: dict[str, Any] = json.loads(lines[-1])
    result["wall_s_parent"] = wall
    if drive is not None:
        result["sim_record_wall_s"] = sim_wall
    return result


def main(
    argv: list[str] | None = None,
    *,
    runner: Callable[[str, Path, int, int, int | None], dict[str, Any]] | None = None,
) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.slam", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--only", help=f"comma-separated subset of {','.join(RUNS)}")
    parser.add_argument("--particles", type=int, default=PARTICLES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-scans", type=int, help="map only the first N scans (quick look)")
    parser.add_argument("--keep", type=Path, help="keep the run folders here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--drive", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv or [])
    if args.worker:
        return _worker(args.worker, args.out, args.particles, args.seed, args.max_scans, args.drive)
    names = [n.strip() for n in args.only.split(",")] if args.only else list(RUNS)
    unknown = [n for n in names if n not in RUNS]
    if unknown:
        parser.error(f"unknown run(s) {', '.join(unknown)}; choose from {', '.join(RUNS)}")
    run_child = runner or _run_child
    results: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="carslam-bench-") as tmp:
        work = args.keep or Path(tmp)
        for name in names:
            r = run_child(name, work, args.particles, args.seed, args.max_scans)
            results.append(r)
            if "error" in r:
                rows.append({"dataset": name, "met": f"unavailable: {r['error'][:120]}"})
            else:
                rows.append(_row(name, r))
    print(table(rows, COLUMNS))
    path = write_json(
        "slam",
        {
            "particles": args.particles,
            "seed": args.seed,
            "max_scans": args.max_scans,
            "targets": {k: [[lb, key, lim] for lb, key, lim in v] for k, v in TARGETS.items()},
            "rss_limit_mb": RSS_LIMIT_MB,
            "rows": rows,
            "runs": results,
        },
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
