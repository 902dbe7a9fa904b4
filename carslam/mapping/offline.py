"""Offline mapping: every scan of an input through the SLAM filter, the files written.

:func:`run_map` is what ``carslam map`` does (docs/evaluation.md lists the files and the keys of
``stats.json``), callable in-process by benchmarks and tests; the command module only parses
arguments and prints.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from carslam import jit
from carslam.config import with_values
from carslam.errors import InputError
from carslam.io.inputs import MapInput
from carslam.io.mapfiles import write_map, write_map_png
from carslam.io.report import KERNELS_MODULE, jsonable, peak_rss_mb, return_freed_blocks
from carslam.io.trajectory import write_trajectory_csv
from carslam.mapping.api import (
    FilterFactory,
    default_filter_factory,
    fill_trajectory,
)
from carslam.progress import Progress
from carslam.sensor.types import LaserScan

if TYPE_CHECKING:
    from carslam.mapping.config import SlamConfig

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: the module whose kernel backend stats.json reports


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
    "constraint_ratio",
    "degenerate",
)
SCANS_CSV_HEADER = (
    "index,t,processed,resampled,cpu_ms,particles,neff,loglik_per_beam,matched_fraction,"
    "yaw_spread_deg,xy_spread_m,retries,loop,constraint_ratio,degenerate"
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
                num(row[12], ".4f"),
                num(row[13], ".0f"),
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
    out["constraint_ratio"] = dist(proc[:, 12])
    out["scans_degenerate"] = int(np.sum(proc[:, 13] > 0))
    events = proc[:, 11]
    out["loop_events"] = {
        name: int(np.sum(events == k)) for k, name in enumerate(LOOP_EVENTS) if k > 0
    }
    return out


def map_consistency(
    pairs: Iterable[tuple[LaserScan, FloatArray]],
    slam_config: Any,
    total: int,
    update_range_m: float | None = None,
) -> dict[str, Any] | None:
    """stats.json's ``"consistency"``: the scans at their final poses checked against the map
    of the earlier passes (:mod:`carslam.mapping.consistency`), with the check's CPU time.
    The check uses the filter's grid and matcher settings (the defaults when the filter's
    configuration is not a :class:`SlamConfig`)."""
    from carslam.mapping.config import SlamConfig
    from carslam.mapping.consistency import check_consistency

    config = slam_config if isinstance(slam_config, SlamConfig) else SlamConfig()
    cpu0 = time.process_time()
    out = check_consistency(pairs, config, total_scans=total, update_range_m=update_range_m)
    out["cpu_s"] = time.process_time() - cpu0
    return out


def _slam_config_type() -> type:
    from carslam.mapping.config import SlamConfig

    return SlamConfig


def relax_and_rebuild(
    source: MapInput, n: int, trajectory: FloatArray, slam_config: SlamConfig
) -> tuple[FloatArray, npt.NDArray[np.int8], float, tuple[float, ...], dict[str, Any]]:
    """The pose-graph back end (:mod:`carslam.mapping.posegraph`): the relaxed trajectory, the
    map rebuilt from it (int8, resolution, origin) and stats.json's ``"pose_graph"``, with
    its CPU time and the process's peak RSS before and after it."""
    from carslam.mapping.posegraph import rebuild_map, relax_trajectory

    rss0 = peak_rss_mb()
    cpu0 = time.process_time()
    relaxed, stats = relax_trajectory(
        (scan for scan, _odom in itertools.islice(source, n)), trajectory, slam_config
    )
    grid = rebuild_map((scan for scan, _odom in itertools.islice(source, n)), relaxed, slam_config)
    occ = grid.to_occupancy_int8()
    resolution_m = float(grid.resolution_m)
    origin = tuple(float(v) for v in grid.origin_xy_m)
    del grid
    stats["rebuild_cpu_s"] = time.process_time() - cpu0 - stats["cpu_s"]
    stats["cpu_s_total"] = time.process_time() - cpu0
    stats["peak_rss_mb_before"] = rss0
    stats["peak_rss_mb_after"] = peak_rss_mb()
    return relaxed, occ, resolution_m, origin, stats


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
    return_freed_blocks()  # the per-step temporaries must not grow the heap (peak memory)
    factory = filter_factory or default_filter_factory
    relax = isinstance(slam_config, _slam_config_type()) and bool(slam_config.pose_graph)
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
                upd = slam.process(scan.with_index(i), odom)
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
        filter_stats = jsonable(slam.stats())  # before the export, which may empty the maps
        # only the int8 map is written: a filter that can export it without the float32
        # grid does so; else the float32 grid goes before the files are made
        export_int8 = getattr(slam, "best_occupancy_int8", None)
        if relax:
            pass  # the map is rebuilt from the relaxed poses: the filter's is not exported
        elif callable(export_int8):
            # the run is over: each tile's pages go back as soon as it is converted
            occ, origin_xy, resolution = export_int8(release_tiles=True)
            del export_int8
        else:
            grid = slam.best_map()
            occ = grid.to_occupancy_int8()
            origin_xy, resolution = grid.origin_xy_m, grid.resolution_m
            del grid
        if not relax:
            resolution_m = float(resolution)
            origin = tuple(float(v) for v in origin_xy)
        # the peak so far at the end of each phase (ru_maxrss only grows: a phase that raised
        # the peak is one whose figure is above the previous one's)
        peak_by_phase = {"filter": peak_rss_mb()}
        # before the consistency check reads the input a second time
        input_stats = jsonable(source.stats())
        loop_log = jsonable(list(getattr(slam, "loop_log", [])))
    finally:
        close = getattr(slam, "close", None)
        if callable(close):
            close()
    # the filter's grids go before the files are written (peak memory): nothing may keep the
    # filter alive, not even its bound ``diagnostics`` or ``close`` method
    del slam, diagnostics, close
    table = rows.array()
    t_s = table[:, 0].copy()
    odom_arr = table[:, 1:4].copy()
    online = table[:, 4:7].copy()
    del rows, table
    neff_arr = neffs.array()[:, 0]
    trajectory, is_processed = fill_trajectory(odom_arr, best, n)
    del best
    pose_graph = None
    if relax:
        write_trajectory_csv(out / "filter.csv", t_s, trajectory)
        trajectory, occ, resolution_m, origin, pose_graph = relax_and_rebuild(
            source, n, trajectory, slam_config
        )
        peak_by_phase["pose_graph"] = peak_rss_mb()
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
    peak_by_phase["files"] = peak_rss_mb()
    consistency = map_consistency(
        ((scan, trajectory[i]) for i, (scan, _odom) in enumerate(itertools.islice(source, n))),
        slam_config,
        n,
        # the map update range the filter ended with (shorter only if its memory limit cut it)
        filter_stats.get("map_update_range_m") if isinstance(filter_stats, dict) else None,
    )
    wall_s = time.perf_counter() - wall0
    stats: dict[str, Any] = {
        "scans": n,
        "processed_scans": processed,
        "particles": particles,
        "cpu_s_total": cpu_s_total,
        "cpu_ms_per_processed_scan": 1000.0 * cpu_s_total / processed if processed else None,
        "peak_rss_mb": peak_rss_mb(),
        "peak_rss_mb_by_phase": {**peak_by_phase, "consistency": peak_rss_mb()},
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
        "pose_graph": pose_graph,
        "slam_config": jsonable(slam_config),
        "kernel_backend": jit.backend(KERNELS_MODULE),
    }
    (out / "stats.json").write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
    return MapRun(out, t_s, trajectory, online, is_processed, stats)
