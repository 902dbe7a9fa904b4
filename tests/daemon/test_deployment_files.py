"""systemd/60-carslam-can.conf: the sysctl drop-in lets the daemon's SO_RCVBUF through."""

from __future__ import annotations

from pathlib import Path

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
        return  # not Linux: nothing to compare with
    for key in _sysctl_settings(DROP_IN):
        assert (Path("/proc/sys") / key.replace(".", "/")).exists(), key


def test_deployment_doc_installs_the_drop_in() -> None:
    text = (ROOT / "docs" / "deployment.md").read_text("utf-8")
    assert "cp systemd/60-carslam-can.conf /etc/sysctl.d/" in text
    assert "sysctl --system" in text
