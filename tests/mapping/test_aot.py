"""The ahead-of-time kernels (carslam.aot, carslam.jit): same results as the JIT, staleness
detection, the GIL released, and no numba on the ``carslam map`` path.

The slow tests build the AOT module once per session into a temporary directory (``python -m
carslam.aot build --out DIR``, ~10-60 s) and point ``CARSLAM_AOT_DIR`` at it in subprocesses;
the in-process comparisons load that file directly, whichever backend this process uses.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from carslam import aot, jit
from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import TileMaps
from carslam.mapping.scanmatch import matcher_params, prepare_scan

from . import synth

REPO = Path(__file__).resolve().parents[2]
MODULE = "carslam.mapping.kernels"


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("NUMBA_DISABLE_JIT", None)
    env.pop(jit.ENV_BACKEND, None)
    env.pop(jit.ENV_AOT_DIR, None)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH", "")]))
    env.update(extra)
    return env


def _python(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=_env(**env),
        cwd=REPO,
        check=False,
    )


def _last_json(proc: subprocess.CompletedProcess[str]) -> Any:
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


# -- fast: the pieces ---------------------------------------------------------------------------


def test_arg_check_follows_numba_typing() -> None:
    c3 = jit.arg_check("float64[:, :, ::1]")
    a = np.zeros((2, 3, 4))
    assert c3(a)
    assert not c3(a.astype(np.float32))  # dtype
    assert not c3(a[0])  # ndim
    assert not c3(a[:, :, ::2])  # not C-contiguous
    ro = a.copy()
    ro.setflags(write=False)
    assert not c3(ro)  # numba types a read-only array differently
    assert not c3(a.tolist())
    assert jit.arg_check("float64[:, :]")(np.zeros((4, 4))[:, ::2])  # any layout
    i64, f64, b = jit.arg_check("int64"), jit.arg_check("float64"), jit.arg_check("boolean")
    assert i64(3) and i64(np.int64(3))
    assert not i64(True) and not i64(3.0) and not i64(np.int32(3))
    assert f64(1.5) and f64(np.float64(1.5))
    assert not f64(1) and not f64(np.float32(1.5))
    assert b(True) and b(np.bool_(False)) and not b(1)
    with pytest.raises(ValueError, match="unsupported"):
        jit.arg_check("complex128[:, :]x")


def test_stamp_pieces() -> None:
    assert jit.pack_version("0.56.4") == 56004
    assert jit.pack_version("1.24.2") == 1_024_002
    assert jit.pack_version("0.57.0rc1") == 57000
    assert jit.pack_version(None) == -1
    h = jit.hash63(b"abc")
    assert 0 <= h < 2**63 and h == jit.hash63(b"abc") != jit.hash63(b"abd")
    want = jit.expected_stamp(MODULE, b"source")
    assert len(want) == len(jit.STAMP_FIELDS) and want[0] == jit.AOT_FORMAT
    assert jit.stale_reason(want, want) is None
    edited = jit.expected_stamp(MODULE, b"source edited")
    assert jit.stale_reason(edited, want) == "built from a different kernels source"
    other = list(want)
    other[jit.STAMP_FIELDS.index("numpy")] += 1
    other[jit.STAMP_FIELDS.index("machine")] += 1
    why = jit.stale_reason(tuple(other), want)
    assert why is not None and "numpy" in why and "CPU" in why
    assert "format" in str(jit.stale_reason((99, *want[1:]), want))


def test_exports_match_the_kernels() -> None:
    """Every exported kernel the module defines has the exported arity."""
    spec = aot.EXPORTS[MODULE]
    for name, export in spec.kernels.items():
        for a in export.args:
            jit.arg_check(a)  # parseable by the run-time check
        if not hasattr(kernels, name):
            continue  # exported ahead of its kernel: the build skips it
        k = getattr(kernels, name)
        func = getattr(k, "py_func", k)  # a plain function under NUMBA_DISABLE_JIT=1
        assert func.__code__.co_argcount == len(export.args), name


def test_every_kernel_python_calls_is_exported() -> None:
    """A kernel called from Python code outside kernels.py but not exported would be
    JIT-compiled with the AOT backend, loading numba (~100 MB) after all."""
    defined = set(jit._MODULES[MODULE].functions)
    exported = set(aot.EXPORTS[MODULE].kernels)
    called: dict[str, str] = {}
    for path in sorted((REPO / "carslam").rglob("*.py")):
        if path.name == "kernels.py":
            continue
        for name in re.findall(r"\bkernels\.([A-Za-z_]\w*)\(", path.read_text("utf-8")):
            called.setdefault(name, str(path.relative_to(REPO)))
    assert called, "no kernel calls found: the pattern is stale"
    missing = {n: where for n, where in called.items() if n in defined and n not in exported}
    assert not missing, f"kernels called from Python but not in carslam.aot.EXPORTS: {missing}"


def test_dist_version_without_importlib_metadata() -> None:
    from importlib import metadata

    for name in ("numba", "numpy"):
        assert jit.dist_version(name) == metadata.version(name)
    assert jit.dist_version("no_such_package_here") is None


def test_bad_backend_value_is_named() -> None:
    proc = _python("import carslam.mapping.kernels", **{jit.ENV_BACKEND: "fast"})
    assert proc.returncode != 0
    assert "CARSLAM_KERNELS='fast'" in proc.stderr and "auto, jit, aot" in proc.stderr


def test_forced_jit_and_disabled_jit() -> None:
    code = (
        "import json, sys, carslam.mapping.kernels as k; "
        "print(json.dumps([k.BACKEND, 'numba' in sys.modules]))"
    )
    assert _last_json(_python(code, **{jit.ENV_BACKEND: "jit"})) == ["jit", True]
    assert _last_json(_python(code, NUMBA_DISABLE_JIT="1"))[0] == "python"


@pytest.mark.filterwarnings("ignore:.*pycc.*")
def test_pycc_flags_carry_the_jit_options() -> None:
    import numba.pycc.compiler as pycc_compiler

    base = pycc_compiler.Flags
    with aot.jit_flags_for_pycc(pycc_compiler) as cls:
        assert pycc_compiler.Flags is cls
        flags = pycc_compiler.Flags()
        assert flags.release_gil is True and flags.error_model == "numpy"
    assert pycc_compiler.Flags is base
    assert base().release_gil is False  # pycc's default: the GIL held


# -- slow: with a build -------------------------------------------------------------------------


@pytest.fixture(scope="session")
def aot_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("aot")
    proc = subprocess.run(
        [sys.executable, "-m", "carslam.aot", "build", "--out", str(out)],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=REPO,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "built" in proc.stdout
    assert jit.extension_files(out, aot.EXPORTS[MODULE].extension)
    assert not list(out.glob(".aot-*")) and not list(out.glob(".*.new"))  # no leftovers
    return out


@pytest.fixture(scope="session")
def aot_module(aot_dir: Path) -> ModuleType:
    (path,) = jit.extension_files(aot_dir, aot.EXPORTS[MODULE].extension)
    ext = jit.load_extension(path, "carslam.mapping")
    source = Path(str(kernels.__file__)).read_bytes()
    assert jit.read_stamp(ext) == jit.expected_stamp(MODULE, source)
    return ext


def _jit(name: str) -> Any:
    """The JIT (or plain-Python) version of a kernel, whichever backend this process uses."""
    k = getattr(kernels, name)
    return k.jit if isinstance(k, jit.AotKernel) else k


def _maps(n_particles: int, tile_cells: int, seed: int) -> tuple[SlamConfig, TileMaps, Any]:
    rng = np.random.default_rng(seed)
    cfg = SlamConfig(tile_cells=tile_cells, match_beam_skip=1)
    maps = TileMaps(n_particles, cfg.resolution_m, cfg.tile_cells, capacity=4)
    segs = synth.room_segments()
    truth = synth.drive(5, turn_rad=0.07)
    maps.ensure_covers(-5, -4, 5, 4, 1.0)
    for k in range(5):
        scan = synth.make_scan(segs, truth[k], n_bins=140, noise_m=0.01, max_range=6.0, rng=rng)
        prep = prepare_scan(scan, cfg)
        poses = truth[k] + rng.normal(0.0, [0.02, 0.02, 0.01], (n_particles, 3))
        maps.integrate(np.ascontiguousarray(poses), prep.origin, prep.ends, prep.is_hit)
    return cfg, maps, (segs, truth)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aot_equals_jit_on_random_inputs(aot_module: ModuleType, seed: int) -> None:
    """Bit-identical results: map update, scan match, likelihood, resampling."""
    rng = np.random.default_rng(100 + seed)
    tile_cells = (8, 16, 32)[seed]
    cfg, maps, (segs, truth) = _maps(4, tile_cells, seed)
    params = matcher_params(cfg)
    scan = synth.make_scan(segs, truth[4], n_bins=120, noise_m=0.01, max_range=6.0, rng=rng)
    prep = prepare_scan(scan, cfg)
    starts = truth[4] + rng.normal(0.0, [0.05, 0.05, 0.03], (4, 3))
    starts[3] = [40.0, 40.0, 0.0]  # far outside the map
    results = []
    for fn in (aot_module.match_particles, _jit("match_particles")):
        out = (np.zeros((4, 3)), np.zeros((4, 3, 3)), np.zeros(4), np.zeros(4, dtype=np.int64))
        fn(maps.tiles, maps.tables, maps.tx0, maps.ty0, maps.shift, 0, 4, starts,
           prep.points, prep.dirs, params, *out)  # fmt: skip
        results.append(out)
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)
    for p in range(4):
        args = (maps.tiles, maps.tables[p], maps.tx0, maps.ty0, maps.shift, starts[p].copy(),
                prep.points, prep.dirs, params)  # fmt: skip
        assert aot_module.pose_loglik(*args) == _jit("pose_loglik")(*args)
    if hasattr(aot_module, "capture_search"):  # the loop-closure search, where it exists
        for p in range(2):
            pair = []
            for fn in (aot_module.capture_search, _jit("capture_search")):
                out_pose = np.zeros(3)
                lik = fn(maps.tiles, maps.tables[p], maps.tx0, maps.ty0, maps.shift,
                         starts[p].copy(), prep.points, prep.dirs, params, 0.2, 0.1, 0.05,
                         0.025, out_pose)  # fmt: skip
                pair.append((lik, out_pose.tolist()))
            assert pair[0] == pair[1]
    # the map update, from the same state, into two copies (the pool must grow: capacity 2)
    grids = []
    poses = np.ascontiguousarray(truth[4] + rng.normal(0.0, [0.02, 0.02, 0.01], (3, 3)))
    for fn in (aot_module.integrate_scans, _jit("integrate_scans")):
        _, m, _ = _maps(3, tile_cells, seed)
        p = 0
        while p < 3:
            p = fn(m.tiles, m.refcount, m.free_stack, m.free_top, m.tables, m.tx0, m.ty0,
                   m.shift, m.res, poses, prep.origin, prep.ends, prep.is_hit, p)  # fmt: skip
            if p < 3:
                m.grow_pool(64)
        grids.append(m)
    a, b = grids
    np.testing.assert_array_equal(a.tables, b.tables)
    np.testing.assert_array_equal(a.refcount, b.refcount)
    np.testing.assert_array_equal(a.free_top, b.free_top)
    np.testing.assert_array_equal(a.tiles[: a.tiles_in_use], b.tiles[: b.tiles_in_use])
    for size in (1, 3, 50):
        w = rng.random(size) ** 2
        w /= w.sum()
        for n_out in (1, 7, 100):
            u0 = float(rng.random())
            got = aot_module.low_variance_indices(w, n_out, u0)
            assert got.dtype == np.int64 and got.flags.c_contiguous
            np.testing.assert_array_equal(got, _jit("low_variance_indices")(w, n_out, u0))
            np.testing.assert_array_equal(got, kernels.low_variance_indices_py(w, n_out, u0))


@pytest.mark.slow
def test_aot_releases_the_gil(aot_module: ModuleType) -> None:
    """Two threads inside the AOT match kernel at once: while one long call runs in a worker
    thread, the main thread completes short calls of the same kernel.  (With the GIL held,
    as pycc's own flags would have it, the main thread could not run at all meanwhile.)"""
    cfg, maps, (segs, truth) = _maps(1, 16, 0)
    params = matcher_params(cfg)
    prep = prepare_scan(synth.make_scan(segs, truth[4], n_bins=360, max_range=6.0), cfg)

    def call(n: int) -> float:
        tables = np.ascontiguousarray(np.repeat(maps.tables, n, axis=0))
        starts = np.ascontiguousarray(np.repeat(truth[4][None, :] + 0.03, n, axis=0))
        out = (np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros(n), np.zeros(n, dtype=np.int64))
        t0 = time.perf_counter()
        aot_module.match_particles(maps.tiles, tables, maps.tx0, maps.ty0, maps.shift, 0, n,
                                   starts, prep.points, prep.dirs, params, *out)  # fmt: skip
        return time.perf_counter() - t0

    per_particle = call(20) / 20
    n_long = max(20, int(1.5 / max(per_particle, 1e-7)))
    window: dict[str, float] = {}

    def worker() -> None:
        window["start"] = time.perf_counter()
        window["length"] = call(n_long)
        window["end"] = time.perf_counter()

    thread = threading.Thread(target=worker)
    thread.start()
    done = []
    while thread.is_alive():
        call(1)
        done.append(time.perf_counter())
    thread.join()
    assert window["length"] > 0.5
    lo, hi = window["start"] + 0.2 * window["length"], window["end"] - 0.2 * window["length"]
    inside = [t for t in done if lo < t < hi]
    assert len(inside) >= 5, (len(done), len(inside), window)


_STALE = """
import json, logging, sys
logging.basicConfig(level=logging.WARNING)
import carslam.jit as j
real = j.expected_stamp
j.expected_stamp = lambda name, source: real(name, source + b"# an edit\\n")
import numpy as np
import carslam.mapping.kernels as k
w = np.array([0.5, 0.5])
print(json.dumps([k.BACKEND, "numba" in sys.modules, k.low_variance_indices(w, 2, 0.5).tolist(),
                  j.backend_info("carslam.mapping.kernels")["reason"]]))
"""


@pytest.mark.slow
def test_changed_source_falls_back_to_jit_with_a_warning(aot_dir: Path) -> None:
    """A module built from another kernels.py (here: the expected hash is that of an edited
    source) is ignored: one warning, the JIT, the right results."""
    proc = _python(_STALE, **{jit.ENV_AOT_DIR: str(aot_dir)})
    backend, has_numba, got, reason = _last_json(proc)
    assert backend == "jit" and has_numba and got == [0, 1]
    assert "different kernels source" in reason and str(aot_dir) in reason
    warnings = [ln for ln in proc.stderr.splitlines() if "ignoring the AOT kernels" in ln]
    assert len(warnings) == 1 and "python -m carslam.aot build" in warnings[0]
    # CARSLAM_KERNELS=aot turns the same situation into an error that says why
    strict = _python(_STALE, **{jit.ENV_AOT_DIR: str(aot_dir), jit.ENV_BACKEND: "aot"})
    assert strict.returncode != 0 and "no usable AOT module" in strict.stderr


@pytest.mark.slow
def test_damaged_module_is_not_loaded(aot_dir: Path, tmp_path: Path) -> None:
    (path,) = jit.extension_files(aot_dir, aot.EXPORTS[MODULE].extension)
    (tmp_path / path.name).write_bytes(b"\x7fELF not really")
    code = "import json, carslam.jit as j, carslam.mapping.kernels as k; " + (
        "print(json.dumps(j.backend_info('carslam.mapping.kernels')))"
    )
    info = _last_json(_python(code, **{jit.ENV_AOT_DIR: str(tmp_path)}))
    assert str(tmp_path) in info["reason"] and "cannot load" in info["reason"]
    assert info["path"] != str(tmp_path / path.name)


def _write_carmen(path: Path, n_scans: int) -> None:
    """A FLASER log of a drive through the synthetic room (181 beams, 180 deg fan)."""
    segs = synth.room_segments()
    truth = synth.drive(n_scans, turn_rad=0.04)
    angles = np.radians(np.arange(181) - 90.0)
    lines = []
    for k, (x, y, yaw) in enumerate(truth):
        r = synth.cast(segs, float(x), float(y), angles + float(yaw), 7.9)
        r = np.where(np.isfinite(r), r, 81.83)
        ranges = " ".join(f"{v:.3f}" for v in r)
        pose = f"{x:.4f} {y:.4f} {yaw:.5f}"
        t = 1000.0 + 0.2 * k
        lines.append(f"FLASER 181 {ranges} {pose} {pose} {t:.6f} nohost {t:.6f}\n")
    path.write_text("".join(lines), encoding="utf-8")
    assert not math.isnan(float(truth[-1][0]))


_MAP = """
import json, sys
from carslam.cli import main
rc = main(["map", sys.argv[1], "--out", sys.argv[2], "--no-progress"])
mods = [m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite")]
print(json.dumps({"rc": rc, "numba": "numba" in sys.modules, "numba_modules": mods[:5]}))
"""


@pytest.mark.slow
def test_map_with_aot_imports_no_numba_and_equals_jit(aot_dir: Path, tmp_path: Path) -> None:
    log = tmp_path / "room.clf"
    _write_carmen(log, 40)
    outs = {}
    for backend in ("aot", "jit"):
        out = tmp_path / backend
        proc = subprocess.run(
            [sys.executable, "-c", _MAP, str(log), str(out)],
            capture_output=True,
            text=True,
            env=_env(**{jit.ENV_AOT_DIR: str(aot_dir), jit.ENV_BACKEND: backend}),
            cwd=REPO,
            check=False,
        )
        result = _last_json(proc)
        assert result["rc"] == 0
        stats = json.loads((out / "stats.json").read_text())
        assert stats["kernel_backend"] == backend
        assert stats["processed_scans"] > 10
        if backend == "aot":
            assert result["numba_modules"] == [] and not result["numba"]
        else:
            assert result["numba"]
        outs[backend] = out
    for name in ("trajectory.csv", "online.csv", "map.pgm"):
        assert (outs["aot"] / name).read_bytes() == (outs["jit"] / name).read_bytes(), name


def test_numba_range_of_the_build_is_pinned() -> None:
    import tomllib

    for ok in ("0.56.4", "0.57.1", "0.68.1"):
        aot.check_numba_version(ok)
    for bad in ("0.56.3", "0.69.0", "1.0.0", None):
        with pytest.raises(aot.BuildError, match=r"outside the range .*>=0\.56\.4, <0\.69"):
            aot.check_numba_version(bad)
    project = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
    low, high = aot.TESTED_NUMBA
    assert f"numba>={low},<{high}" in project["project"]["dependencies"]
