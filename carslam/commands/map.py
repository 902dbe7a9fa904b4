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
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from carslam import jit
from carslam.config import build, load_config, section_class
from carslam.errors import ConfigError, InputError
from carslam.evaluate.relations import relative_poses
from carslam.evaluate.truth import compose
from carslam.io.carmen import CarmenOptions
from carslam.io.inputs import MapInput, open_input, with_index
from carslam.io.mapfiles import write_map, write_map_png
from carslam.io.trajectory import write_trajectory_csv
from carslam.progress import Progress
from carslam.sensor.types import LaserScan, OdometryPose

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: the module whose kernel backend stats.json reports
KERNELS_MODULE = "carslam.mapping.kernels"


class FilterLike(Protocol):
    """The part of ``SlamFilter`` that ``carslam map`` uses (docs/architecture.md).

    ``process`` returns an update with ``processed``, ``pose`` (x, y, yaw), ``n_particles``,
    ``neff``, ``resampled`` and ``cpu_s``; ``best_map`` a grid with ``to_occupancy_int8()``,
    ``origin_xy_m`` and ``resolution_m``; ``close()`` is called at the end if it exists.
    """

    def process(self, scan: LaserScan, odom: OdometryPose) -> Any: ...

    def best_trajectory(self) -> Sequence[tuple[int, Any]]: ...

    def best_map(self) -> Any: ...

    def stats(self) -> Any: ...


FilterFactory = Callable[[Any, int], FilterLike]


def default_filter_factory(config: Any, seed: int) -> FilterLike:
    from carslam.mapping.filter import SlamFilter

    return SlamFilter(config, seed=seed)  # type: ignore[no-any-return,unused-ignore]


def slam_config_with(config: Any, *, particles: int | None = None) -> Any:
    """``config`` with ``particles`` replaced (widening particles_min/max if needed), validated."""
    if particles is None:
        return config
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    values["particles"] = particles
    if "particles_max" in values:
        values["particles_max"] = max(values["particles_max"], particles)
    if "particles_min" in values:
        values["particles_min"] = min(values["particles_min"], particles)
    return build(type(config), values, "slam")


@dataclass
class MapRun:
    """Everything one ``carslam map`` run produced (the files are in ``out_dir``)."""

    out_dir: Path
    t_s: FloatArray
    trajectory: FloatArray  #: (n, 3) final best-particle trajectory, every scan
    online: FloatArray  #: (n, 3) live poses
    processed: npt.NDArray[np.bool_]
    stats: dict[str, Any] = field(default_factory=dict)


def fill_trajectory(
    odom: FloatArray, best: Sequence[tuple[int, Any]], n: int
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Full (n, 3) trajectory from the processed scans' poses, odometry carried between them.

    ``best`` is ``[(source_index, pose)]``; returns ``(poses, is_processed)``.  Without any
    processed scan the odometry itself (relative to the first scan) is returned.
    """
    odom = np.asarray(odom, dtype=np.float64).reshape(-1, 3)
    known = np.zeros(n, dtype=bool)
    poses = np.zeros((n, 3))
    for idx, pose in best:
        i = int(idx)
        if not 0 <= i < n:
            raise InputError(f"the filter reported a pose for scan {i}, but there are {n} scans")
        poses[i] = np.asarray(pose, dtype=np.float64).reshape(3)
        known[i] = True
    rows = np.flatnonzero(known)
    if rows.size == 0:
        return relative_poses(np.repeat(odom[:1], n, axis=0), odom), known
    k = np.searchsorted(rows, np.arange(n), side="right") - 1
    anchor = rows[np.maximum(k, 0)]
    out = compose(poses[anchor], relative_poses(odom[anchor], odom))
    out[known] = poses[known]
    return out, known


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


#: the per-scan figures of ``SlamFilter.diagnostics()`` written to scans.csv
DIAG_KEYS = (
    "particles",
    "neff",
    "loglik_per_beam",
    "matched_fraction",
    "yaw_spread_rad",
    "xy_spread_m",
    "retries",
    "loop_event",
)
SCANS_CSV_HEADER = (
    "index,t,processed,resampled,cpu_ms,particles,neff,loglik_per_beam,matched_fraction,"
    "yaw_spread_deg,xy_spread_m,retries,loop"
)


def write_scan_diagnostics(path: Path, t_s: FloatArray, diag: FloatArray) -> None:
    """``scans.csv``: one row per input scan (see docs/evaluation.md); empty cells for the
    figures of a scan that was not processed."""
    from carslam.mapping.filter import LOOP_EVENTS

    def num(v: float, fmt: str) -> str:
        return format(v, fmt) if math.isfinite(v) else ""

    with path.open("w", encoding="utf-8") as fh:
        fh.write(SCANS_CSV_HEADER + "\n")
        for row in diag:
            i = int(row[0])
            loop = row[11]
            fields = [
                str(i),
                f"{t_s[i]:.6f}",
                str(int(row[1])),
                str(int(row[2])),
                f"{row[3]:.3f}",
                num(row[4], ".0f"),
                num(row[5], ".2f"),
                num(row[6], ".3f"),
                num(row[7], ".3f"),
                num(math.degrees(row[8]), ".3f"),
                num(row[9], ".4f"),
                num(row[10], ".0f"),
                LOOP_EVENTS[int(loop)] if math.isfinite(loop) else "",
            ]
            fh.write(",".join(fields) + "\n")


def summarize_diagnostics(diag: FloatArray) -> dict[str, Any]:
    """stats.json's ``diagnostics``: distributions of the per-scan figures over processed scans
    and the loop-closure searches by outcome."""
    from carslam.mapping.filter import LOOP_EVENTS

    proc = diag[diag[:, 1] > 0]
    out: dict[str, Any] = {"processed_scans": int(proc.shape[0])}
    if proc.shape[0] == 0:
        return out

    def dist(col: FloatArray, scale: float = 1.0) -> dict[str, float]:
        v = col[np.isfinite(col)] * scale
        if v.size == 0:
            return {}
        return {
            "mean": float(v.mean()),
            "p05": float(np.percentile(v, 5)),
            "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)),
            "min": float(v.min()),
            "max": float(v.max()),
        }

    out["neff"] = dist(proc[:, 5])
    out["loglik_per_beam"] = dist(proc[:, 6])
    out["matched_fraction"] = dist(proc[:, 7])
    out["yaw_spread_deg"] = dist(proc[:, 8], 180.0 / math.pi)
    out["xy_spread_m"] = dist(proc[:, 9])
    out["scans_with_retries"] = int(np.sum(proc[:, 10] > 0))
    out["scans_matched_below_half"] = int(np.sum(proc[:, 7] < 0.5))
    events = proc[:, 11]
    out["loop_events"] = {
        name: int(np.sum(events == k)) for k, name in enumerate(LOOP_EVENTS) if k > 0
    }
    return out


def map_consistency(
    pairs: Iterable[tuple[LaserScan, FloatArray]], slam_config: Any, total: int
) -> dict[str, Any] | None:
    """stats.json's ``"consistency"``: the scans at their final poses checked against the map
    of the earlier passes (:mod:`carslam.mapping.consistency`), with the check's CPU time.
    The check uses the filter's grid and matcher settings (the defaults when the filter's
    configuration is not a :class:`SlamConfig`)."""
    from carslam.mapping.config import SlamConfig
    from carslam.mapping.consistency import check_consistency

    config = slam_config if isinstance(slam_config, SlamConfig) else SlamConfig()
    cpu0 = time.process_time()
    out = check_consistency(pairs, config, total_scans=total)
    out["cpu_s"] = time.process_time() - cpu0
    return out


def run_map(
    source: MapInput,
    out_dir: str | Path,
    slam_config: Any,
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
    # per-scan diagnostics (scans.csv): index, processed, resampled, cpu, then DIAG_KEYS
    diag_rows = _Rows(4 + len(DIAG_KEYS), total + 1)
    diagnostics = getattr(slam, "diagnostics", None)
    cpu_s_total = 0.0
    processed = resamplings = 0
    particles = 0
    try:
        with Progress(total, "mapping", enabled=progress) as bar:
            for i, (scan, odom) in enumerate(itertools.islice(source, max_scans)):
                upd = slam.process(with_index(scan, i), odom)
                x, y, yaw = (float(v) for v in upd.pose)
                rows.append(scan.t_s, odom.x_m, odom.y_m, odom.yaw_rad, x, y, yaw)
                cpu_s_total += float(upd.cpu_s)
                particles = int(upd.n_particles)
                if upd.processed:
                    processed += 1
                    neffs.append(float(upd.neff))
                resamplings += int(bool(getattr(upd, "resampled", False)))
                if callable(diagnostics):
                    d = diagnostics() if upd.processed else {}
                    diag_rows.append(
                        i,
                        float(bool(upd.processed)),
                        float(bool(getattr(upd, "resampled", False))),
                        1000.0 * float(upd.cpu_s),
                        *(float(d.get(k, math.nan)) for k in DIAG_KEYS),
                    )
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
        # before the consistency check reads the input a second time
        input_stats = jsonable(source.stats())
        loop_log = jsonable(list(getattr(slam, "loop_log", [])))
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
    diag = diag_rows.array()
    diag_summary = None
    if diag.shape[0]:
        write_scan_diagnostics(out / "scans.csv", t_s, diag)
        diag_summary = summarize_diagnostics(diag)
        diag_summary["loop_log"] = loop_log
    del diag_rows, diag
    write_map(out, occ, resolution_m, origin)
    write_map_png(out / "map.png", occ, resolution_m, origin, trajectory[:, :2])
    map_cells = [int(occ.shape[1]), int(occ.shape[0])]
    del occ
    consistency = map_consistency(
        ((scan, trajectory[i]) for i, (scan, _odom) in enumerate(itertools.islice(source, n))),
        slam_config,
        n,
    )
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
        "input_stats": input_stats,
        "neff_min": float(neff_arr.min()) if neff_arr.size else None,
        "neff_mean": float(np.mean(neff_arr)) if neff_arr.size else None,
        "map_cells": map_cells,
        "map_resolution_m": resolution_m,
        "map_origin_xy_m": list(origin),
        "filter_stats": filter_stats,
        "diagnostics": diag_summary,
        "consistency": consistency,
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
        help="build a map offline from a CARMEN log or a recorded drive",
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
