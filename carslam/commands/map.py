"""``carslam map INPUT --out DIR``: build a map offline from a CARMEN log or a recorded drive.

Every scan of the input goes through :class:`carslam.mapping.filter.SlamFilter` with the
odometry pose the input gives for it.  Written into ``DIR``:

``trajectory.csv``
    ``t,x,y,yaw`` for *every* input scan, in input order: the final best particle's pose for
    processed scans (its ancestry, ``SlamFilter.best_trajectory()``); a scan the filter did
    not process gets the pose of the nearest processed scan before it (the first processed
    scan for leading ones) moved by the odometry between the two,
    ``x_i = x_k (+) (o_k^-1 (+) o_i)``.  ``t`` is the scan time (CARMEN ``ipc_timestamp``,
    the header tick on the host clock for drives), written so it reads back exactly.
``online.csv``
    ``t,x,y,yaw``: the pose the filter reported live after each scan (what the viewer saw).
``map.pgm``, ``map.yaml``
    The best particle's map for ROS ``map_server`` (trinary, see :mod:`carslam.io.mapfiles`).
``map.png``
    The map with the trajectory drawn in colour.
``stats.json``
    ``scans``, ``processed_scans``, ``particles``, ``cpu_s_total`` (sum of the filter's
    per-scan CPU time), ``cpu_ms_per_processed_scan``, ``peak_rss_mb`` (``ru_maxrss`` of this
    process), ``resamplings``, and: ``wall_s``, ``seed``, ``input``, ``input_stats`` (lines
    read, malformed lines, ...), ``neff_min``/``neff_mean``, ``filter_stats``, ``slam_config``,
    ``kernel_backend`` (``"aot"``, ``"jit"`` or ``"python"``: where the SLAM kernels ran from,
    :mod:`carslam.jit`).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from carslam.config import build, load_config, section_class
from carslam.errors import ConfigError
from carslam.io.carmen import CarmenOptions
from carslam.io.inputs import open_input
from carslam.mapping.offline import MapRun, run_map, slam_config_with

__all__ = ["MapRun", "add_subparser", "run_map", "slam_config_with", "summary"]

log = logging.getLogger(__name__)

#: the module whose kernel backend stats.json reports


def summary(run: MapRun) -> str:
    s = run.stats
    cpu = s["cpu_ms_per_processed_scan"]
    cpu_text = f"{cpu:.2f} ms" if cpu is not None else "n/a"
    malformed = s["input_stats"].get("malformed_lines", 0)
    return "\n".join(
        [
            f"mapped {s['scans']} scans ({s['processed_scans']} processed, {malformed} malformed"
            f" lines skipped) with {s['particles']} particles in {s['wall_s']:.1f} s",
            f"  CPU {s['cpu_s_total']:.2f} s = {cpu_text} per processed scan,"
            f" {s['resamplings']} resamplings, peak RSS {s['peak_rss_mb']:.0f} MB",
            f"  wrote {run.out_dir}/trajectory.csv online.csv map.pgm map.yaml map.png stats.json",
        ]
    )


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "map",
        description=(
            "Run the SLAM filter over every scan of INPUT (a CARMEN .clf log, a recorded drive"
            " folder, or the data-set names 'intel' / 'aces') and write trajectory.csv,"
            " online.csv, map.pgm + map.yaml (ROS map_server), map.png and stats.json."
        ),
    )
    p.add_argument("input", metavar="INPUT", help="CARMEN log, drive folder or data-set name")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--config", type=Path, metavar="FILE", help="carslam TOML ([slam] section)")
    p.add_argument("--particles", type=int, metavar="N", help="particle count (overrides config)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument(
        "--max-scans", type=int, metavar="N", help="stop after the first N scans of INPUT"
    )
    p.add_argument(
        "--max-usable-range",
        type=float,
        default=CarmenOptions().max_usable_range_m,
        metavar="M",
        help="CARMEN: readings >= M metres are 'no return' (default %(default)s)",
    )
    p.add_argument(
        "--strict", action="store_true", help="CARMEN: stop at a malformed line instead of skip"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_do_map)


def _do_map(args: argparse.Namespace) -> int:
    if args.particles is not None and args.particles < 1:
        raise ConfigError(f"--particles must be >= 1, got {args.particles}")
    if args.max_scans is not None and args.max_scans < 1:
        raise ConfigError(f"--max-scans must be >= 1, got {args.max_scans}")
    # without --config only the [slam] defaults are needed (a drive builds its own defaults)
    config = load_config(args.config) if args.config is not None else None
    slam_defaults = config.slam if config is not None else build(section_class("slam"), {}, "slam")
    slam_config = slam_config_with(slam_defaults, particles=args.particles)
    carmen = build(
        CarmenOptions,
        {"max_usable_range_m": args.max_usable_range, "strict": bool(args.strict)},
        "--max-usable-range",
    )
    source = open_input(args.input, carmen=carmen, drive_config=config)
    run = run_map(
        source,
        args.out,
        slam_config,
        seed=args.seed,
        max_scans=args.max_scans,
        progress=False if args.no_progress else None,
    )
    print(summary(run))
    return 0
