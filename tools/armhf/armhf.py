"""The car's own software stack (Debian bookworm armhf) on an x86 machine, under qemu-arm.

The i.MX6 Quad is a 32-bit ARMv7 Cortex-A9 (NEON, VFPv3-D32; no VFPv4, no integer divide).  PyPI
has no armv7l wheels of llvmlite or numpy, and numba dropped 32-bit ARM after 0.56, so the car
runs Debian's own packages: python3-numba 0.56 (llvmlite 0.39 / LLVM 14), numpy 1.24, pyzmq 24,
psutil 5.9, python-can 4.1 on Python 3.11.  This tool builds that root file system once and
runs our numba kernels' tests in it, emulated by ``qemu-arm-static`` (user mode: the armhf
Python runs as an ordinary process and sees the host's files, so the checkout is used in place).

    python tools/armhf/armhf.py build       # once (root): debootstrap + extract, ~0.6 GB
    python tools/armhf/armhf.py versions    # what the rootfs has (JSON)
    python tools/armhf/armhf.py test        # kernel tests + SLAM smoke, emulated
    python tools/armhf/armhf.py run -- -c 'import numba; print(numba.__version__)'

The cache directory is ``$CARSLAM_ARMHF_CACHE`` (default ``~/.cache/carslam/armhf``); ``build``
reuses a finished rootfs unless ``--rebuild``.

How the rootfs is built without running any armhf code (no binfmt_misc, no chroot, no
maintainer scripts under emulation -- all slow or unavailable in CI):

1. ``debootstrap --foreign --arch=armhf --variant=minbase --include=<python3 packages>``
   downloads and unpacks the base system and leaves every selected .deb in
   ``var/cache/apt/archives`` (python3-cffi-backend is listed explicitly: pyzmq needs it);
2. each .deb is unpacked natively (``dpkg-deb --fsys-tarfile | tar -x``), then the links that
   the skipped ``update-alternatives`` calls would make are added (BLAS/LAPACK);
3. absolute symbolic links are made relative: qemu's ``-L`` prefix (QEMU_LD_PREFIX) looks a
   path up inside the rootfs first, and an absolute link target would escape to the host;
4. the Python trees are byte-compiled by the host's python3 (same 3.11 bytecode), so the
   emulated interpreter does not compile the standard library at every start;
5. ``proc/cpuinfo`` inside the rootfs describes an i.MX6 Quad: qemu-user serves it instead of
   the host's, so LLVM picks ``cortex-a9`` (with the host's x86 cpuinfo numba aborts with
   "Symbol not found: __sync_fetch_and_add_4");
6. pure-Python packages Debian lacks (cantools and its dependencies, pytest, hypothesis) and
   bitstruct's armv7l wheel are installed by the host's pip with ``--target`` and
   ``--platform linux_armv7l``; nothing runs pip under emulation.

The mirror is ``$CARSLAM_DEBIAN_MIRROR``, else the first one of the host's apt sources that
serves bookworm, else debootstrap's default.  Emulated speed says nothing about the board's:
use it for correctness (the kernels compile and give the same answers), not for timing.

References: debootstrap(8) ``--foreign``; qemu-user documentation (``QEMU_LD_PREFIX``,
``QEMU_CPU``); numba 0.56 release notes (last release with 32-bit ARM support).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SUITE = "bookworm"
#: Debian packages of the car's Python stack (their dependencies come along)
DEBIAN_PACKAGES = (
    "python3",
    "python3-numba",
    "python3-numpy",
    "python3-zmq",
    "python3-cffi-backend",
    "python3-psutil",
    "python3-can",
    "python3-msgpack",
    # the AOT kernel build: distutils for numba.pycc, the armhf Python headers (pyconfig.h)
    "python3-distutils",
    "libpython3.11-dev",
)
#: pure-Python (or armv7l-wheel) packages, pinned: cantools < 40.5 still accepts Debian's
#: python-can 4.1; pytest/hypothesis run the kernel tests
PIP_PACKAGES = (
    "cantools==40.4.0",
    "bitstruct==8.24.0",
    "textparser==0.26.2",
    "argparse_addons==0.12.0",
    "crccheck==1.3.1",
    "diskcache==5.6.3",
    "pytest==8.3.5",
    "iniconfig==2.1.0",
    "pluggy==1.5.0",
    "pygments==2.19.1",
    "packaging==24.2",
    "hypothesis==6.131.0",
    "sortedcontainers==2.4.0",
    "attrs==25.3.0",
)
PIP_PLATFORM = (
    "--platform=linux_armv7l",
    "--platform=manylinux_2_31_armv7l",
    "--platform=manylinux2014_armv7l",
    "--implementation=cp",
    "--python-version=3.11",
    "--abi=cp311",
    "--only-binary=:all:",
)
#: kernel tests (written beside the kernels' owners' code), picked up by glob
KERNEL_TEST_GLOBS = (
    "tests/mapping/test_kernels*.py",
    "tests/sim/test_kernels*.py",
    "tests/explore/test_kernels*.py",
)
#: the kernel tests of the modules compiled ahead of time (run again on the AOT build)
AOT_TEST_DIRS = ("tests/mapping", "tests/explore")
SMOKE = REPO / "tools" / "bookworm" / "smoke.py"
STAMP = "carslam-armhf.json"
#: the host's cross compiler the emulated AOT build calls (no armhf code runs a compiler)
CROSS_CC = "arm-linux-gnueabihf-gcc"
HOST_TOOLS = {
    "debootstrap": "debootstrap",
    "qemu-arm-static": "qemu-user-static",
    "dpkg-deb": "dpkg",
    "tar": "tar",
}


class ArmhfError(RuntimeError):
    """The rootfs cannot be built or used; the message says what to do."""


def cache_dir() -> Path:
    env = os.environ.get("CARSLAM_ARMHF_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "carslam" / "armhf"


def rootfs_dir() -> Path:
    return cache_dir() / "rootfs"


def kernel_tests() -> list[Path]:
    return sorted(p for g in KERNEL_TEST_GLOBS for p in REPO.glob(g))


def host_mirror() -> str | None:
    """$CARSLAM_DEBIAN_MIRROR, or the first host apt source serving bookworm (main archive)."""
    if os.environ.get("CARSLAM_DEBIAN_MIRROR"):
        return os.environ["CARSLAM_DEBIAN_MIRROR"]
    sources = Path("/etc/apt")
    deb822 = sorted(sources.glob("sources.list.d/*.sources"))
    texts = [p.read_text(errors="replace") for p in deb822]
    for stanza in "\n\n".join(texts).split("\n\n"):
        fields = dict(re.findall(r"^(\w[\w-]*):\s*(.*)$", stanza, flags=re.MULTILINE))
        if SUITE in fields.get("Suites", "").split() and "deb" in fields.get("Types", "").split():
            return fields.get("URIs", "").split()[0] if fields.get("URIs") else None
    one_line = [sources / "sources.list", *sorted(sources.glob("sources.list.d/*.list"))]
    for path in one_line:
        if not path.is_file():
            continue
        for line in path.read_text(errors="replace").splitlines():
            m = re.match(r"^deb\s+(?:\[[^]]*\]\s+)?(\S+)\s+(\S+)", line.strip())
            if m and m.group(2) == SUITE:
                return m.group(1)
    return None


def _check_host_tools() -> None:
    missing = [f"{tool} ({pkg})" for tool, pkg in HOST_TOOLS.items() if not shutil.which(tool)]
    if missing:
        raise ArmhfError(
            f"missing host tools: {', '.join(missing)}; run tools/install-system-deps.sh --armhf"
        )


class Steps:
    """Times each build/test step; the numbers go into the stamp file and the report."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def run(self, name: str, func: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        t0 = time.monotonic()
        print(f"armhf: {name} ...", file=sys.stderr, flush=True)
        try:
            return func(*args, **kwargs)
        finally:
            self.seconds[name] = round(time.monotonic() - t0, 1)
            print(f"armhf: {name} {self.seconds[name]:.1f} s", file=sys.stderr, flush=True)


def _sh(cmd: Sequence[str]) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(list(cmd), text=True, capture_output=True, check=False)
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise ArmhfError(f"{' '.join(cmd[:3])} ... failed (exit {proc.returncode}):\n{tail}")
    return proc


def _debootstrap(root: Path) -> None:
    cmd = ["debootstrap", "--arch=armhf", "--foreign", "--variant=minbase"]
    cmd += [f"--include={','.join(DEBIAN_PACKAGES)}", SUITE, str(root)]
    mirror = host_mirror()
    if mirror:
        cmd.append(mirror)
    _sh(cmd)


def _extract_debs(root: Path) -> int:
    debs = sorted((root / "var" / "cache" / "apt" / "archives").glob("*.deb"))
    if not debs:
        raise ArmhfError(f"debootstrap left no .deb files in {root}/var/cache/apt/archives")
    for deb in debs:
        data = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE)
        tar = subprocess.run(
            ["tar", "-x", "--keep-directory-symlink", "-C", str(root)],
            stdin=data.stdout,
            capture_output=True,
            check=False,
        )
        if data.wait() != 0 or tar.returncode != 0:
            raise ArmhfError(f"unpacking {deb.name} failed: {tar.stderr.decode(errors='replace')}")
        deb.unlink()
    _alternatives(root)
    return len(debs)


def _alternatives(root: Path) -> None:
    """The links update-alternatives would have made (maintainer scripts never ran)."""
    lib = root / "usr" / "lib" / "arm-linux-gnueabihf"
    for name, sub in (("libblas.so.3", "blas"), ("liblapack.so.3", "lapack")):
        target = lib / sub / name
        link = lib / name
        if target.exists() and not link.exists():
            link.symlink_to(f"{sub}/{name}")


def relink(root: Path) -> int:
    """Make absolute symlinks inside ``root`` relative, so they resolve inside it."""
    count = 0
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if here == root:
            dirnames[:] = [d for d in dirnames if d not in ("proc", "sys", "dev")]
        for name in dirnames + filenames:
            path = here / name
            if not path.is_symlink():
                continue
            target = os.readlink(path)
            if target.startswith("/"):
                path.unlink()
                path.symlink_to(os.path.relpath(root / target.lstrip("/"), here))
                count += 1
    return count


def imx6q_cpuinfo(cores: int = 4) -> str:
    """/proc/cpuinfo of an i.MX6 Quad (Cortex-A9 r2p10) as its Linux kernel prints it."""
    core = (
        "processor\t: {n}\n"
        "model name\t: ARMv7 Processor rev 10 (v7l)\n"
        "BogoMIPS\t: 6.00\n"
        "Features\t: half thumb fastmult vfp edsp neon vfpv3 tls vfpd32\n"
        "CPU implementer\t: 0x41\n"
        "CPU architecture: 7\n"
        "CPU variant\t: 0x2\n"
        "CPU part\t: 0xc09\n"
        "CPU revision\t: 10\n\n"
    )
    tail = "Hardware\t: Freescale i.MX6 Quad/DualLite (Device Tree)\nRevision\t: 0000\n"
    return "".join(core.format(n=n) for n in range(cores)) + tail + "Serial\t\t: 0000000000000000\n"


def _install_cpuinfo(root: Path) -> None:
    proc = root / "proc"
    if proc.is_symlink() or proc.is_file():
        proc.unlink()
    proc.mkdir(exist_ok=True)
    (proc / "cpuinfo").write_text(imx6q_cpuinfo(), encoding="ascii")


def _compileall(root: Path) -> None:
    trees = [root / "usr/lib/python3.11", root / "usr/lib/python3/dist-packages"]
    cmd = ["/usr/bin/python3", "-m", "compileall", "-q", "-j", "2", "-s", str(root), "-p", "/"]
    subprocess.run([*cmd, *map(str, trees)], capture_output=True, check=False)


def site_dir(root: Path) -> Path:
    return root / "opt" / "carslam-site"


def _pip_install(root: Path) -> None:
    target = site_dir(root)
    shutil.rmtree(target, ignore_errors=True)
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-compile"]
    cmd += ["--disable-pip-version-check", f"--target={target}", *PIP_PLATFORM, *PIP_PACKAGES]
    _sh(cmd)


def build(rebuild: bool = False) -> dict[str, object]:
    """Build the rootfs into the cache (atomically: a half-built one is never used)."""
    root = rootfs_dir()
    stamp = root / STAMP
    if stamp.is_file() and not rebuild:
        built = dict(json.loads(stamp.read_text()))
        if _same_packages(built):
            print(f"armhf: {root} is built (--rebuild to redo it)", file=sys.stderr)
            return built
        print(f"armhf: {root} was built with other packages: rebuilding", file=sys.stderr)
    _check_host_tools()
    if os.geteuid() != 0:
        raise ArmhfError("building the rootfs needs root (debootstrap creates device nodes)")
    steps = Steps()
    partial = root.with_name("rootfs.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    steps.run("debootstrap --foreign", _debootstrap, partial)
    n_debs = steps.run("extract .debs", _extract_debs, partial)
    steps.run("relink symlinks", relink, partial)
    _install_cpuinfo(partial)
    steps.run("host compileall", _compileall, partial)
    steps.run("pip --target (armv7l)", _pip_install, partial)
    info: dict[str, object] = {
        "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "debs": n_debs,
        "build_steps_s": steps.seconds,
        "build_total_s": round(sum(steps.seconds.values()), 1),
        "pip_packages": list(PIP_PACKAGES),
        "debian_packages": list(DEBIAN_PACKAGES),
    }
    (partial / STAMP).write_text(json.dumps(info, indent=2) + "\n")
    shutil.rmtree(root, ignore_errors=True)
    partial.rename(root)
    return info


def _same_packages(info: dict[str, object]) -> bool:
    """A cached rootfs is reused only if it was built with today's package lists."""
    return info.get("pip_packages") == list(PIP_PACKAGES) and info.get("debian_packages") == list(
        DEBIAN_PACKAGES
    )


#: the C compiler the emulated numba.pycc runs: the host's cross gcc, with each absolute path
#: the armhf Python names (its headers, numpy's, numba's C sources) taken from the rootfs when
#: the rootfs has it -- a native compiler would otherwise read the host's x86 files
CC_WRAPPER = """#!/bin/sh
R='{root}'
for a in "$@"; do
  shift
  case "$a" in
    -I/*) p=${{a#-I}}; [ -e "$R$p" ] && a="-I$R$p" ;;
    -L/*) p=${{a#-L}}; [ -e "$R$p" ] && a="-L$R$p" ;;
    /*) [ -e "$R$a" ] && a="$R$a" ;;
  esac
  set -- "$@" "$a"
done
exec {cc} -idirafter "$R/usr/include" "$@"
"""


def aot_env(root: Path, aot_dir: Path) -> dict[str, str]:
    """Environment of the emulated AOT build and of the runs that load its module."""
    cc = shutil.which(CROSS_CC)
    if cc is None:
        raise ArmhfError(f"{CROSS_CC} not found; run tools/install-system-deps.sh --armhf")
    aot_dir.mkdir(parents=True, exist_ok=True)
    wrapper = aot_dir / "armhf-cc"
    wrapper.write_text(CC_WRAPPER.format(root=root, cc=cc))
    wrapper.chmod(0o755)
    qemu = shutil.which("qemu-arm-static") or "qemu-arm-static"
    return {
        "CC": str(wrapper),
        "LDSHARED": f"{wrapper} -shared",
        "CARSLAM_AOT_DIR": str(aot_dir),
        # the build checks its module in a fresh interpreter: started through qemu again
        "CARSLAM_AOT_PYTHON": f"{qemu} {root / 'usr' / 'bin' / 'python3.11'}",
    }


def guest_env(root: Path) -> dict[str, str]:
    """Environment for the emulated interpreter: nothing from the host's Python setup."""
    cache = cache_dir()
    return {
        "PATH": "/usr/bin:/bin",
        "HOME": os.environ.get("HOME", "/root"),
        "LANG": "C.UTF-8",
        "QEMU_CPU": "cortex-a9",
        "QEMU_LD_PREFIX": str(root),
        "PYTHONPATH": f"{site_dir(root)}:{REPO}",
        "PYTHONDONTWRITEBYTECODE": "1",
        "NUMBA_CACHE_DIR": str(cache / "numba-cache"),
        "CARSLAM_ARMHF": "1",
        **{k: v for k, v in os.environ.items() if k in ("CI", "CARSLAM_DATASETS", "TMPDIR")},
    }


def python(
    args: Sequence[str],
    *,
    cwd: Path = REPO,
    capture: bool = False,
    env: dict[str, str] | None = None,
) -> int | str:
    """Run the armhf python3 with ``args`` under qemu-arm-static (``env``: extra variables)."""
    root = rootfs_dir()
    if not (root / STAMP).is_file():
        raise ArmhfError(f"no armhf rootfs at {root}: run `python tools/armhf/armhf.py build`")
    qemu = shutil.which("qemu-arm-static")
    if qemu is None:
        raise ArmhfError("qemu-arm-static not found; run tools/install-system-deps.sh --armhf")
    cmd = [qemu, str(root / "usr" / "bin" / "python3.11"), *args]
    full_env = {**guest_env(root), **(env or {})}
    if capture:
        proc = subprocess.run(cmd, env=full_env, cwd=cwd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise ArmhfError(f"armhf python {' '.join(args)} failed:\n{proc.stderr[-2000:]}")
        return proc.stdout
    return subprocess.run(cmd, env=full_env, cwd=cwd, check=False).returncode


def versions() -> dict[str, object]:
    out = python([str(SMOKE), "--versions-only"], capture=True)
    assert isinstance(out, str)
    return dict(json.loads(out.strip().splitlines()[-1]))


def test(json_out: Path | None = None) -> int:
    """Kernel tests and the SLAM smoke run, emulated; returns non-zero on any failure.

    The JIT chain (kernel tests, SLAM smoke) and the AOT chain (build, its kernel tests and
    smoke run) are independent emulated processes: they run at the same time, one per core."""
    steps = Steps()
    info = steps.run("versions", versions)
    print(json.dumps(info), flush=True)
    files = kernel_tests()
    pytest_args = ["-m", "pytest", "-q", "-p", "no:cacheprovider", f"--rootdir={REPO}"]

    def jit_chain() -> tuple[int, int]:
        rc_tests = 0
        if files:
            rc_tests = int(steps.run("kernel tests", python, [*pytest_args, *map(str, files)]))
            if rc_tests == 5:  # collected nothing: the files exist but hold no test yet
                rc_tests = 0
        else:
            print(f"armhf: no kernel tests match {', '.join(KERNEL_TEST_GLOBS)}", file=sys.stderr)
        return rc_tests, int(steps.run("SLAM smoke", python, [str(SMOKE)]))

    def aot_chain() -> tuple[int, int, int]:
        # the AOT kernels, built by Debian's numba 0.56 for the Cortex-A9, then the same
        # kernel tests and smoke run on them (CARSLAM_KERNELS=aot: a missing or stale module
        # fails)
        aot = {**aot_env(rootfs_dir(), cache_dir() / "aot"), "CARSLAM_KERNELS": "aot"}
        build_env = {k: v for k, v in aot.items() if k != "CARSLAM_KERNELS"}
        out_dir = ["--out", aot["CARSLAM_AOT_DIR"]]
        build_args = ["-m", "carslam.aot", "build", *out_dir]
        rc_aot = int(steps.run("AOT build", python, build_args, env=build_env))
        if rc_aot != 0:
            return rc_aot, -1, -1
        # the SLAM core's and the explorer's kernels are compiled ahead of time (the
        # simulator's stay JIT)
        aot_files = [p for p in files if any(p.is_relative_to(REPO / d) for d in AOT_TEST_DIRS)]
        rc_aot_tests = 0
        if aot_files:
            run = [*pytest_args, *map(str, aot_files)]
            rc_aot_tests = int(steps.run("kernel tests (AOT)", python, run, env=aot))
            rc_aot_tests = 0 if rc_aot_tests == 5 else rc_aot_tests
        rc_aot_smoke = int(steps.run("SLAM smoke (AOT)", python, [str(SMOKE)], env=aot))
        return rc_aot, rc_aot_tests, rc_aot_smoke

    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        jit_run = pool.submit(jit_chain)
        aot_run = pool.submit(aot_chain)
        rc_tests, rc_smoke = jit_run.result()
        rc_aot, rc_aot_tests, rc_aot_smoke = aot_run.result()
    result = {
        "versions": info,
        "kernel_test_files": [str(p.relative_to(REPO)) for p in files],
        "kernel_tests_exit": rc_tests,
        "smoke_exit": rc_smoke,
        "aot_build_exit": rc_aot,
        "aot_kernel_tests_exit": rc_aot_tests,
        "aot_smoke_exit": rc_aot_smoke,
        "steps_s": steps.seconds,
    }
    if json_out:
        json_out.write_text(json.dumps(result, indent=2) + "\n")
    codes = (rc_tests, rc_smoke, rc_aot, rc_aot_tests, rc_aot_smoke)
    return 0 if all(c == 0 for c in codes) else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="armhf.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build the armhf bookworm rootfs into the cache (root)")
    b.add_argument("--rebuild", action="store_true", help="rebuild even if it is there")
    sub.add_parser("versions", help="print the rootfs's package versions as JSON")
    t = sub.add_parser("test", help="kernel tests + SLAM smoke under qemu-arm")
    t.add_argument("--json", type=Path, help="write results and step times here")
    r = sub.add_parser("run", help="run the armhf python3 with ARGS (after --)")
    r.add_argument("args", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    try:
        if args.cmd == "build":
            print(json.dumps(build(args.rebuild), indent=2))
            return 0
        if args.cmd == "versions":
            print(json.dumps(versions(), indent=2))
            return 0
        if args.cmd == "test":
            return test(args.json)
        rest = args.args[1:] if args.args[:1] == ["--"] else args.args
        rc = python(rest)
        return int(rc)
    except ArmhfError as exc:
        print(f"armhf: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
