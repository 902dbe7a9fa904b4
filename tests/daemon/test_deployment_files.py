"""systemd/60-carslam-can.conf: the sysctl drop-in lets the daemon's SO_RCVBUF through."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from carslam.sensor.config import CanConfig

ROOT = Path(__file__).resolve().parents[2]
DROP_IN = ROOT / "systemd" / "60-carslam-can.conf"


def _sysctl_settings(path: Path) -> dict[str, str]:
    """sysctl.d(5): ``key = value`` lines; ``#`` / ``;`` comments and blank lines ignored."""
    out: dict[str, str] = {}
    for n, raw in enumerate(path.read_text("utf-8").splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}:{n}: not 'key = value': {raw!r}"
        assert key.strip() not in out, f"{path.name}:{n}: {key.strip()} set twice"
        out[key.strip()] = value.strip()
    return out


def test_drop_in_raises_rmem_max_above_the_daemons_receive_buffer() -> None:
    settings = _sysctl_settings(DROP_IN)
    assert set(settings) == {"net.core.rmem_max"}
    rmem_max = int(settings["net.core.rmem_max"])
    wanted = CanConfig().receive_buffer_bytes
    assert wanted >= 1_048_576
    assert rmem_max >= wanted  # the default request is not capped
    assert rmem_max >= 1_048_576


def test_drop_in_keys_are_real_sysctls() -> None:
    proc = Path("/proc/sys/net/core")
    if not proc.is_dir():
        pytest.skip("no /proc/sys/net/core: not Linux, no sysctl keys to compare with")
    for key in _sysctl_settings(DROP_IN):
        assert (Path("/proc/sys") / key.replace(".", "/")).exists(), key


def test_deployment_doc_installs_every_systemd_file_that_exists() -> None:
    """Each ``cp systemd/NAME DEST`` of docs/deployment.md copies a file of the tree, and
    every unit, drop-in and network file in systemd/ is installed by one of them."""
    text = (ROOT / "docs" / "deployment.md").read_text("utf-8")
    copied = re.findall(r"^cp (systemd/\S+) (\S+)", text, flags=re.MULTILINE)
    assert copied, "docs/deployment.md installs nothing from systemd/"
    for src, dest in copied:
        assert (ROOT / src).is_file(), f"docs/deployment.md copies {src}, which does not exist"
        assert dest.startswith("/etc/"), f"{src} is copied to {dest}, not under /etc"
    installed = {Path(src).name for src, _ in copied}
    shipped = {
        p.name
        for p in (ROOT / "systemd").iterdir()
        if p.suffix in {".service", ".conf", ".network", ".toml"}
    }
    assert shipped <= installed, (
        f"not installed by docs/deployment.md: {sorted(shipped - installed)}"
    )
    # the drop-in only takes effect once sysctl reloads it
    assert re.search(r"^sysctl --system", text, flags=re.MULTILINE)
