"""Run carslam's numba kernels on the car's library versions: Debian bookworm's own packages.

The car runs Debian bookworm: Python 3.11, python3-numba 0.56, numpy 1.24, pyzmq 24, psutil 5.9,
python-can 4.1 -- the lower bounds in pyproject.toml.  The development venv has far newer
versions, so code that only works there (a numpy 2 API, a numba feature newer than 0.56) would
pass every other test and fail on the car.  This check builds the car's environment on any
Debian bookworm machine (amd64 is enough for API compatibility; tools/armhf/ does the same on
armhf under emulation):

1. a venv from ``/usr/bin/python3 -m venv --system-site-packages``, so Debian's packages are
   the ones imported (the car's deployment is the same: docs/deployment.md);
2. into it from PyPI only what Debian lacks -- cantools (< 40.5: later ones need python-can 4.6),
   pytest, hypothesis -- under a constraints file that pins every Debian package to its
   installed version, so pip can never replace one;
3. the project itself with ``--no-deps`` (a wheel build, so the packaging is checked too);
4. the kernel tests (``tests/mapping/test_kernels*.py``, ``tests/sim/test_kernels*.py``:
   whichever exist) from the checkout, as every test run does, with their own
   ``NUMBA_CACHE_DIR`` (numba 0.56 and the dev venv's numba must not share cache files);
5. the rest of the fast test suite (``-m "not slow and not hil and not bench"``: the CAN
   codec and receiver on python-can 4.1 and cantools 40, the transport on pyzmq 24 and
   msgpack 1.0, the daemon on all of them; the viewer's tests skip without matplotlib, which
   the car does not need);
6. the compatibility smoke run (tools/bookworm/smoke.py: a ``carslam.jit.kernel`` function and
   a short SLAM run) from a scratch directory, so that it imports the *installed* package.

Between 3 and 4, when a C compiler is found, the ahead-of-time SLAM kernels are built with the
venv's numba 0.56 (``python -m carslam.aot build --out <cache>/aot``, as on the car) and the
tests and the smoke run use them (``CARSLAM_AOT_DIR``); the smoke run's SLAM stage must then
report the ``aot`` backend.  Without a compiler the build is reported as skipped and
everything runs on the JIT.

    python tools/bookworm/check.py [--json out.json] [--fresh]

The venv is cached in ``$CARSLAM_BOOKWORM_CACHE`` (default ``~/.cache/carslam/bookworm``) and
rebuilt when Debian's versions or the pip requirements change.  Exit status 0 when everything
passed, 1 on a test failure, 2 when the environment cannot be built (the message says why).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SYSTEM_PYTHON = Path(os.environ.get("CARSLAM_BOOKWORM_PYTHON", "/usr/bin/python3"))
#: distribution name -> import name, for the packages that must come from Debian
DEBIAN_DISTS = {
    "numba": "numba",
    "llvmlite": "llvmlite",
    "numpy": "numpy",
    "pyzmq": "zmq",
    "psutil": "psutil",
    "python-can": "can",
    "msgpack": "msgpack",
}
REQUIRED_FROM_DEBIAN = ("numba", "numpy")  # the point of the check
PIP_REQUIREMENTS = ("cantools>=39,<40.5", "pytest>=7", "hypothesis>=6.60")
#: test folders of laptop-side extras: not installed on the car, so not run on its packages
LAPTOP_ONLY_TESTS = ("fox",)
KERNEL_TEST_GLOBS = (
    "tests/mapping/test_kernels*.py",
    "tests/mapping/test_aot*.py",
    "tests/sim/test_kernels*.py",
    "tests/explore/test_kernels*.py",
    "tests/explore/test_explore_aot*.py",
)
STAMP = "carslam-bookworm.json"


class CheckError(RuntimeError):
    """The bookworm environment cannot be built; the message says what to install."""


def cache_dir() -> Path:
    env = os.environ.get("CARSLAM_BOOKWORM_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "carslam" / "bookworm"


def kernel_tests() -> list[Path]:
    return sorted(p for g in KERNEL_TEST_GLOBS for p in REPO.glob(g))


def _run(cmd: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(list(cmd), text=True, capture_output=True, check=False, **kwargs)
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-20:])
        head = " ".join(map(str, cmd[:4]))
        raise CheckError(f"{head} ... failed (exit {proc.returncode}):\n{tail}")
    return proc


def debian_versions(python: Path = SYSTEM_PYTHON) -> dict[str, str]:
    """Installed versions of DEBIAN_DISTS for ``python`` (missing ones are left out)."""
    if not python.is_file():
        raise CheckError(f"{python} not found: this check needs Debian bookworm's python3")
    code = (
        "import json, importlib.metadata as m\n"
        f"names = {list(DEBIAN_DISTS)!r}\n"
        "out = {}\n"
        "for n in names:\n"
        "    try: out[n] = m.version(n)\n"
        "    except m.PackageNotFoundError: pass\n"
        "print(json.dumps(out))\n"
    )
    found = json.loads(_run([str(python), "-c", code]).stdout)
    missing = [n for n in REQUIRED_FROM_DEBIAN if n not in found]
    if missing:
        raise CheckError(
            f"{python} has no {', '.join(missing)}: apt-get install python3-numba python3-numpy "
            "python3-zmq python3-psutil python3-can python3-msgpack python3-venv "
            "(tools/install-system-deps.sh)"
        )
    return dict(found)


def ensure_venv(fresh: bool = False) -> tuple[Path, dict[str, Any]]:
    """The cached bookworm venv (rebuilt when Debian's versions or our requirements change)."""
    versions = debian_versions()
    want = {"debian": versions, "pip": list(PIP_REQUIREMENTS), "python": str(SYSTEM_PYTHON)}
    venv = cache_dir() / "venv"
    stamp = venv / STAMP
    if not fresh and stamp.is_file() and json.loads(stamp.read_text()).get("want") == want:
        return venv, dict(json.loads(stamp.read_text()))
    shutil.rmtree(venv, ignore_errors=True)
    venv.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    _run([str(SYSTEM_PYTHON), "-m", "venv", "--system-site-packages", str(venv)])
    py = venv / "bin" / "python"
    constraints = venv / "debian-constraints.txt"
    constraints.write_text("".join(f"{name}=={ver}\n" for name, ver in versions.items()))
    pip = [str(py), "-m", "pip", "--disable-pip-version-check", "install", "-q"]
    _run([*pip, "-c", str(constraints), *PIP_REQUIREMENTS])
    info = {"want": want, "built_s": round(time.monotonic() - t0, 1)}
    stamp.write_text(json.dumps(info, indent=2) + "\n")
    return venv, info


#: what a wheel build needs from the checkout (copied, so the build leaves nothing in the tree)
PROJECT_FILES = ("pyproject.toml", "README.md", "carslam", "firmware_protocol")


def install_project(venv: Path) -> None:
    """Install the working tree's project into the venv with --no-deps (a real wheel build)."""
    py = venv / "bin" / "python"
    constraints = venv / "debian-constraints.txt"
    pip = [str(py), "-m", "pip", "--disable-pip-version-check", "install", "-q", "--no-deps"]
    skip = shutil.ignore_patterns(
        "__pycache__",
        "*.pyc",
        "*.egg-info",
        "*.nbi",
        "*.nbc",
        "_kernels_aot*",
        "_explore_kernels_aot*",
        ".aot-*",
    )
    with tempfile.TemporaryDirectory(prefix="carslam-src.") as src:
        for name in PROJECT_FILES:
            path = REPO / name
            if path.is_dir():
                shutil.copytree(path, Path(src) / name, ignore=skip)
            elif path.is_file():
                shutil.copy2(path, Path(src) / name)
        _run([*pip, "--force-reinstall", "-c", str(constraints), src])


def _junit_counts(path: Path) -> dict[str, int]:
    counts = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
    if not path.is_file():
        return counts
    for suite in ET.parse(path).getroot().iter("testsuite"):
        for key in counts:
            counts[key] += int(suite.get(key, "0"))
    return counts


def build_aot(venv: Path, env: dict[str, str], scratch: str) -> dict[str, Any]:
    """Build the AOT kernels with the venv's numba into ``<cache>/aot`` (from ``scratch``, so
    the installed package is compiled); ``{"exit": 0, "dir": ...}`` when it worked."""
    compiler = next((c for c in ("cc", "gcc") if shutil.which(c)), None)
    if compiler is None:
        return {"skipped": "no C compiler (cc/gcc): the kernels run on the JIT"}
    out = cache_dir() / "aot"
    py = venv / "bin" / "python"
    t0 = time.monotonic()
    proc = subprocess.run(
        [str(py), "-m", "carslam.aot", "build", "--out", str(out)],
        cwd=scratch,
        env=env,
        text=True,
        capture_output=True,
        check=False,
    )
    info: dict[str, Any] = {"exit": proc.returncode, "s": round(time.monotonic() - t0, 1)}
    if proc.returncode == 0:
        info["dir"] = str(out)
    else:
        info["output"] = (proc.stdout + proc.stderr)[-3000:]
    return info


def pytest_cmd(py: Path) -> list[str]:
    return [str(py), "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--rootdir={REPO}"]


def run_checks(venv: Path) -> dict[str, Any]:
    py = venv / "bin" / "python"
    result: dict[str, Any] = {}
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["NUMBA_CACHE_DIR"] = str(cache_dir() / "numba-cache")
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    for name in ("CARSLAM_KERNELS", "CARSLAM_AOT_DIR"):
        env.pop(name, None)
    with tempfile.TemporaryDirectory(prefix="carslam-bookworm.") as scratch:
        result["aot_build"] = build_aot(venv, env, scratch)
        if "dir" in result["aot_build"]:
            env["CARSLAM_AOT_DIR"] = result["aot_build"]["dir"]
        files = kernel_tests()
        result["kernel_test_files"] = [str(p.relative_to(REPO)) for p in files]
        if files:
            junit = Path(scratch) / "kernels.xml"
            t0 = time.monotonic()
            proc = subprocess.run(
                [*pytest_cmd(py), f"--junitxml={junit}", *map(str, files)],
                cwd=REPO,  # as in every test run: the tests import helpers as tests.<area>
                env=env,
                text=True,
                capture_output=True,
                check=False,
            )
            result["kernel_tests_s"] = round(time.monotonic() - t0, 1)
            result["kernel_tests_exit"] = proc.returncode
            result["kernel_tests"] = _junit_counts(junit)
            if proc.returncode not in (0, 5):
                result["kernel_tests_output"] = proc.stdout[-4000:] + proc.stderr[-2000:]
        junit = Path(scratch) / "suite.xml"
        t0 = time.monotonic()
        proc = subprocess.run(
            [
                *pytest_cmd(py),
                f"--junitxml={junit}",
                "-m",
                "not slow and not hil and not bench",
                *(f"--ignore={p.relative_to(REPO)}" for p in files),
                # laptop-side extras that Debian's car stack does not carry (carslam[foxglove])
                *(f"--ignore=tests/{d}" for d in LAPTOP_ONLY_TESTS),
                "tests",
            ],
            cwd=REPO,
            env=env,
            text=True,
            capture_output=True,
            check=False,
        )
        result["suite_tests_s"] = round(time.monotonic() - t0, 1)
        result["suite_tests_exit"] = proc.returncode
        result["suite_tests"] = _junit_counts(junit)
        if proc.returncode != 0:
            result["suite_tests_output"] = proc.stdout[-4000:] + proc.stderr[-2000:]
        t0 = time.monotonic()
        smoke = subprocess.run(
            [str(py), str(HERE / "smoke.py")],
            cwd=scratch,
            env=env,
            text=True,
            capture_output=True,
            check=False,
        )
        result["smoke_s"] = round(time.monotonic() - t0, 1)
        result["smoke_exit"] = smoke.returncode
        lines = smoke.stdout.strip().splitlines()
        try:
            result["smoke"] = json.loads(lines[-1]) if lines else {}
        except json.JSONDecodeError:
            result["smoke"] = {"unparsed": smoke.stdout[-2000:]}
        if smoke.returncode != 0:
            result["smoke_stderr"] = smoke.stderr[-3000:]
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="check.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--fresh", action="store_true", help="rebuild the cached venv")
    args = parser.parse_args(argv)
    t0 = time.monotonic()
    try:
        venv, info = ensure_venv(args.fresh)
        install_project(venv)
    except CheckError as exc:
        print(f"bookworm: {exc}", file=sys.stderr)
        return 2
    result = {"venv": str(venv), "venv_info": info, **run_checks(venv)}
    result["total_s"] = round(time.monotonic() - t0, 1)
    ok = (
        result.get("kernel_tests_exit", 0) in (0, 5)
        and result["suite_tests_exit"] == 0
        and result["smoke_exit"] == 0
    )
    if "dir" in result.get("aot_build", {}):  # built: the SLAM run must have used it
        slam = [r for r in result.get("smoke", {}).get("results", []) if r.get("stage") == "slam"]
        ok = ok and bool(slam) and slam[0].get("kernel_backend") == "aot"
    elif result.get("aot_build", {}).get("exit"):  # a compiler, but the build failed
        ok = False
    result["ok"] = ok
    text = json.dumps(result, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
