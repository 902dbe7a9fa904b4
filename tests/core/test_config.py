"""The TOML loader: frozen per-component configs, unknown keys and bad values refused by name."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, dataclass
from pathlib import Path

import pytest

from carslam.config import build, setting
from carslam.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    gain: float = setting(1.0, min=0.0, max=10.0, doc="a gain")


@dataclass(frozen=True)
class Example:
    rate_hz: float = setting(5.5, min=0.1, max=100.0, doc="a rate")
    count: int = setting(30, min=1, max=256, doc="a count")
    mode: str = setting("fast", choices=("fast", "slow"), doc="a mode")
    enabled: bool = setting(True, doc="a switch")
    mount: tuple[float, float, float] = setting((0.1, 0.0, 0.0), doc="a pose")
    keys: tuple[str, ...] = setting((), doc="a list")
    path: Path | None = setting(None, doc="an optional path")
    inner: Inner = setting(Inner, doc="a nested table")


def test_defaults_are_frozen() -> None:
    cfg = build(Example, {}, "ex")
    assert cfg.count == 30 and cfg.inner.gain == 1.0
    with pytest.raises(FrozenInstanceError):
        cfg.count = 3  # type: ignore[misc]


def test_values_are_converted_and_checked() -> None:
    cfg = build(
        Example,
        {"rate_hz": 10, "mount": [0.2, 0.0, 0.5], "keys": ["a", "b"], "path": "/x", "inner": {}},
        "ex",
    )
    assert cfg.rate_hz == 10.0 and isinstance(cfg.rate_hz, float)
    assert cfg.mount == (0.2, 0.0, 0.5)
    assert cfg.keys == ("a", "b")
    assert cfg.path == Path("/x")


@pytest.mark.parametrize(
    ("mapping", "message"),
    [
        ({"rate_hzz": 1.0}, "unknown key ex.rate_hzz"),
        ({"count": 0}, "ex.count = 0 is below the minimum 1"),
        ({"count": 1000}, "ex.count = 1000 is above the maximum 256"),
        ({"count": 2.5}, "ex.count: expected an integer"),
        ({"count": True}, "ex.count: expected an integer"),
        ({"enabled": 1}, "ex.enabled: expected true or false"),
        ({"mode": "medium"}, "ex.mode = 'medium' is not one of"),
        ({"mount": [1.0, 2.0]}, "ex.mount: expected 3 values"),
        ({"inner": {"gain": -1.0}}, "ex.inner.gain = -1.0 is below the minimum"),
        ({"inner": {"gian": 1.0}}, "unknown key ex.inner.gian"),
        ({"rate_hz": float("nan")}, "ex.rate_hz: NaN"),
    ],
)
def test_bad_values_name_the_key(mapping: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("[", r"\[")):
        build(Example, mapping, "ex")


def test_relative_paths_in_a_file_are_relative_to_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Key files and the state directory next to the TOML file are found from any cwd."""
    from carslam.config import load_config
    from carslam.transport.curve import generate_keys, server_security

    car = tmp_path / "car"
    generate_keys(car / "keys", ["server", "viewer"])
    (car / "carslam.toml").write_text(
        "[transport]\n"
        'curve_server_secret_key_file = "keys/server.key_secret"\n'
        'curve_allowed_clients_dir = "keys"\n'
        "[daemon]\n"
        'state_dir = "state"\n'
        "[can]\n"
        'record_path = "bus.log"\n',
        encoding="utf-8",
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_config(Path("..") / "car" / "carslam.toml")
    assert cfg.transport.curve_server_secret_key_file == str(car / "keys" / "server.key_secret")
    assert cfg.transport.curve_allowed_clients_dir == str(car / "keys")
    assert cfg.daemon.state_dir == str(car / "state")
    # record_path is not a path=True setting: relative means inside the state directory
    assert cfg.can.record_path == "bus.log"
    security = server_security(cfg.transport)
    assert security is not None and len(security.allowed) == 2


def test_absolute_empty_and_mapping_paths_are_kept(tmp_path: Path) -> None:
    from carslam.config import config_from_mapping, load_config

    (tmp_path / "c.toml").write_text(
        '[transport]\ncurve_server_secret_key_file = "/etc/carslam/server.key_secret"\n',
        encoding="utf-8",
    )
    cfg = load_config(tmp_path / "c.toml")
    assert cfg.transport.curve_server_secret_key_file == "/etc/carslam/server.key_secret"
    assert cfg.transport.curve_allowed_clients_dir == ""
    assert cfg.daemon.state_dir == ""
    # a mapping with no file behind it: taken as given (the caller's working directory)
    cfg = config_from_mapping({"daemon": {"state_dir": "rel"}})
    assert cfg.daemon.state_dir == "rel"


def test_reading_a_config_does_not_import_the_can_stack(tmp_path: Path) -> None:
    """``carslam map --config`` reads every section; that must not load python-can, cantools and
    the DBC (~30 MB in a bare interpreter, 11 MB of a map run's measured peak RSS)."""
    import subprocess
    import sys

    cfg = tmp_path / "c.toml"
    cfg.write_text("[slam]\nparticles = 12\n[teleop]\nenabled = false\n[odometry]\n")
    code = (
        "import sys; from carslam.config import load_config; "
        f"c = load_config({str(cfg)!r}); assert c.slam.particles == 12; "
        "heavy = ('can', 'cantools', 'firmware_protocol.codec'); "
        "print(sorted(m for m in heavy if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_replace_sections_revalidates_and_keeps_the_rest() -> None:
    from carslam.config import config_from_mapping, replace_sections, with_values

    cfg = config_from_mapping({"can": {"channel": "vcan3"}}, "<t>")
    assert replace_sections(cfg, can={}, daemon={}) is cfg
    new = replace_sections(cfg, can={"interface": "virtual"}, daemon={"seed": 5})
    assert (new.can.interface, new.can.channel, new.daemon.seed) == ("virtual", "vcan3", 5)
    assert new.slam is cfg.slam and new.can is not cfg.can
    with pytest.raises(ConfigError, match=r"can\.bitrate"):
        replace_sections(cfg, can={"bitrate": -1})
    with pytest.raises(ConfigError, match=r"unknown key daemon\.nope"):
        replace_sections(cfg, daemon={"nope": 1})
    slam = with_values(cfg.slam, "slam", {"particles": 7})
    assert slam.particles == 7 and type(slam) is type(cfg.slam)
