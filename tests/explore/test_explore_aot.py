"""The explorer's kernels compiled ahead of time: the same answers as the JIT and the twins,
and a daemon with ``[explore]`` enabled that never imports numba.

The slow tests build both AOT modules (the SLAM core's and the explorer's) once per session
into a temporary directory (``python -m carslam.aot build --out DIR``) and point
``CARSLAM_AOT_DIR`` at it in subprocesses; the comparisons load the explorer's module file
directly, whichever backend this process uses.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from carslam import aot, jit
from carslam.explore import kernels

from .test_kernels import _plan_inputs

REPO = Path(__file__).resolve().parents[2]
MODULE = "carslam.explore.kernels"


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("NUMBA_DISABLE_JIT", None)
    env.pop(jit.ENV_BACKEND, None)
    env.pop(jit.ENV_AOT_DIR, None)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH", "")]))
    env.update(extra)
    return env


def test_explore_exports_match_the_kernels() -> None:
    """Every exported explorer kernel exists, under its exported name, with its arity."""
    spec = aot.EXPORTS[MODULE]
    assert spec.extension != aot.EXPORTS["carslam.mapping.kernels"].extension  # one --out DIR
    assert set(spec.kernels) == {"obstacle_distance", "geodesic", "hybrid_astar"}
    for name, export in spec.kernels.items():
        for a in export.args:
            jit.arg_check(a)
        k = getattr(kernels, name)
        func = getattr(k, "py_func", k)  # a plain function under NUMBA_DISABLE_JIT=1
        assert func.__name__ == name  # what the build exports and the backend looks up
        assert func.__code__.co_argcount == len(export.args), name


def test_every_explorer_kernel_python_calls_is_exported() -> None:
    defined = set(jit._MODULES[MODULE].functions)
    exported = set(aot.EXPORTS[MODULE].kernels)
    called: dict[str, str] = {}
    for path in sorted((REPO / "carslam").rglob("*.py")):
        if path.name == "kernels.py":
            continue
        text = path.read_text("utf-8")
        if "explore import kernels" not in text and "explore.kernels" not in text:
            continue
        for name in re.findall(r"\bkernels\.([A-Za-z_]\w*)\(", text):
            called.setdefault(name, str(path.relative_to(REPO)))
    assert {"obstacle_distance", "geodesic", "hybrid_astar"} <= set(called)
    missing = {n: where for n, where in called.items() if n in defined and n not in exported}
    assert not missing, f"explorer kernels called from Python but not exported: {missing}"


def test_the_callers_arguments_fit_the_exported_signatures() -> None:
    """The planner's and the costmap's calls (here: warm_up's, which uses their types) fit the
    exported types, so the AOT backend never hands them to a JIT twin."""
    spec = aot.EXPORTS[MODULE]
    seen: dict[str, list[tuple[Any, ...]]] = {}

    def recorder(name: str) -> Any:
        def call(*args: Any) -> Any:
            seen.setdefault(name, []).append(args)
            return getattr(kernels, name + "_py")(*args)

        return call

    saved = {n: getattr(kernels, n) for n in spec.kernels}
    try:
        for n in spec.kernels:
            setattr(kernels, n, recorder(n))
        kernels.warm_up()
        planner, cm, _ = _plan_inputs()
        assert planner.plan(cm, (0.8, 0.8, 0.0), (3.0, 0.8), max_expansions=200) is not None
    finally:
        for n, k in saved.items():
            setattr(kernels, n, k)
    assert set(seen) == set(spec.kernels)
    for name, calls in seen.items():
        checks = [jit.arg_check(a) for a in spec.kernels[name].args]
        for args in calls:
            bad = [i for i, (c, a) in enumerate(zip(checks, args)) if not c(a)]
            assert len(args) == len(checks) and not bad, (name, bad)


# -- slow: the built module ---------------------------------------------------------------------


@pytest.fixture(scope="session")
def aot_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("aot-explore")
    proc = subprocess.run(
        [sys.executable, "-m", "carslam.aot", "build", "--out", str(out)],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=REPO,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for spec in aot.EXPORTS.values():
        assert jit.extension_files(out, spec.extension), spec.extension
    return out


@pytest.fixture(scope="session")
def aot_module(aot_dir: Path) -> ModuleType:
    (path,) = jit.extension_files(aot_dir, aot.EXPORTS[MODULE].extension)
    ext = jit.load_extension(path, "carslam.explore")
    source = Path(str(kernels.__file__)).read_bytes()
    assert jit.read_stamp(ext) == jit.expected_stamp(MODULE, source)
    return ext


@pytest.mark.slow
def test_aot_explorer_kernels_equal_the_twins(aot_module: ModuleType) -> None:
    rng = np.random.default_rng(11)
    for _ in range(10):
        occ = rng.random((int(rng.integers(1, 40)), int(rng.integers(1, 40)))) < 0.05
        a, b = np.empty(occ.shape), np.empty(occ.shape)
        aot_module.obstacle_distance(occ, a)
        kernels.obstacle_distance_py(occ, b)
        np.testing.assert_array_equal(a, b)
        passable = rng.random((30, 25)) > 0.25
        passable[5, 5] = True
        na = aot_module.geodesic(passable, 5, 5, 64, a := np.empty(passable.shape))
        nb = kernels.geodesic_py(passable, 5, 5, 64, b := np.empty(passable.shape))
        assert na == nb
        np.testing.assert_array_equal(a, b)
    planner, cm, h = _plan_inputs()
    cfg = planner.cfg
    results = []
    for fn in (aot_module.hybrid_astar, kernels.hybrid_astar_py):
        rows, cols = cm.shape  # type: ignore[attr-defined]
        ky = math.ceil(rows * 0.05 / cfg.plan_cell_m) + 1
        kx = math.ceil(cols * 0.05 / cfg.plan_cell_m) + 1
        best = np.full((ky, kx, cfg.plan_yaw_bins), np.inf, dtype=np.float32)
        closed = np.zeros((ky, kx, cfg.plan_yaw_bins), dtype=np.uint8)
        n = 4000 * 4 + 1
        nodes, hf, hi = np.empty((n, 7)), np.empty(n), np.empty(n, dtype=np.int64)
        stats = np.zeros(2, dtype=np.int64)
        found = fn(
            cm.clearance_m, 0.0, 0.0, 0.05, h, planner.prim_sub, planner.prim_gear,  # type: ignore[attr-defined]
            planner.prim_cost, planner.axis, 0.8, 0.8, 0.0, 3.0, 0.8, 0.2,
            planner.required_m, planner.required_m, 0.5, cfg.plan_cell_m, cfg.plan_yaw_bins,
            cfg.plan_step_m, cfg.switch_penalty_m, 1.5, 4000, nodes, best, closed, hf, hi, stats,
        )  # fmt: skip
        assert found >= 0
        results.append((found, stats.copy(), nodes[: stats[1]].copy()))
    assert results[0][0] == results[1][0]
    np.testing.assert_array_equal(results[0][1], results[1][1])
    np.testing.assert_array_equal(results[0][2], results[1][2])


_DAEMON = """
import asyncio, json, sys, tempfile
from pathlib import Path
sys.path.insert(0, "tests/daemon")
from harness import Harness, make_config
from carslam.transport.client import explore_request

ROUTER = {"pub_endpoint": "tcp://127.0.0.1:*", "router_endpoint": "tcp://127.0.0.1:*"}


async def main():
    cfg = make_config(transport={**ROUTER, "teleop_enabled": True}, explore={"enabled": True})
    loop = asyncio.get_running_loop()
    with tempfile.TemporaryDirectory() as tmp:
        async with Harness(Path(tmp), config=cfg, serve=True) as h:
            router = h.daemon.server.endpoint
            ask = lambda action: explore_request(router, action, timeout_s=5)
            started = (await loop.run_in_executor(None, ask, "start")).accepted
            await asyncio.sleep(4.0)
            for _ in range(300):
                if h.daemon.stats()["explore"]["plans"] > 0:
                    break
                await asyncio.sleep(0.1)
            stats = h.daemon.stats()["explore"]
            await loop.run_in_executor(None, ask, "stop")
    # and a plan through the planner's own calls, in case the daemon's explorer did not plan
    # in time on a loaded machine
    import numpy as np
    from carslam.explore.config import ExploreConfig
    from carslam.explore.costmap import build_costmap
    from carslam.explore.planner import HybridAStar
    prob = np.zeros((60, 80), dtype=np.float32)
    prob[0, :] = prob[-1, :] = prob[:, 0] = prob[:, -1] = 1.0
    prob[:40, 40] = 1.0
    path = HybridAStar(ExploreConfig()).plan(
        build_costmap(prob, (0.0, 0.0), 0.05, 0.25), (0.8, 0.8, 0.0), (3.0, 0.8)
    )
    from carslam import jit
    from carslam.explore import kernels as k
    names = ("obstacle_distance", "geodesic", "hybrid_astar")
    print(json.dumps({
        "started": started, "daemon_plans": stats["plans"], "planned": path is not None,
        "backends": [jit.backend(m + ".kernels") for m in ("carslam.mapping", "carslam.explore")],
        "fallbacks": [getattr(k, n).fallback_calls for n in names],
        "numba_modules": [m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite")][:5],
    }))


asyncio.run(main())
"""


@pytest.mark.slow
def test_daemon_exploring_with_aot_kernels_imports_no_numba(aot_dir: Path) -> None:
    """A daemon with ``[explore]`` enabled (its explorer's kernels warmed up before READY,
    exploring) and a plan (the costmap, the distances, the hybrid A*) on the AOT kernels: no
    call falls back to a JIT twin, numba is never imported."""
    proc = subprocess.run(
        [sys.executable, "-c", _DAEMON],
        capture_output=True,
        text=True,
        env=_env(**{jit.ENV_AOT_DIR: str(aot_dir), jit.ENV_BACKEND: "aot"}),
        cwd=REPO,
        check=False,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["started"] and got["planned"], got
    assert got["backends"] == ["aot", "aot"], got
    assert got["fallbacks"] == [0, 0, 0], got
    assert got["numba_modules"] == [], got
