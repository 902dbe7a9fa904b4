"""Ahead-of-time build of the kernels: extension modules that need no numba at run time.

``python -m carslam.aot build [--out DIR] [--module NAME]`` compiles the exported kernels of
each kernel module in :data:`EXPORTS` (``carslam.mapping.kernels`` into
``_kernels_aot.<python-abi>.so``, ``carslam.explore.kernels`` into
``_explore_kernels_aot.<python-abi>.so``: the kernels Python code calls, with the exact
signatures the filter and the explorer call them with) with numba's ``pycc``, by default next
to each ``kernels.py`` (a build artifact, not in git) or all into ``$CARSLAM_AOT_DIR``.
:func:`carslam.jit.kernel` then takes the kernels from that module when its stamp matches
(kernels source hash, signatures, numba/numpy versions, CPU model), so that neither numba nor
LLVM is loaded (what that saves: docs/slam.md, **Memory**).
``python -m carslam.aot status`` says which backend the kernels would use and why.

Same code as the JIT.  The helper kernels are compiled into the exported ones exactly as the
JIT does (they are the same numba dispatchers), for the host CPU (``NUMBA_CPU_NAME`` if set, as
for the JIT), with the flags of :data:`carslam.jit.JIT_OPTIONS`: pycc builds its own compiler
flags (``numba.pycc.compiler._cull_exports`` calls ``Flags()``), so during the build that name
is bound to a subclass that sets ``error_model`` and ``release_gil`` (``nogil``) from
``JIT_OPTIONS``; the CPython wrapper then releases the GIL around the call
(``numba/core/callwrapper.py``) and the filter's kernel threads overlap, as with the JIT.  The
build checks that the module loads, passes its stamp and runs without numba in a fresh
interpreter before it replaces the old one (an atomic rename: a running process keeps its
mapping).

Needs a C compiler and the Python headers (Debian: gcc, python3-dev; ``g++`` too for numba >=
0.60, whose runtime is C++).  Exit status: 0 built (or already fresh with ``--if-needed``), 1
the build failed (the message says why; the JIT keeps working), 2 bad usage.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import shlex
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from carslam.errors import CarslamError
from carslam.mapping import signatures

DEFAULT_MODULE = "carslam.mapping.kernels"
#: environment: the command that starts a fresh interpreter for the build's check
ENV_AOT_PYTHON = "CARSLAM_AOT_PYTHON"

#: the exported kernels and their numba signatures (declared beside the kernels)
EXPORTS = signatures.EXPORTS


class BuildError(CarslamError, RuntimeError):
    """The AOT module could not be built (the JIT path keeps working)."""


#: the numba releases the AOT build (numba.pycc) is tested with: [low, high); the same range
#: as pyproject.toml's dependency.  pycc is deprecated: a numba outside it is not built with
TESTED_NUMBA = ("0.56.4", "0.69")


def check_numba_version(version: str | None) -> None:
    """Refuse (BuildError naming the range) a numba outside :data:`TESTED_NUMBA`."""
    from carslam.jit import pack_version

    low, high = TESTED_NUMBA
    got = pack_version(version)
    if got < 0 or not pack_version(low) <= got < pack_version(high):
        raise BuildError(
            f"numba {version or '(not installed)'} is outside the range the AOT build is tested"
            f" with (>={low}, <{high}); the kernels stay JIT-compiled"
        )


def default_out_dir(module_file: str | Path) -> Path:
    """``$CARSLAM_AOT_DIR`` if set, else the directory of the kernels' source."""
    from carslam.jit import ENV_AOT_DIR

    env = os.environ.get(ENV_AOT_DIR, "").strip()
    return Path(env).expanduser() if env else Path(module_file).resolve().parent


def _stamp_function(stamp: Sequence[int]) -> Any:
    """``aot_stamp(k) -> int64``: field k of the stamp (-1 past the end), as plain code."""
    lines = ["def aot_stamp(k):"]
    for i, value in enumerate(stamp):
        lines += [f"    if k == {i}:", f"        return {int(value)}"]
    lines.append("    return -1")
    scope: dict[str, Any] = {}
    exec(compile("\n".join(lines) + "\n", "<carslam.aot stamp>", "exec"), scope)
    return scope["aot_stamp"]


@contextlib.contextmanager
def jit_flags_for_pycc(compiler_module: Any) -> Iterator[type]:
    """Bind ``Flags`` in numba's pycc compiler to a subclass carrying ``JIT_OPTIONS``.

    pycc's ``_cull_exports`` builds the flags of the exported functions with a bare
    ``Flags()`` (the python error model, the GIL held); this makes them the JIT's.
    """
    from carslam.jit import JIT_OPTIONS

    base = getattr(compiler_module, "Flags", None)
    if base is None:
        raise BuildError(f"{compiler_module.__name__} has no Flags: unsupported numba version")
    probe = base()
    for attr in ("release_gil", "error_model"):
        if not hasattr(probe, attr):
            raise BuildError(f"numba's compiler Flags has no {attr!r}: unsupported numba version")

    class JitOptionFlags(base):  # type: ignore[misc,valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.release_gil = bool(JIT_OPTIONS.get("nogil", False))
            self.error_model = str(JIT_OPTIONS.get("error_model", "python"))

    compiler_module.Flags = JitOptionFlags
    try:
        yield JitOptionFlags
    finally:
        compiler_module.Flags = base


_VERIFY = """
import json, os, sys
import numpy as np
import {module} as k
from carslam import jit
info = jit.backend_info({module!r})
{smoke}
print(json.dumps({{"info": info, "numba": "numba" in sys.modules, "ok": bool(ok)}}))
"""
#: per kernel module: code that calls one of its AOT kernels and sets ``ok`` (the build's check)
_SMOKE = {
    "carslam.mapping.kernels": "\n".join(
        [
            "w = np.array([0.25, 0.75])",
            "ok = list(k.low_variance_indices(w, 4, 0.5)) == [0, 1, 1, 1]",
        ]
    ),
    "carslam.explore.kernels": "\n".join(
        [
            "occ = np.zeros((2, 2), dtype=np.bool_)",
            "occ[0, 0] = True",
            "out = np.empty((2, 2))",
            "k.obstacle_distance(occ, out)",
            "ok = out.tolist() == [[0.0, 1.0], [1.0, 2.0 ** 0.5]]",
        ]
    ),
}


def verify(module_name: str, out_dir: Path) -> dict[str, Any]:
    """Import ``module_name`` in a fresh interpreter with only ``out_dir`` searched and
    ``CARSLAM_KERNELS=aot``; the result must say: AOT, the module in ``out_dir``, no numba."""
    import subprocess

    from carslam.jit import ENV_AOT_DIR, ENV_BACKEND

    env = dict(os.environ)
    env[ENV_AOT_DIR] = str(out_dir)
    env[ENV_BACKEND] = "aot"
    env.pop("NUMBA_DISABLE_JIT", None)
    smoke = _SMOKE.get(module_name, "ok = True")
    code = _VERIFY.format(module=module_name, smoke=smoke)
    # $CARSLAM_AOT_PYTHON: how to start this interpreter again where it cannot exec itself
    # (under qemu-arm without binfmt_misc: "qemu-arm-static /rootfs/usr/bin/python3.11")
    python = shlex.split(os.environ.get(ENV_AOT_PYTHON, "")) or [sys.executable]
    proc = subprocess.run(
        [*python, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-8:])
        raise BuildError(f"the built module does not load in a fresh interpreter:\n{tail}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    if result["info"]["backend"] != "aot" or result["numba"] or not result["ok"]:
        raise BuildError(f"the built module does not stand in for the JIT: {result}")
    return result


def build(
    module_name: str = DEFAULT_MODULE, out_dir: str | Path | None = None, *, verbose: bool = False
) -> Path:
    """Build the AOT module of ``module_name`` into ``out_dir``; returns its path.

    Must run in a process that has not imported the kernels with the AOT backend (the CLI is
    one): the exported functions are compiled from the module's numba dispatchers.
    """
    import tempfile

    from carslam import jit

    if module_name not in EXPORTS:
        raise BuildError(f"{module_name} has no AOT exports (known: {', '.join(EXPORTS)})")
    if jit.jit_disabled():
        raise BuildError("NUMBA_DISABLE_JIT is set: nothing can be compiled")
    os.environ[jit.ENV_BACKEND] = "jit"
    module = importlib.import_module(module_name)
    if jit.backend(module_name) != "jit":
        raise BuildError(
            f"{module_name} was already imported with the {jit.backend(module_name)} backend;"
            " build in a fresh process (python -m carslam.aot build)"
        )
    check_numba_version(jit.dist_version("numba"))
    try:
        import numba

        # pycc is "pending deprecation" since numba 0.57: its warning is left visible, so that
        # the release that removes pycc is seen coming (TESTED_NUMBA bounds the builds)
        import numba.pycc.compiler as pycc_compiler
        from numba.pycc import CC
    except ImportError as exc:
        raise BuildError(f"numba's ahead-of-time compiler is not available: {exc}") from exc
    spec = EXPORTS[module_name]
    src = Path(str(module.__file__))
    stamp = jit.expected_stamp(module_name, src.read_bytes())
    out = Path(out_dir).expanduser() if out_dir is not None else default_out_dir(src)
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp_ctx = tempfile.TemporaryDirectory(prefix=".aot-build-", dir=out)
    except OSError as exc:
        raise BuildError(f"cannot write into {out}: {exc}") from exc
    with tmp_ctx as tmp:
        cc = CC(spec.extension, source_module=module)
        cc.output_dir = tmp
        cc.target_cpu = getattr(numba.config, "CPU_NAME", None) or "host"
        cc.verbose = verbose
        for name, export in spec.kernels.items():
            if not hasattr(module, name):
                print(f"carslam.aot: note: {module_name} defines no {name}; not exported")
                continue
            py_func = getattr(getattr(module, name), "py_func", None)
            if py_func is None:
                raise BuildError(f"{module_name}.{name} is not a numba kernel (EXPORTS is stale)")
            cc.export(name, export.signature())(py_func)
        cc.export("aot_stamp", "int64(int64)")(_stamp_function(stamp))
        try:
            with jit_flags_for_pycc(pycc_compiler):
                cc.compile()
        except BuildError:
            raise
        except Exception as exc:  # numba typing errors, distutils CompileError/LinkError, ...
            raise BuildError(f"pycc failed: {type(exc).__name__}: {exc}") from exc
        built = Path(tmp) / cc.output_file
        if not built.is_file():
            raise BuildError(f"pycc reported success but wrote no {built.name}")
        staged = out / f".{cc.output_file}.new"
        os.replace(built, staged)
    try:
        verify_dir = Path(tempfile.mkdtemp(prefix=".aot-verify-", dir=out))
        try:
            os.link(staged, verify_dir / cc.output_file)
        except OSError:
            import shutil

            shutil.copy2(staged, verify_dir / cc.output_file)
        try:
            verify(module_name, verify_dir)
        finally:
            for p in verify_dir.iterdir():
                p.unlink()
            verify_dir.rmdir()
        final = out / cc.output_file
        os.replace(staged, final)
    finally:
        with contextlib.suppress(FileNotFoundError):
            staged.unlink()
    return final


def status(module_name: str = DEFAULT_MODULE) -> dict[str, Any]:
    """Which backend importing ``module_name`` gives here, and why (imports it)."""
    from carslam import jit

    importlib.import_module(module_name)
    return jit.backend_info(module_name)


def _fresh(module_name: str) -> dict[str, Any]:
    """``status`` in a fresh interpreter (this one may have imported the kernels already)."""
    import subprocess

    code = f"import json, carslam.aot as a; print(json.dumps(a.status({module_name!r})))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return {"backend": "unknown", "reason": proc.stderr.strip().splitlines()[-1:]}
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m carslam.aot",
        description="Build the SLAM kernels ahead of time (numba pycc), or show which backend "
        "the kernels use.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="compile the AOT kernel module")
    b.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="output directory (default: $CARSLAM_AOT_DIR, else next to the kernels' source)",
    )
    b.add_argument(
        "--if-needed", action="store_true", help="do nothing if a fresh module is already found"
    )
    b.add_argument("--verbose", action="store_true", help="show the compiler's commands")
    b.add_argument(
        "--module",
        action="append",
        choices=sorted(EXPORTS),
        help="build only this kernel module (repeatable; default: all of them)",
    )
    s = sub.add_parser("status", help="print the backend the kernels would use, and why")
    s.add_argument("--module", action="append", choices=sorted(EXPORTS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    modules = args.module or list(EXPORTS)
    if args.command == "status":
        infos = {name: status(name) for name in modules}
        print(json.dumps(infos, indent=2))
        return 0
    rc = 0
    for name in modules:
        if args.if_needed and args.out is None:
            current = _fresh(name)
            if current.get("backend") == "aot":
                print(f"carslam.aot: up to date: {current.get('path')}")
                continue
        rc = max(rc, _build_one(name, args.out, args.verbose))
    return rc


def _build_one(module_name: str, out: Path | None, verbose: bool) -> int:
    """Build one kernel module's AOT module; 0, or 1 (the message says why)."""
    t0 = time.monotonic()
    try:
        path = build(module_name, out, verbose=verbose)
    except BuildError as exc:
        print(f"carslam.aot: build of {module_name} failed: {exc}", file=sys.stderr)
        print("carslam.aot: its kernels will be JIT-compiled by numba instead", file=sys.stderr)
        return 1
    n = len(EXPORTS[module_name].kernels)
    print(f"carslam.aot: built {path} ({n} kernels, {time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
