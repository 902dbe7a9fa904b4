"""Host-side behaviour of the platform tools that needs no guest, no emulator and no network."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[2]
DEPS = REPO / "tools/install-system-deps.sh"


def load(name: str, rel: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, REPO / rel)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return module


umlcan = load("umlcan", "tools/uml/umlcan.py")
armhf = load("armhf_tool", "tools/armhf/armhf.py")
bookworm = load("bookworm_check", "tools/bookworm/check.py")


# --- tools/uml/umlcan.py ----------------------------------------------------------------


def test_guest_environment_drops_host_only_variables():
    env = umlcan.guest_environment(
        {"LD_PRELOAD": "/x.so", "TERM": "xterm", "NOTIFY_SOCKET": "@n", "HOME": "/root", "A": "b c"}
    )
    assert env == {"HOME": "/root", "A": "b c", "CARSLAM_UML_GUEST": "1"}


def test_init_script_loads_can_modules_in_order_and_sets_buffers(tmp_path):
    opts = umlcan.GuestOptions(
        rmem_max_bytes=123456, rmem_default_bytes=65536, vcan=("vcan0", "vcan1")
    )
    script = umlcan._init_script(tmp_path, opts)
    loads = script.index("for m in ")
    order = [script.index(m, loads) for m in umlcan.CAN_MODULES]
    assert order == sorted(order)
    assert "echo 123456 > /proc/sys/net/core/rmem_max" in script
    assert "echo 65536 > /proc/sys/net/core/rmem_default" in script
    assert "ip link add dev vcan1 type vcan" in script
    assert str(tmp_path) in script
    # without rmem_default the kernel's default stays
    plain = umlcan._init_script(tmp_path, umlcan.GuestOptions())
    assert "rmem_default ||" not in plain


def test_cli_rejects_a_tiny_receive_buffer(capsys):
    with pytest.raises(SystemExit) as exc:
        umlcan.main(["--rmem-max", "100", "--", "true"])
    assert exc.value.code == 2
    assert "--rmem-max must be at least 4096" in capsys.readouterr().err


def test_cli_needs_a_command(capsys):
    with pytest.raises(SystemExit) as exc:
        umlcan.main([])
    assert exc.value.code == 2
    assert "no command given" in capsys.readouterr().err


def test_missing_linux_uml_is_explained(tmp_path, capsys):
    missing = tmp_path / "linux.uml"
    assert umlcan.main(["--linux-uml", str(missing), "--check"]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "user-mode-linux" in err
    with pytest.raises(umlcan.UmlError, match="user-mode-linux"):
        umlcan.run(["true"], options=umlcan.GuestOptions(linux_uml=missing))


def test_check_refuses_a_cpu_we_may_not_use(capsys):
    cpu = max(os.sched_getaffinity(0)) + 1
    assert umlcan.main(["--check", "--cpu", str(cpu)]) == 2
    err = capsys.readouterr().err
    assert f"cannot pin the guest to CPU {cpu}" in err and "ready" not in err
    reason = umlcan.unavailable_reason(umlcan.GuestOptions(cpu=cpu))
    assert reason is not None and reason.startswith(f"cannot pin the guest to CPU {cpu}")
    with pytest.raises(umlcan.UmlError, match=f"cannot pin the guest to CPU {cpu}"):
        umlcan.run(["true"], options=umlcan.GuestOptions(cpu=cpu))


@pytest.mark.parametrize("value", ["\u00b2", "-1", "1.5", "two", ""])
def test_cli_rejects_a_cpu_that_is_not_a_number(value, capsys):
    with pytest.raises(SystemExit) as exc:
        umlcan.main(["--cpu", value, "--check"])
    assert exc.value.code == 2
    assert f"--cpu must be a CPU number, auto or none, got {value!r}" in capsys.readouterr().err


def test_a_cpu_without_pinning_is_refused():
    with pytest.raises(umlcan.UmlError, match=r"pin=False, cpu=3"):
        umlcan.GuestOptions(pin=False, cpu=3)
    assert umlcan.guest_cpu(umlcan.GuestOptions(pin=False)) is None


def test_pinning_failure_in_the_child_is_a_clear_error(tmp_path, monkeypatch):
    def refuse(_pid, _cpus):
        raise OSError(22, "Invalid argument")

    # preexec_fn runs in the forked child, which inherits the patched function
    monkeypatch.setattr(umlcan.os, "sched_setaffinity", refuse)
    cpu = max(os.sched_getaffinity(0))
    with pytest.raises(umlcan.UmlError, match=f"cannot start true pinned to CPU {cpu}"):
        umlcan._boot(["true"], dict(os.environ), tmp_path, umlcan.GuestOptions(), None, True)


def test_unpinned_start_failure_is_a_clear_error(tmp_path):
    missing = str(tmp_path / "no-such-linux.uml")
    options = umlcan.GuestOptions(pin=False)
    with pytest.raises(umlcan.UmlError, match=re.escape(f"cannot start {missing}: ")):
        umlcan._boot([missing], dict(os.environ), tmp_path, options, None, True)


# --- tools/install-system-deps.sh ---------------------------------------------------------


def test_install_script_rejects_unknown_options():
    proc = subprocess.run(["bash", str(DEPS), "--bogus"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown option '--bogus'" in proc.stderr


def test_install_script_check_mode_changes_nothing():
    proc = subprocess.run(["bash", str(DEPS), "--check"], capture_output=True, text=True)
    # 0: all present; 1: lists what is missing -- never installs in --check mode
    assert proc.returncode in (0, 1)
    assert ("all" in proc.stdout and "present" in proc.stdout) or "missing:" in proc.stdout


def test_install_script_help():
    proc = subprocess.run(["bash", str(DEPS), "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "--armhf" in proc.stdout


# --- tools/armhf/armhf.py -----------------------------------------------------------------


def test_imx6q_cpuinfo_describes_four_cortex_a9_cores():
    text = armhf.imx6q_cpuinfo()
    assert text.count("processor\t:") == 4
    assert text.count("CPU part\t: 0xc09") == 4  # Cortex-A9
    features = text.split("Features\t: ")[1].split("\n")[0].split()
    assert {"neon", "vfpv3", "vfpd32"} <= set(features) and "vfpv4" not in features
    assert "i.MX6 Quad" in text


def test_relink_keeps_absolute_links_inside_the_root(tmp_path):
    root = tmp_path / "root"
    (root / "usr/lib/blas").mkdir(parents=True)
    (root / "usr/lib/blas/libblas.so.3").write_text("blas")
    (root / "usr/bin").mkdir(parents=True)
    (root / "usr/bin/python3.11").write_text("py")
    (root / "usr/lib/libblas.so.3").symlink_to("/usr/lib/blas/libblas.so.3")
    (root / "usr/bin/python3").symlink_to("python3.11")  # already relative: untouched
    assert armhf.relink(root) == 1
    link = root / "usr/lib/libblas.so.3"
    assert not os.readlink(link).startswith("/")
    assert link.read_text() == "blas"
    assert os.readlink(root / "usr/bin/python3") == "python3.11"


def test_mirror_override(monkeypatch):
    monkeypatch.setenv("CARSLAM_DEBIAN_MIRROR", "http://mirror.invalid/debian")
    assert armhf.host_mirror() == "http://mirror.invalid/debian"


def test_armhf_without_rootfs_says_how_to_build_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CARSLAM_ARMHF_CACHE", str(tmp_path))
    assert armhf.main(["run", "--", "-c", "pass"]) == 2
    assert "armhf.py build" in capsys.readouterr().err


# --- tools/bookworm/check.py --------------------------------------------------------------


def test_bookworm_needs_a_python(tmp_path):
    with pytest.raises(bookworm.CheckError, match="not found"):
        bookworm.debian_versions(tmp_path / "python3")


def test_bookworm_refuses_a_python_without_numba(tmp_path):
    # a python3 without site-packages certainly has no numba
    fake = tmp_path / "python3"
    fake.write_text(f'#!/bin/sh\nexec {sys.executable} -I -S "$@"\n')
    fake.chmod(0o755)
    with pytest.raises(bookworm.CheckError, match="apt-get install python3-numba"):
        bookworm.debian_versions(fake)
