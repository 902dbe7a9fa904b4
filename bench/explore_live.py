"""``python -m bench explore_live [WORLD...]``: exploration in real time, through the daemon.

Per world (default: office, small and the office with two people walking through it; medium
takes about 3 minutes): ``carslam demo --explore --live``
(:func:`carslam.explore.live.explore_live`): the daemon with its explorer, the fake STM32 fed by
the simulator on a virtual bus, the exploration started over the ROUTER.  Wall-clock time to
95 % of the reachable free area, coverage, path length, collisions, the firmware's deadman
trips, whether it finished, the explorer's CPU (cores, its thread and its 50 Hz commands), the
daemon's whole CPU, the explorer's command rate and how often a plan made it hold the car, the
drive loop's longest gap and the oldest scan the explorer got.  Maps to
``bench/results/explore-live-WORLD.png``, the table to ``bench/results/explore_live.json``.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench._report import RESULTS, table
from bench.explore import explore_row, report
from carslam.explore.live import explore_live
from carslam.explore.scenarios import office_with_people

WORLDS = ["office", "small", "office_people"]
LIMIT_S = {"office": 120.0, "office_people": 120.0, "small": 300.0, "medium": 400.0}


def main(argv: list[str]) -> int:
    worlds = argv or WORLDS
    rows: list[dict[str, Any]] = []
    for name in worlds:
        out = Path(tempfile.mkdtemp(prefix=f"explore-live-{name}-"))
        try:
            world = name
            if name == "office_people":  # a world.json like any other
                world = str(out / "office_people.json")
                Path(world).write_text(json.dumps(office_with_people().to_json_dict()), "utf-8")
            doc = explore_live(world, LIMIT_S.get(name, 600.0), out / "run")
            details = json.loads((out / "run" / "explore-details.json").read_text("utf-8"))
            RESULTS.mkdir(parents=True, exist_ok=True)
            if (out / "run" / "map.png").is_file():
                shutil.copy(out / "run" / "map.png", RESULTS / f"explore-live-{name}.png")
        finally:
            shutil.rmtree(out, ignore_errors=True)
        ex = details["explorer"]
        rows.append(
            {
                **explore_row(name, doc),
                "explored_s": details["explored_s"],
                "daemon_cpu_pct": details["daemon_cpu_pct"],
                "cmd_hz": details["explore_commands_per_s"],
                "ticks_held": ex["ticks_held"],
                "ticks_repeated": ex["ticks_repeated"],
                "loop_gap_s": details["loop_longest_gap_s"],
                "plans": ex["plans"],
                "scan_age_max_s": ex["scan_age_max_s"],
            }
        )
        print(table(rows[-1:]), flush=True)
    return report("explore_live", rows)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
