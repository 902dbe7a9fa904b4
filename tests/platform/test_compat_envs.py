"""The car's library versions: Debian bookworm's numba 0.56 / numpy 1.24 (amd64) and armhf.

Both drive the project's own tools as a user would (tools/bookworm/check.py,
tools/armhf/armhf.py) and check their JSON reports.  The bookworm run is skipped when
/usr/bin/python3 has no numba (install tools/install-system-deps.sh), except under CI=true where
it fails.  The armhf run takes minutes (emulated numba compiles), so it runs only when asked
with CARSLAM_ARMHF=1 (``make armhf``); it builds the rootfs first if needed (root, ~1 min).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
IN_CI = os.environ.get("CI", "") == "true"
SYSTEM_PYTHON = Path("/usr/bin/python3")


def _system_python_has_numba() -> bool:
    if not SYSTEM_PYTHON.is_file():
        return False
    probe = subprocess.run(
        [str(SYSTEM_PYTHON), "-c", "import numba, numpy"], capture_output=True, check=False
    )
    return probe.returncode == 0


@pytest.mark.slow
def test_kernels_and_slam_smoke_on_debian_bookworm_packages(tmp_path: Path) -> None:
    if not _system_python_has_numba():
        if IN_CI:
            pytest.fail("CI=true but /usr/bin/python3 has no numba: tools/install-system-deps.sh")
        pytest.skip("/usr/bin/python3 has no numba (apt-get install python3-numba)")
    out = tmp_path / "bookworm.json"
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools/bookworm/check.py"), "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    report = json.loads(out.read_text())
    versions = report["smoke"]["versions"]
    print("bookworm versions:", json.dumps(versions))
    # the point of the check: the *old* versions were the ones imported
    assert versions["numba"].startswith("0.56.")
    assert versions["numpy"].startswith("1.24.")
    assert versions["python"].startswith("3.11.")
    assert versions["python-can"].startswith("4.1.")
    assert report["ok"] is True
    if report["kernel_test_files"]:
        counts = report["kernel_tests"]
        assert counts["tests"] > 0 and counts["failures"] == counts["errors"] == 0
    # the rest of the fast suite (codec, receiver, transport, daemon) on the old versions
    suite = report["suite_tests"]
    assert suite["tests"] > 300 and suite["failures"] == suite["errors"] == 0, suite
    stages = {r["stage"]: r for r in report["smoke"]["results"]}
    assert stages["kernel"]["ok"]
    assert stages["slam"]["ok"]


def _armhf_rootfs() -> Path:
    base = os.environ.get("CARSLAM_ARMHF_CACHE")
    cache = Path(base).expanduser() if base else Path.home() / ".cache/carslam/armhf"
    return cache / "rootfs"


@pytest.mark.slow
def test_kernels_and_slam_smoke_on_armhf_under_qemu(tmp_path: Path) -> None:
    if os.environ.get("CARSLAM_ARMHF") != "1":
        pytest.skip("armhf emulation runs only with CARSLAM_ARMHF=1 (minutes; `make armhf`)")
    root = _armhf_rootfs()
    if not (root / "carslam-armhf.json").is_file() and os.geteuid() != 0:
        pytest.fail(f"no armhf rootfs at {root}, and building one needs root")
    tool = [sys.executable, str(REPO / "tools/armhf/armhf.py")]
    build = subprocess.run(
        [*tool, "build"], capture_output=True, text=True, timeout=1800, check=False
    )
    assert build.returncode == 0, build.stderr[-4000:]
    out = tmp_path / "armhf.json"
    proc = subprocess.run(
        [*tool, "test", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=3600,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    report = json.loads(out.read_text())
    versions = report["versions"]
    print("armhf versions:", json.dumps(versions), "steps:", report["steps_s"])
    assert versions["machine"] == "armv7l"
    assert versions["numba"].startswith("0.56.")
    assert versions["numpy"].startswith("1.24.")
    assert versions["llvm_cpu"] == "cortex-a9"  # from the rootfs's i.MX6 /proc/cpuinfo
    assert report["kernel_tests_exit"] == 0 and report["smoke_exit"] == 0
