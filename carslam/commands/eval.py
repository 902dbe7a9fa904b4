"""``carslam eval DIR --relations FILE | --truth FILE``: accuracy of a ``carslam map`` run.

Reads ``DIR/trajectory.csv`` (or ``--trajectory NAME``, e.g. ``online.csv``) and computes

- with ``--relations``: the Kümmerle et al. (2009) relations metric
  (:mod:`carslam.evaluate.relations`);
- with ``--truth``: the average position error and the ATE RMSE against a ground-truth
  ``t,x,y,yaw`` CSV (:mod:`carslam.evaluate.truth`); ``--truth`` without a file takes the
  ``truth.csv`` of the recorded drive the run was mapped from (``stats.json: input``).

It prints a readable report and writes ``DIR/eval.json``: the keys of
:class:`~carslam.evaluate.relations.RelationsResult` (``trans_error_m_mean`` / ``_std``,
``rot_error_deg_mean`` / ``_std``, ``trans_sq_error_m2_*``, ``rot_sq_error_deg2_*``,
``relations_used``, ``relations_missing``...) and of
:class:`~carslam.evaluate.truth.TruthResult` (``avg_position_error_m``, ``ate_rmse_m``,
``matched_poses``...), flat, plus ``trajectory``, ``relations_file`` and ``truth_file``.
The relations file may also be given as a data-set name (``intel``, ``aces``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from carslam.datasets import dataset_files
from carslam.errors import InputError
from carslam.evaluate.relations import evaluate_relations
from carslam.evaluate.truth import evaluate_truth
from carslam.io.carmen import read_relations
from carslam.io.inputs import DATASET_NAMES
from carslam.io.trajectory import read_trajectory_csv

#: ``--truth`` without a file: the truth.csv of the drive the run was mapped from
AUTO = "auto"


def resolve_relations_path(spec: str | Path) -> Path:
    p = Path(spec)
    if not p.exists() and str(spec) in DATASET_NAMES:
        return dataset_files(str(spec))[1]
    return p


def input_truth_path(run_dir: Path) -> Path:
    """The ``truth.csv`` of the recorded drive that ``run_dir`` was mapped from."""
    stats_path = run_dir / "stats.json"
    try:
        stats = json.loads(stats_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{stats_path}: cannot read the run's stats ({exc}); give --truth FILE"
        ) from None
    source = stats.get("input") if isinstance(stats, dict) else None
    if not isinstance(source, str):
        raise InputError(f"{stats_path}: no 'input' recorded; give --truth FILE")
    truth = Path(source) / "truth.csv"
    if not truth.is_file():
        raise InputError(f"{truth}: the run's input has no truth.csv; give --truth FILE")
    return truth


def run_eval(
    run_dir: str | Path,
    *,
    relations: str | Path | None = None,
    truth: str | Path | None = None,
    trajectory_name: str = "trajectory.csv",
    time_tolerance_s: float = 0.0,
    write: bool = True,
) -> tuple[dict[str, Any], str]:
    """``(numbers, report text)``; with ``write`` also ``run_dir/eval.json``."""
    if relations is None and truth is None:
        raise InputError("nothing to evaluate against: give --relations FILE and/or --truth FILE")
    d = Path(run_dir)
    if not d.is_dir():
        raise InputError(f"{d}: not a folder (expected the --out folder of 'carslam map')")
    traj_path = d / trajectory_name
    t_s, poses = read_trajectory_csv(traj_path)
    result: dict[str, Any] = {"trajectory": str(traj_path), "poses": int(t_s.size)}
    lines = [f"{traj_path}: {t_s.size} poses"]
    if relations is not None:
        rel_path = resolve_relations_path(relations)
        rel = read_relations(rel_path)
        r = evaluate_relations(t_s, poses, rel, time_tolerance_s=time_tolerance_s)
        result["relations_file"] = str(rel_path)
        result["relations_malformed_lines"] = rel.malformed_lines
        result.update(r.as_dict())
        lines.append(f"{rel_path}:")
        lines.append(r.report())
    if truth is not None:
        truth_path = input_truth_path(d) if str(truth) == AUTO else Path(truth)
        t_truth, p_truth = read_trajectory_csv(truth_path)
        tr = evaluate_truth(t_s, poses, t_truth, p_truth)
        result["truth_file"] = str(truth_path)
        result.update(tr.as_dict())
        lines.append(f"{truth_path}:")
        lines.append(tr.report())
    if write:
        (d / "eval.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        lines.append(f"wrote {d / 'eval.json'}")
    return result, "\n".join(lines)


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "eval",
        description=(
            "Evaluate DIR/trajectory.csv against a relations file (Kümmerle et al. 2009:"
            " mean +- std of the translational / rotational relative-pose errors) and/or a"
            " ground-truth t,x,y,yaw CSV (average position error, ATE RMSE). Writes"
            " DIR/eval.json."
        ),
    )
    p.add_argument("dir", metavar="DIR", type=Path, help="the --out folder of 'carslam map'")
    p.add_argument("--relations", metavar="FILE", help="*.relations file (or 'intel' / 'aces')")
    p.add_argument(
        "--truth",
        metavar="FILE",
        nargs="?",
        const=AUTO,
        help="ground truth t,x,y,yaw CSV (without FILE: the mapped drive's truth.csv)",
    )
    p.add_argument(
        "--trajectory",
        default="trajectory.csv",
        metavar="NAME",
        help="which trajectory in DIR to evaluate (default %(default)s; online.csv: live poses)",
    )
    p.add_argument(
        "--time-tolerance",
        type=float,
        default=0.0,
        metavar="S",
        help="match relation times to the nearest pose within S seconds (default: exact)",
    )
    p.set_defaults(func=_do_eval)


def _do_eval(args: argparse.Namespace) -> int:
    if args.time_tolerance < 0:
        raise InputError(f"--time-tolerance must be >= 0, got {args.time_tolerance}")
    _, report = run_eval(
        args.dir,
        relations=args.relations,
        truth=args.truth,
        trajectory_name=args.trajectory,
        time_tolerance_s=args.time_tolerance,
    )
    print(report)
    return 0
