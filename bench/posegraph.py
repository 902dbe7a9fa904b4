"""``python -m bench posegraph RUN_DIR...``: the pose-graph back end on finished ``carslam map``
runs, side by side with the filter's own trajectory.

Each RUN_DIR is the ``--out`` folder of a ``carslam map`` of a CARMEN log (its stats.json
names the log and the seed).  The filter's trajectory (``filter.csv`` if the run had the pose
graph on, else ``trajectory.csv``) and the log's scans go through
:func:`carslam.mapping.posegraph.relax_trajectory`; the relaxed trajectory is written to
``OUT/<log>-<seed>/trajectory.csv`` (``--out``, default ``bench/results/posegraph``), and
both are scored against the log's relations when it has them (``carslam eval``'s metrics).
The filter is not run again: this is how the back end's settings are tuned and measured
across logs and seeds (the same poses ``carslam map`` with ``[slam] pose_graph = true`` would
relax).  Prints a table, writes ``bench/results/posegraph.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from bench._report import RESULTS, table, write_json
from carslam.commands.eval import run_eval
from carslam.io.inputs import open_input
from carslam.io.report import peak_rss_mb
from carslam.io.trajectory import read_trajectory_csv, write_trajectory_csv
from carslam.mapping.config import SlamConfig
from carslam.mapping.posegraph import PoseGraphOptions, relax_trajectory


def _relations_of(log: Path) -> Path | None:
    rel = log.with_suffix(".relations")
    return rel if rel.exists() else None


def run_one(run_dir: Path, out_root: Path, options: PoseGraphOptions) -> dict[str, Any]:
    stats = json.loads((run_dir / "stats.json").read_text(encoding="utf-8"))
    log = Path(stats["input"])
    name = f"{log.stem}-{stats.get('seed', 0)}"
    src = run_dir / "filter.csv"
    if not src.exists():
        src = run_dir / "trajectory.csv"
    t_s, poses = read_trajectory_csv(src)
    source = open_input(log)
    wall0 = time.perf_counter()
    relaxed, pg = relax_trajectory((scan for scan, _ in source), poses, SlamConfig(), options)
    wall_s = time.perf_counter() - wall0
    out = out_root / name
    out.mkdir(parents=True, exist_ok=True)
    write_trajectory_csv(out / "trajectory.csv", t_s, relaxed)
    write_trajectory_csv(out / "filter.csv", t_s, poses)
    (out / "pose_graph.json").write_text(json.dumps(pg, indent=2) + "\n", encoding="utf-8")
    row: dict[str, Any] = {
        "run": name,
        "keyframes": pg["keyframes"],
        "closures": pg["closures_accepted"],
        "down_weighted": pg["closures_down_weighted"],
        "cpu_s": pg["cpu_s"],
        "wall_s": wall_s,
    }
    rel = _relations_of(log)
    if rel is not None:
        for label, traj in (("filter", "filter.csv"), ("pose_graph", "trajectory.csv")):
            res, _ = run_eval(out, relations=rel, trajectory_name=traj, write=False)
            row[f"{label}_trans_m"] = res["trans_error_m_mean"]
            row[f"{label}_trans_max_m"] = res["trans_error_m_max"]
            row[f"{label}_rot_deg"] = res["rot_error_deg_mean"]
    return row


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench posegraph", description=__doc__)
    ap.add_argument("runs", nargs="+", type=Path, help="carslam map --out folders")
    ap.add_argument("--out", type=Path, default=RESULTS / "posegraph")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a PoseGraphOptions field (JSON value), e.g. --set min_margin=0.08",
    )
    args = ap.parse_args(argv)
    values = {k: json.loads(v) for k, _, v in (s.partition("=") for s in args.set)}
    options = PoseGraphOptions(**values)
    rows = [run_one(d, args.out, options) for d in args.runs]
    print(table(rows))
    path = write_json("posegraph", {"options": values, "rows": rows, "peak_rss_mb": peak_rss_mb()})
    print(f"wrote {path}")
    return 0
