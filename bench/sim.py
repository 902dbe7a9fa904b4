"""Offline simulation speed: 60 s of driving with lidar, written to a recording (target <= 10 s).

Runs ``carslam.sim.runner.run_offline`` on each built-in world's tour for 60 s of simulated
time with the ``noisy`` profile (and once with ``motion_skew``, the costliest lidar path) into a
temporary folder -- the whole offline pipeline: physics, sensors, ray casting, the fake STM32's
framing and E2E, the host's frames, can.log and truth.csv.  The numba kernels are warmed up
first, so compilation is not timed.  ``python -m bench sim`` or ``python -m bench.sim``.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench._report import table, write_json
from carslam.sim import kernels
from carslam.sim.drives import load_drive
from carslam.sim.effects import make_effect
from carslam.sim.model import CarModel
from carslam.sim.runner import run_offline
from carslam.sim.world import load_world

TARGET_WALL_S = 10.0
SIM_S = 60.0


def main(argv: list[str]) -> int:
    worlds = argv or ["office", "small", "medium", "large"]
    kernels.warm_up()
    cases = [(w, CarModel(), "noisy") for w in worlds]
    cases.append(
        (worlds[0], CarModel.from_profile("noisy", [make_effect("motion_skew")]), "noisy+skew")
    )
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, model, label) in enumerate(cases):
            t0 = time.perf_counter()
            result = run_offline(
                load_world(name),
                model,
                load_drive(name, model.car),
                seed=1,
                duration_s=SIM_S,
                out_dir=Path(tmp) / f"run{i}",
                progress=False,
            )
            wall = time.perf_counter() - t0
            size = (Path(tmp) / f"run{i}" / "can.log").stat().st_size
            rows.append(
                {
                    "world": name,
                    "model": label,
                    "sim_s": SIM_S,
                    "wall_s": round(wall, 3),
                    "realtime_x": round(SIM_S / wall, 1),
                    "frames": result.frames,
                    "frames_per_s": round(result.frames / wall),
                    "can_log_mb": round(size / 1e6, 2),
                    "walls": load_world(name).n_walls,
                    "target_wall_s": TARGET_WALL_S,
                    "ok": wall <= TARGET_WALL_S,
                }
            )
    print(table(rows))
    worst = max(float(r["wall_s"]) for r in rows)
    path = write_json("sim", {"target_wall_s": TARGET_WALL_S, "worst_wall_s": worst, "runs": rows})
    print(f"worst {worst:.2f} s for {SIM_S:.0f} s of driving (target <= {TARGET_WALL_S} s); {path}")
    return 0 if worst <= TARGET_WALL_S else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
