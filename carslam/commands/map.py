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
import dataclasses
import itertools
import json
import logging
import math
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from carslam import jit
from carslam.config import build, load_config, section_class, with_values
from carslam.errors import ConfigError, InputError
from carslam.io.carmen import CarmenOptions
from carslam.io.inputs import MapInput, open_input
from carslam.io.mapfiles import write_map, write_map_png
from carslam.io.trajectory import write_trajectory_csv
from carslam.mapping.api import (
    FilterFactory,
    default_filter_factory,
    fill_trajectory,
)
from carslam.progress import Progress

if TYPE_CHECKING:
    from carslam.mapping.config import SlamConfig

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: the module whose kernel backend stats.json reports
KERNELS_MODULE = "carslam.mapping.kernels"


def slam_config_with(config: SlamConfig, *, particles: int | None = None) -> SlamConfig:
    """``config`` with ``particles`` replaced (widening particles_min/max if needed), validated."""
    if particles is None:
        return config
    values: dict[str, Any] = {"particles": particles}
    if hasattr(config, "particles_max"):
        values["particles_max"] = max(config.particles_max, particles)
    if hasattr(config, "particles_min"):
        values["particles_min"] = min(config.particles_min, particles)
    return with_values(config, "slam", values)


@dataclass
class MapRun:
    """Everything one ``carslam map`` run produced (the files are in ``out_dir``)."""

    out_dir: Path
    t_s: FloatArray
    trajectory: FloatArray  #: (n, 3) final best-particle trajectory, every scan
    online: FloatArray  #: (n, 3) live poses
    processed: npt.NDArray[np.bool_]
    stats: dict[str, Any] = field(default_factory=dict)


class _Rows:
    """A float64 table filled one row per scan, grown geometrically (no per-scan objects)."""

    def __init__(self, width: int, capacity: int) -> None:
        self._a = np.empty((max(int(capacity), 16), width), dtype=np.float64)
        self.n = 0

    def append(self, *values: float) -> None:
        if self.n == self._a.shape[0]:
            grown = np.empty((2 * self.n, self._a.shape[1]), dtype=np.float64)
            grown[: self.n] = self._a
            self._a = grown
        self._a[self.n] = values
        self.n += 1

    def array(self) -> FloatArray:
        return self._a[: self.n]


def peak_rss_mb() -> float:
    """Peak resident set size of this process, MiB (ru_maxrss is KiB on Linux)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if sys.platform == "darwin":  # bytes there
        kib //= 1024
    return float(kib) / 1024.0


def jsonable(value: Any, *, nonfinite_as_none: bool = False) -> Any:
    """``value`` as JSON-ready data (stats.json of ``carslam map`` and ``carslam replay``).

    Dataclasses and ``as_dict()`` objects become dicts, tuples lists, numpy scalars and arrays
    Python numbers and lists, paths strings; anything else unknown is written as ``str()``.
    With ``nonfinite_as_none`` a non-finite Python float becomes ``None`` (strict JSON).
    """

    def conv(v: Any) -> Any:
        return jsonable(v, nonfinite_as_none=nonfinite_as_none)

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {k: conv(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, dict):
        return {str(k): conv(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [conv(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if nonfinite_as_none and isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if hasattr(value, "as_dict"):
        return conv(value.as_dict())
    return str(value)


def run_map(
    source: MapInput,
    out_dir: str | Path,
    slam_config: SlamConfig,
    *,
    seed: int = 0,
    max_scans: int | None = None,
    progress: bool | None = None,
    filter_factory: FilterFactory | None = None,
) -> MapRun:
    """Map ``source`` into ``out_dir`` (see the module docstring for the files)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    factory = filter_factory or default_filter_factory
    wall0 = time.perf_counter()
    slam = factory(slam_config, seed)
    total = source.count()
    if max_scans is not None:
        total = min(total, max_scans)
    # t, odometry x y yaw, online x y yaw of every scan; neff of every processed scan
    rows = _Rows(7, total + 1)
    neffs = _Rows(1, 1024)
    cpu_s_total = 0.0
    processed = resamplings = 0
    particles = 0
    try:
        with Progress(total, "mapping", enabled=progress) as bar:
            for i, (scan, odom) in enumerate(itertools.islice(source, max_scans)):
                upd = slam.process(scan.with_index(i), odom)
                x, y, yaw = (float(v) for v in upd.pose)
                rows.append(scan.t_s, odom.x_m, odom.y_m, odom.yaw_rad, x, y, yaw)
                cpu_s_total += float(upd.cpu_s)
                particles = int(upd.n_particles)
                if upd.processed:
                    processed += 1
                    neffs.append(float(upd.neff))
                resamplings += int(bool(getattr(upd, "resampled", False)))
                bar.update()
        n = rows.n
        if n == 0:
            raise InputError(f"{source.path}: no laser scans found")
        best = slam.best_trajectory()
        grid = slam.best_map()
        occ = grid.to_occupancy_int8()
        # only the int8 map is written: the float32 grid goes before the files are made
        resolution_m = float(grid.resolution_m)
        origin = tuple(float(v) for v in grid.origin_xy_m)
        del grid
        filter_stats = jsonable(slam.stats())
    finally:
        close = getattr(slam, "close", None)
        if callable(close):
            close()
    del slam  # the filter's grids go before the files are written (peak memory)
    table = rows.array()
    t_s = table[:, 0].copy()
    odom_arr = table[:, 1:4].copy()
    online = table[:, 4:7].copy()
    del rows, table
    neff_arr = neffs.array()[:, 0]
    trajectory, is_processed = fill_trajectory(odom_arr, best, n)
    del best
    write_trajectory_csv(out / "trajectory.csv", t_s, trajectory)
    write_trajectory_csv(out / "online.csv", t_s, online)
    write_map(out, occ, resolution_m, origin)
    write_map_png(out / "map.png", occ, resolution_m, origin, trajectory[:, :2])
    wall_s = time.perf_counter() - wall0
    stats: dict[str, Any] = {
        "scans": n,
        "processed_scans": processed,
        "particles": particles,
        "cpu_s_total": cpu_s_total,
        "cpu_ms_per_processed_scan": 1000.0 * cpu_s_total / processed if processed else None,
        "peak_rss_mb": peak_rss_mb(),
        "resamplings": resamplings,
        "wall_s": wall_s,
        "seed": seed,
        "input": str(source.path),
        "input_kind": source.kind,
        "input_stats": source.stats(),
        "neff_min": float(neff_arr.min()) if neff_arr.size else None,
        "neff_mean": float(np.mean(neff_arr)) if neff_arr.size else None,
        "map_cells": [int(occ.shape[1]), int(occ.shape[0])],
        "map_resolution_m": resolution_m,
        "map_origin_xy_m": list(origin),
        "filter_stats": filter_stats,
        "slam_config": jsonable(slam_config),
        "kernel_backend": jit.backend(KERNELS_MODULE),
    }
    (out / "stats.json").write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    return MapRun(out, t_s, trajectory, online, is_processed, stats)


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
