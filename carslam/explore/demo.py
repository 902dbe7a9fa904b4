"""``carslam demo --explore``: the car explores a simulated world by itself, from a standing start.

::

    carslam demo --explore [--world NAME|FILE.json] [--duration S] [--out DIR]

The simulator (the reference car's ``noisy`` profile in the world, its moving obstacles
included) behind the fake STM32, the daemon's receive path and SLAM filter, and the explorer
(:mod:`carslam.explore`) in one closed loop, in simulated time (as fast as the machine runs;
:func:`carslam.explore.sim.explore_offline`).  The explorer drives through the host's command
path (the daemon's teleop controller, DRIVE_CMD every 20 ms, deadman and re-arm rules) and sees
only what the daemon sees.  It ends when no reachable frontier is left and the car is back at
its start, or after ``--duration`` seconds of simulated time (default 600).

Writes ``DIR/explore.json`` with exactly the keys ``coverage`` (0..1 of the world's reachable
free area, against its truth), ``collisions``, ``deadman_trips``, ``time_to_95_s`` (null if
never), ``path_length_m``, ``finished`` (no reachable frontier left) and
``explore_cpu_cores`` (the explorer's own CPU per simulated second), ``DIR/map.png`` (the final
map with the SLAM path), ``DIR/explore-details.json`` (per-world figures: coverage over time,
SLAM error, explorer counters) and the recording in ``DIR/recording``.

``--live`` (:func:`carslam.explore.live.explore_live`): the same in real time, with the daemon
itself (``carslam run``'s :class:`~carslam.daemon.Daemon`, its explorer, its ZeroMQ streams on
127.0.0.1 -- watch with ``carslam viewer --connect`` the printed endpoint) and the fake STM32
fed by the simulator on a virtual bus; the exploration is started over the ROUTER like
``carslam explore start`` does, after the car stood still for 2 s.  The same files, with the
same keys (``time_to_95_s`` and ``explore_cpu_cores`` then in wall-clock seconds).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from carslam.errors import ConfigError

DEFAULT_DURATION_S = 600.0


def load_any_world(name_or_path: str) -> Any:
    from carslam.sim.world import load_world

    return load_world(name_or_path)


def run_explore_demo(
    world_name: str, duration_s: float, out: Path, *, seed: int = 0
) -> dict[str, Any]:
    """Run the exploration demo; returns explore.json's content (also written to ``out``)."""
    from carslam.explore.sim import explore_offline
    from carslam.io.mapfiles import write_map_png

    if not duration_s > 0:
        raise ConfigError(f"--duration must be positive, got {duration_s}")
    world = load_any_world(world_name)
    out.mkdir(parents=True, exist_ok=True)
    run = explore_offline(
        world, duration_s=duration_s, seed=seed, out_dir=out / "recording", progress=None
    )
    doc = run.explore_json()
    (out / "explore.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    grid = run.grid
    write_map_png(
        out / "map.png",
        grid.to_occupancy_int8(),
        grid.resolution_m,
        grid.origin_xy_m,
        run.slam_map_xy,
    )
    details = {
        "world": run.world,
        "duration_s": round(run.duration_s, 2),
        "wall_s": round(run.wall_s, 2),
        "ghost_cells": run.ghost_cells,
        "slam_mean_position_error_m": round(run.pose_error_m, 4),
        "slam_final_position_error_m": round(run.final_pose_error_m, 4),
        "slam_cpu_cores": round(run.slam_cpu_s / max(run.duration_s, 1e-9), 4),
        "explorer": run.explorer,
        "coverage_series": [[round(t, 2), round(c, 4)] for t, c in run.coverage_series],
        "slam_error_series": [[round(t, 2), round(e, 4)] for t, e in run.error_series],
    }
    (out / "explore-details.json").write_text(json.dumps(details, indent=2) + "\n", "utf-8")
    return doc


def main(args: argparse.Namespace) -> int:
    """The ``--explore`` branch of ``carslam demo`` (its arguments: world, duration, out, live)."""
    duration = DEFAULT_DURATION_S if args.duration is None else float(args.duration)
    out = Path(args.out)
    seed = int(getattr(args, "seed", 0))
    if getattr(args, "live", False):
        from carslam.explore.live import explore_live

        if not duration > 0:
            raise ConfigError(f"--duration must be positive, got {duration}")
        load_any_world(str(args.world))  # a wrong name fails before anything starts
        quiet = bool(getattr(args, "quiet", False))
        doc = explore_live(str(args.world), duration, out, seed=seed,
                           log=None if quiet else sys.stdout)  # fmt: skip
    else:
        doc = run_explore_demo(str(args.world), duration, out, seed=seed)
    for k, v in doc.items():
        print(f"{k:20s} {v}")
    print(f"wrote {out / 'explore.json'} and {out / 'map.png'}", file=sys.stderr)
    bad = doc["collisions"] > 0 or doc["deadman_trips"] > 0
    return 1 if bad else 0
