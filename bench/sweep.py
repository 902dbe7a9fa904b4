"""``python -m bench sweep``: ``carslam map`` + ``carslam eval`` over logs x seeds x settings.

The jobs run on Dask (``dask.distributed``).

Every combination of ``--logs``, ``--seeds`` and the ``--set KEY=V1,V2,...`` grids (``[slam]``
keys; several ``--set`` make a cartesian product) is one job: ``carslam map LOG --config
job.toml --seed S`` into its own folder under ``--work``, then ``carslam eval`` with the log's
relations when it has them (``NAME/NAME.relations`` beside the log).  The jobs run on
``dask.distributed``: a ``LocalCluster`` of ``--workers`` single-threaded processes by default,
or the cluster of ``--scheduler tcp://HOST:8786`` (its workers must see the same repository,
data sets and ``--work`` folder at the same paths).  Each job is a child process, so
``peak_rss_mb`` and the CPU figures are its own.

Resumable: a finished job leaves ``job.json`` (its row) in its folder and is not run again;
a failed job leaves no ``job.json`` and runs again next time.  The sweep's table (one row per
job: log, seed, settings, relation errors, CPU per processed scan, peak RSS, consistency,
loop closures) goes to ``<name>.csv`` and ``<name>.json`` in ``--results`` (default
``bench/results/``), with ``<name>.png``: the mean translational error over the seeds against
each swept setting, one line per log (min-max bars).

    python -m bench sweep --logs intel,aces --seeds 0,1,2,3,4 --set loop_search_margin=4,6,10
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench._report import RESULTS, table, write_json

REPO = Path(__file__).resolve().parents[1]

#: the columns of the table, after the settings
METRICS = (
    "trans_error_m_mean",
    "rot_error_deg_mean",
    "trans_error_m_max",
    "relations_used",
    "cpu_ms_per_processed_scan",
    "peak_rss_mb",
    "scans",
    "particles",
    "loop_closures",
    "consistent",
    "inconsistent_fraction",
    "revisits",
    "wall_s",
)


def parse_value(text: str) -> Any:
    """A TOML-ish scalar from the command line: int, float, true/false, else the string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text.strip()


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[Any]]]:
    """``["particles=10,30", "srr=0.1"]`` -> ``[("particles", [10, 30]), ("srr", [0.1])]``."""
    grid: list[tuple[str, list[Any]]] = []
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise SystemExit(f"--set {item!r}: expected KEY=V1,V2,...")
        grid.append((key.strip(), [parse_value(v) for v in values.split(",") if v.strip()]))
    return grid


def resolve_log(spec: str) -> tuple[str, Path, Path | None]:
    """``(name, log, relations or None)`` of a data-set name (``intel``) or a ``.clf`` path."""
    p = Path(spec)
    if not p.exists():
        from carslam.datasets import datasets_dir

        p = datasets_dir() / spec / f"{spec}.clf"
        if not p.is_file():
            raise SystemExit(f"--logs: {spec!r} is neither a file nor a data set ({p})")
    rel = p.with_suffix(".relations")
    return p.stem, p.resolve(), rel.resolve() if rel.is_file() else None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return json.dumps(str(v))


def job_key(settings: dict[str, Any]) -> str:
    """A folder name for one combination of settings (``defaults`` when none)."""
    if not settings:
        return "defaults"
    parts = [f"{k}={v}" for k, v in sorted(settings.items())]
    return "_".join(parts).replace("/", "-").replace(" ", "")


def make_jobs(
    logs: Sequence[str],
    seeds: Sequence[int],
    grid: Sequence[tuple[str, list[Any]]],
    work: Path,
    max_scans: int | None,
) -> list[dict[str, Any]]:
    """Every job of the sweep (JSON-ready dicts: what a worker needs)."""
    jobs = []
    keys = [k for k, _ in grid]
    combos = list(itertools.product(*(vals for _, vals in grid))) if grid else [()]
    for spec in logs:
        name, log, rel = resolve_log(spec)
        for combo in combos:
            settings = dict(zip(keys, combo))
            for seed in seeds:
                out = work / name / job_key(settings) / f"seed{seed}"
                jobs.append(
                    {
                        "log_name": name,
                        "log": str(log),
                        "relations": str(rel) if rel else None,
                        "settings": settings,
                        "seed": int(seed),
                        "max_scans": max_scans,
                        "out": str(out),
                    }
                )
    return jobs


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH", "")]))
    return env


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """One job (on a Dask worker): map, evaluate, write ``job.json``; returns the table row.

    A failure is returned as a row with ``error`` (and no ``job.json``, so a resumed sweep runs
    it again).
    """
    out = Path(job["out"])
    out.mkdir(parents=True, exist_ok=True)
    cfg = out / "job.toml"
    lines = ["[slam]"] + [f"{k} = {_toml_value(v)}" for k, v in job["settings"].items()]
    cfg.write_text("\n".join(lines) + "\n", encoding="utf-8")
    row: dict[str, Any] = {"log": job["log_name"], "seed": job["seed"], **job["settings"]}
    cmd = [sys.executable, "-m", "carslam.cli", "map", job["log"], "--out", str(out)]
    cmd += ["--config", str(cfg), "--seed", str(job["seed"]), "--no-progress"]
    if job.get("max_scans"):
        cmd += ["--max-scans", str(job["max_scans"])]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=REPO, check=False)
    if proc.returncode != 0:
        return {**row, "error": _tail(proc)}
    if job.get("relations"):
        ev = [sys.executable, "-m", "carslam.cli", "eval", str(out)]
        ev += ["--relations", job["relations"]]
        proc = subprocess.run(ev, capture_output=True, text=True, env=_env(), cwd=REPO, check=False)
        if proc.returncode != 0:
            return {**row, "error": _tail(proc)}
    row["wall_s"] = time.perf_counter() - t0
    row.update(collect(out))
    (out / "job.json").write_text(json.dumps({"job": job, "row": row}, indent=2) + "\n")
    return row


def _tail(proc: subprocess.CompletedProcess[str]) -> str:
    lines = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
    return " | ".join(lines) or f"exit {proc.returncode}"


def collect(out: Path) -> dict[str, Any]:
    """The metrics of a finished job folder (stats.json and, if there, eval.json)."""
    stats = json.loads((out / "stats.json").read_text(encoding="utf-8"))
    cons = stats.get("consistency") or {}
    fs = stats.get("filter_stats") or {}
    row: dict[str, Any] = {
        "scans": stats.get("scans"),
        "particles": stats.get("particles"),
        "cpu_ms_per_processed_scan": stats.get("cpu_ms_per_processed_scan"),
        "peak_rss_mb": stats.get("peak_rss_mb"),
        "loop_closures": fs.get("loop_closures"),
        "consistent": cons.get("consistent"),
        "inconsistent_fraction": cons.get("inconsistent_fraction"),
        "revisits": cons.get("revisits"),
    }
    ev = out / "eval.json"
    if ev.is_file():
        e = json.loads(ev.read_text(encoding="utf-8"))
        for k in ("trans_error_m_mean", "rot_error_deg_mean", "trans_error_m_max"):
            row[k] = e.get(k)
        row["relations_used"] = e.get("relations_used")
    return row


def finished_row(job: dict[str, Any]) -> dict[str, Any] | None:
    """The row of a job that already ran (its ``job.json``), else None."""
    path = Path(job["out"]) / "job.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if doc.get("job") != job:
        return None  # same folder, different job (e.g. another --max-scans): run it again
    row: dict[str, Any] = doc["row"]
    return row


def run_sweep(
    jobs: list[dict[str, Any]], *, scheduler: str | None, workers: int
) -> tuple[list[dict[str, Any]], int]:
    """Run the unfinished jobs on Dask; ``(rows in job order, jobs that ran now)``."""
    from dask.distributed import Client, LocalCluster, as_completed

    rows: list[dict[str, Any] | None] = [finished_row(j) for j in jobs]
    todo = [i for i, r in enumerate(rows) if r is None]
    if todo:
        cluster = None
        if scheduler:
            client = Client(scheduler)
        else:
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        try:
            futures = {
                client.submit(run_job, jobs[i], pure=False, key=f"job-{i}-{time.time_ns()}"): i
                for i in todo
            }
            for fut in as_completed(futures):
                i = futures[fut]
                rows[i] = fut.result()
                print(f"  done {_label(jobs[i])}", flush=True)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return [r for r in rows if r is not None], len(todo)


def _label(job: dict[str, Any]) -> str:
    return f"{job['log_name']} {job_key(job['settings'])} seed {job['seed']}"


def write_outputs(
    rows: list[dict[str, Any]], keys: list[str], name: str, results: Path, meta: dict[str, Any]
) -> dict[str, Path]:
    """``<name>.csv``, ``<name>.json`` and ``<name>.png`` (if matplotlib is there)."""
    results.mkdir(parents=True, exist_ok=True)
    columns = ["log", "seed", *keys, *METRICS, "error"]
    csv_path = results / f"{name}.csv"
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in columns})
    json_path = write_json(name, {**meta, "rows": rows}, results)
    paths = {"csv": csv_path, "json": json_path}
    png = plot(rows, keys, results / f"{name}.png")
    if png is not None:
        paths["png"] = png
    return paths


def plot(rows: list[dict[str, Any]], keys: list[str], path: Path) -> Path | None:
    """Mean translational error over the seeds against each swept setting, per log."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(no matplotlib: no plot; pip install 'carslam[sweep]')", file=sys.stderr)
        return None
    keys = keys or ["seed"]
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 4), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for log in sorted({str(r["log"]) for r in rows}):
            by: dict[Any, list[float]] = {}
            for r in rows:
                err = r.get("trans_error_m_mean")
                if r["log"] == log and isinstance(err, int | float) and math.isfinite(err):
                    by.setdefault(r.get(key), []).append(float(err))
            xs = sorted(by, key=lambda v: (isinstance(v, str), v))
            if not xs:
                continue
            mean = [sum(by[x]) / len(by[x]) for x in xs]
            lo = [m - min(by[x]) for m, x in zip(mean, xs)]
            hi = [max(by[x]) - m for m, x in zip(mean, xs)]
            pos = list(range(len(xs))) if any(isinstance(x, str | bool) for x in xs) else xs
            ax.errorbar(pos, mean, yerr=[lo, hi], marker="o", capsize=3, label=log)
            if pos is not xs:
                ax.set_xticks(pos, [str(x) for x in xs])
        ax.set_xlabel(key)
        ax.set_ylabel("translational error (m), mean over seeds")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench sweep", description=__doc__.split("\n")[0])
    ap.add_argument("--logs", default="intel,aces", help="data-set names or .clf paths, commas")
    ap.add_argument("--seeds", default="0", help="seeds, commas (default 0)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="a [slam] setting and its values (repeat for a cartesian product)",
    )
    ap.add_argument("--max-scans", type=int, help="only the first N scans of each log")
    ap.add_argument(
        "--work", type=Path, default=RESULTS / "sweep-runs", help="job folders (resume)"
    )
    ap.add_argument("--results", type=Path, default=RESULTS, help="where the table goes")
    ap.add_argument("--name", default="sweep", help="file name of the table (default sweep)")
    ap.add_argument("--scheduler", metavar="tcp://HOST:8786", help="an existing Dask scheduler")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    args = ap.parse_args(argv)
    if args.workers < 1:
        raise SystemExit("--workers must be >= 1")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    logs = [s.strip() for s in args.logs.split(",") if s.strip()]
    grid = parse_grid(args.set)
    jobs = make_jobs(logs, seeds, grid, args.work.resolve(), args.max_scans)
    t0 = time.perf_counter()
    rows, ran = run_sweep(jobs, scheduler=args.scheduler, workers=args.workers)
    keys = [k for k, _ in grid]
    print(table(rows, ["log", "seed", *keys, *METRICS[:6], "consistent", "error"]))
    meta = {
        "logs": logs,
        "seeds": seeds,
        "grid": {k: v for k, v in grid},
        "max_scans": args.max_scans,
        "jobs": len(jobs),
        "jobs_run": ran,
        "jobs_resumed": len(jobs) - ran,
        "wall_s": time.perf_counter() - t0,
        "scheduler": args.scheduler or f"LocalCluster({args.workers} workers)",
    }
    paths = write_outputs(rows, keys, args.name, args.results, meta)
    print(f"{len(jobs)} jobs: {ran} run, {len(jobs) - ran} already done; wrote")
    print("  " + " ".join(str(p) for p in paths.values()))
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
