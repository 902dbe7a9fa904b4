"""tools/uml/xstate_shim.c: PTRACE_SETREGSET(NT_X86_XSTATE) with a buffer of the wrong size.

tests/platform/xstate_probe.c does what linux.uml does -- reads a stopped child's XSAVE area,
changes XMM0, writes it back -- but with a buffer that is *not* the host's XSAVE size.  Without
the shim the host kernel refuses a short buffer (EFAULT, the "ptrace set fp regs failed,
errno = 14" that kills UML on AMX hosts); with the shim preloaded the write succeeds and the
register value arrives.
"""

from __future__ import annotations

import os
import platform
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHIM = REPO / "tools/uml/xstate_shim.c"
PROBE = Path(__file__).with_name("xstate_probe.c")
IN_CI = os.environ.get("CI", "") == "true"

pytestmark = pytest.mark.skipif(platform.machine() != "x86_64", reason="x86-64 XSAVE only")


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    gcc = shutil.which("gcc")
    if gcc is None:
        if IN_CI:
            pytest.fail("CI=true but gcc is missing (tools/install-system-deps.sh)")
        pytest.skip("gcc not installed")
    out = tmp_path_factory.mktemp("shim")
    so, probe = out / "xstate_shim.so", out / "xstate_probe"
    flags = ["-O2", "-Wall", "-Werror"]
    subprocess.run([gcc, *flags, "-shared", "-fPIC", "-o", so, SHIM, "-ldl"], check=True)
    subprocess.run([gcc, *flags, "-o", probe, PROBE], check=True)
    return so, probe


def _probe(probe: Path, length: int, shim: Path | None) -> tuple[int, dict[str, str]]:
    env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
    if shim is not None:
        env["LD_PRELOAD"] = str(shim)
    proc = subprocess.run(
        [str(probe), str(length)], capture_output=True, text=True, env=env, check=False
    )
    if proc.returncode == 3:
        pytest.skip(f"ptrace not permitted here: {proc.stderr}")
    fields = dict(re.findall(r"(\w+)=(\S+)", proc.stdout))
    return proc.returncode, fields


def host_size(probe: Path) -> int:
    _, fields = _probe(probe, 4096, None)
    return int(fields["host"])


def test_short_buffer_fails_without_the_shim_and_works_with_it(built):
    so, probe = built
    short = host_size(probe) - 64  # still holds the legacy area and the XSAVE header
    rc, fields = _probe(probe, short, None)
    assert rc == 1 and fields["set"] == "14"  # EFAULT
    rc, fields = _probe(probe, short, so)
    assert rc == 0 and fields["set"] == "0" and fields["xmm0"] == "ok"


def test_exact_size_passes_through_unchanged(built):
    so, probe = built
    rc, fields = _probe(probe, host_size(probe), so)
    assert rc == 0 and fields["xmm0"] == "ok"


def test_longer_buffer_is_cut_to_the_host_size(built):
    so, probe = built
    rc, fields = _probe(probe, host_size(probe) + 8192, so)
    assert rc == 0 and fields["xmm0"] == "ok"


def test_debug_counts_the_resized_calls(built):
    so, probe = built
    env = dict(os.environ, LD_PRELOAD=str(so), CARSLAM_XSTATE_SHIM_DEBUG="1")
    size = host_size(probe)
    proc = subprocess.run(
        [str(probe), str(size - 64)], capture_output=True, text=True, env=env, check=False
    )
    assert f"host XSAVE area {size} bytes" in proc.stderr
    assert f"1 PTRACE_SETREGSET(NT_X86_XSTATE) calls resized to {size} bytes" in proc.stderr
