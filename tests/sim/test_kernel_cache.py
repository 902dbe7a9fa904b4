"""numba's cache serves the simulator's kernels to the next process: no recompilation at start.

Two fresh interpreters share a temporary ``NUMBA_CACHE_DIR``: the first compiles and stores
every kernel, the second must load every one of them (hits) and compile none (0 misses).  Each
process also runs a short simulation after :func:`warm_up` and checks that no kernel got a new
signature then -- a compile in the middle of a real-time run is what warm-up exists to prevent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

SCRIPT = """
import json
from carslam.sim import kernels
from carslam.sim.drives import load_drive
from carslam.sim.effects import make_effect
from carslam.sim.model import CarModel
from carslam.sim.runner import run_offline
from carslam.sim.world import load_world

kernels.warm_up()
compiled = {name: list(getattr(kernels, name).signatures) for name in kernels.KERNELS}
model = CarModel.from_profile(
    "noisy", [make_effect("motion_skew"), make_effect("lidar_range_dropout")]
)
run_offline(load_world("office"), model, load_drive("office"), duration_s=2.0, progress=False)
later = {name: list(getattr(kernels, name).signatures) for name in kernels.KERNELS}
stats = {}
for name in kernels.KERNELS:
    s = getattr(kernels, name).stats
    stats[name] = {
        "hits": sum(s.cache_hits.values()),
        "misses": sum(s.cache_misses.values()),
        "new_after_warm_up": len(later[name]) - len(compiled[name]),
    }
print(json.dumps(stats))
"""


def _run(cache_dir: Path) -> dict[str, dict[str, int]]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    env.pop("NUMBA_DISABLE_JIT", None)
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    stats: dict[str, dict[str, int]] = json.loads(out.stdout.strip().splitlines()[-1])
    return stats


@pytest.mark.slow
def test_a_second_process_loads_every_kernel_from_the_cache(tmp_path: Path) -> None:
    first = _run(tmp_path)
    second = _run(tmp_path)
    for name, s in first.items():
        assert s["misses"] >= 1, f"{name}: the first process should compile it"
        assert s["new_after_warm_up"] == 0, f"{name}: compiled again after warm_up()"
    for name, s in second.items():
        assert s["misses"] == 0, f"{name}: recompiled in the second process ({s})"
        assert s["hits"] >= 1, f"{name}: not loaded from the cache ({s})"
        assert s["new_after_warm_up"] == 0, f"{name}: compiled again after warm_up()"
    assert list(tmp_path.rglob("*.nbi")), "nothing was written to NUMBA_CACHE_DIR"
