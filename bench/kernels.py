"""The scan matcher's kernels against those of another revision, call by call (an A/B).

``python -m bench kernels [--against REV] [--scans N] [--rounds R]``

Records calls of ``match_particles`` (every 100th) and ``capture_search`` (every 40th) made
while ``carslam map`` maps the first N scans of the Intel log (30 particles, seed 0; the
consistency check's calls included), then times each recorded call with this tree's
``carslam/mapping/kernels.py`` and with REV's (``git show REV:carslam/mapping/kernels.py``),
both JIT-compiled from a copy, the same call of the two back to back (which goes first
alternates), R times.  The machine's load only adds time, so the table gives the sum over the
calls of each call's fastest time (and of the medians) and the ratio to REV; the outputs of
the two must be byte-identical (else exit status 1).  Writes ``bench/results/kernels.json``.

Each recorded call keeps only the tiles its grids use (renumbered), so that a few dozen calls
fit in memory; the kernels' results do not depend on where a tile is in the pool.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from bench._report import table, write_json

REPO = Path(__file__).resolve().parents[1]
KERNELS = Path("carslam/mapping/kernels.py")
#: record every n-th call of these kernels
EVERY = {"match_particles": 100, "capture_search": 40}
#: the output arguments of the recorded calls (zeroed before each timed call)
OUTPUTS = {"match_particles": (11, 12, 13, 14), "capture_search": (13,)}


def _compact(name: str, args: tuple[Any, ...]) -> tuple[Any, ...]:
    """A copy of the call's arguments with only the tiles its grids refer to."""
    a = [np.array(v, copy=True) if isinstance(v, np.ndarray) else v for v in args]
    if name == "match_particles":
        lo, hi = a[5], a[6]
        tables = a[1][lo:hi]
        a[5], a[6] = 0, hi - lo
        a[7] = np.ascontiguousarray(a[7][lo:hi])
        for i in OUTPUTS[name]:
            a[i] = np.ascontiguousarray(a[i][lo:hi])
    else:
        tables = a[1]
    used = np.unique(tables[tables >= 0])
    remap = np.full(a[0].shape[0], -1, dtype=np.int32)
    remap[used] = np.arange(used.size, dtype=np.int32)
    a[0] = np.ascontiguousarray(a[0][used])
    a[1] = np.ascontiguousarray(np.where(tables >= 0, remap[np.maximum(tables, 0)], -1), np.int32)
    return tuple(a)


def record(scans: int) -> dict[str, list[tuple[Any, ...]]]:
    """The recorded calls of a ``carslam map`` run on the first ``scans`` scans of Intel."""
    from carslam.config import build, section_class
    from carslam.datasets import dataset_files
    from carslam.io.inputs import open_input
    from carslam.mapping import kernels
    from carslam.mapping.offline import run_map, slam_config_with

    calls: dict[str, list[tuple[Any, ...]]] = {name: [] for name in EVERY}
    count = dict.fromkeys(EVERY, 0)
    originals = {name: getattr(kernels, name) for name in EVERY}

    def recorder(name: str) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            count[name] += 1
            if count[name] % EVERY[name] == 0:
                calls[name].append(_compact(name, args))
            return originals[name](*args)

        return call

    slam = slam_config_with(build(section_class("slam"), {}, "slam"), particles=30)
    log, _ = dataset_files("intel")
    try:
        for name in EVERY:
            setattr(kernels, name, recorder(name))
        with tempfile.TemporaryDirectory(prefix="carslam-bench-kernels-") as tmp:
            run_map(
                open_input(log), Path(tmp) / "map", slam, seed=0, max_scans=scans, progress=False
            )
    finally:
        for name, func in originals.items():
            setattr(kernels, name, func)
    return calls


def load_copy(label: str, source: str, directory: Path) -> ModuleType:
    """``source`` (a kernels.py) imported as its own module, JIT-compiled (numba caches in
    ``directory``)."""
    path = directory / f"_bench_kernels_{label}.py"
    path.write_text(source, encoding="utf-8")
    name = f"carslam.mapping._bench_kernels_{label}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def run_call(module: ModuleType, name: str, args: tuple[Any, ...]) -> tuple[bytes, ...]:
    """One call of kernel ``name`` on fresh outputs; its results as bytes."""
    a = list(args)
    for i in OUTPUTS[name]:
        a[i] = np.zeros_like(a[i])
    result = getattr(module, name)(*a)
    return (np.asarray(result).tobytes(), *(a[i].tobytes() for i in OUTPUTS[name]))


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench kernels", description=__doc__)
    parser.add_argument(
        "--against",
        default="HEAD",
        metavar="REV",
        help="the git revision whose kernels.py is the reference (HEAD)",
    )
    parser.add_argument("--scans", type=int, default=1500, help="Intel scans mapped (1500)")
    parser.add_argument("--rounds", type=int, default=21, help="timings of each call (21)")
    args = parser.parse_args(argv)
    try:
        theirs = subprocess.run(
            ["git", "show", f"{args.against}:{KERNELS.as_posix()}"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"bench kernels: cannot read {KERNELS} at {args.against}: {exc}", file=sys.stderr)
        return 2
    ours = (REPO / KERNELS).read_text(encoding="utf-8")
    calls = record(args.scans)
    items = [(name, a) for name in EVERY for a in calls[name]]
    with tempfile.TemporaryDirectory(prefix="carslam-bench-kernels-") as tmp:
        modules = {
            args.against: load_copy("ref", theirs, Path(tmp)),
            "this tree": load_copy("new", ours, Path(tmp)),
        }
        labels = list(modules)
        identical = {name: True for name in EVERY}
        for name, a in items:  # compiles both, and compares their outputs
            got = [run_call(modules[label], name, a) for label in labels]
            identical[name] &= got[0] == got[1]
        times = {label: np.zeros((len(items), args.rounds)) for label in labels}
        for r in range(args.rounds):
            for i, (name, a) in enumerate(items):
                for label in labels if (r + i) % 2 == 0 else labels[::-1]:
                    t0 = time.perf_counter()
                    run_call(modules[label], name, a)
                    times[label][i, r] = time.perf_counter() - t0
    kinds = np.array([name for name, _ in items])
    rows = []
    for name in EVERY:
        sel = kinds == name
        best = {label: float(times[label][sel].min(axis=1).sum()) for label in labels}
        for label in labels:
            rows.append(
                {
                    "kernel": name,
                    "kernels.py": label,
                    "calls": int(sel.sum()),
                    "sum_min_ms": 1e3 * best[label],
                    "sum_median_ms": 1e3 * float(np.median(times[label][sel], axis=1).sum()),
                    "ratio_min": best[label] / best[labels[0]] if best[labels[0]] > 0 else 0.0,
                    "identical": identical[name],
                }
            )
    print(table(rows))
    path = write_json(
        "kernels",
        {"against": args.against, "scans": args.scans, "rounds": args.rounds, "rows": rows},
    )
    print(f"wrote {path}")
    return 0 if all(identical.values()) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
