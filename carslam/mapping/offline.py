"""Offline mapping: every scan of an input through the SLAM filter, the files written.

:func:`run_map` is what ``carslam map`` does (docs/evaluation.md lists the files and the keys of
``stats.json``), callable in-process by benchmarks and tests; the command module only parses
arguments and prints.
"""

from __future__ import annotations

import itertools
import json
import logging
import time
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
from carslam.io.report import KERNELS_MODULE, jsonable, peak_rss_mb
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
