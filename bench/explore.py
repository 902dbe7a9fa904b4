"""``python -m bench explore [WORLD...]``: autonomous exploration of the simulator's worlds.

Per world (default: office, small, medium, large, and the office with two people walking
through it), from a standing start with an empty map, offline in simulated time
(:func:`carslam.explore.sim.explore_offline`: SLAM and the explorer in the loop): time to 95 %
of the reachable free area, final coverage, path length, collisions, deadman trips, whether
it finished (no reachable frontier left, back at the start), ghost cells left by the people,
the SLAM's mean position error, and the CPU of the explorer and of SLAM per simulated second
(thread CPU, so on the car's budget they add up).  The final map of each run goes to
``bench/results/explore-WORLD.png``, the table to ``bench/results/explore.json``.
"""

from __future__ import annotations

import sys
from typing import Any

from bench._report import RESULTS, table, write_json
from carslam.explore.scenarios import office_with_people
from carslam.explore.sim import explore_offline
from carslam.io.mapfiles import write_map_png
from carslam.sim.world import load_world

WORLDS = ["office", "small", "medium", "large", "office_people"]
LIMIT_S = {"large": 900.0}


def explore_row(world: str, doc: dict[str, Any]) -> dict[str, Any]:
    """The columns every exploration table starts with, from an ``explore.json``."""
    return {
        "world": world,
        "time_to_95_s": doc["time_to_95_s"],
        "coverage": doc["coverage"],
        "path_m": doc["path_length_m"],
        "collisions": doc["collisions"],
        "deadman": doc["deadman_trips"],
        "finished": doc["finished"],
        "explore_cores": doc["explore_cpu_cores"],
    }


def report(name: str, rows: list[dict[str, Any]]) -> int:
    """Print the table, write ``bench/results/NAME.json``; non-zero when a run collided,
    tripped the deadman or stayed under 95 % coverage."""
    print()
    print(table(rows))
    path = write_json(name, {"rows": rows})
    print(f"wrote {path}")
    bad = any(r["collisions"] or r["deadman"] or (r["coverage"] < 0.95) for r in rows)
    return 1 if bad else 0


def main(argv: list[str]) -> int:
    worlds = argv or WORLDS
    rows: list[dict[str, Any]] = []
    for name in worlds:
        world = office_with_people() if name == "office_people" else load_world(name)
        run = explore_offline(world, duration_s=LIMIT_S.get(name, 400.0))
        doc = run.explore_json()
        RESULTS.mkdir(parents=True, exist_ok=True)
        png = RESULTS / f"explore-{name}.png"
        grid = run.grid
        write_map_png(
            png, grid.to_occupancy_int8(), grid.resolution_m, grid.origin_xy_m, run.slam_map_xy
        )
        rows.append(
            {
                **explore_row(name, doc),
                "sim_s": round(run.duration_s, 1),
                "ghost_cells": run.ghost_cells,
                "slam_err_m": round(run.pose_error_m, 3),
                "slam_cores": round(run.slam_cpu_s / max(run.duration_s, 1e-9), 3),
                "wall_s": round(run.wall_s, 1),
                "plans": run.explorer["plans"],
            }
        )
        print(table(rows[-1:]), flush=True)
    return report("explore", rows)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
