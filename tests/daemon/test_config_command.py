"""``carslam config check`` / ``defaults`` and the annotated example systemd/carslam.toml."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from carslam.cli import main
from carslam.commands.config import defaults_toml
from carslam.config import SECTIONS, config_from_mapping, section_class

REPO = Path(__file__).resolve().parents[2]


def test_check_ok_prints_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[can]\nchannel = "vcan0"\n[slam]\ncpu_budget_cores = 0.5\n', encoding="utf-8")
    assert main(["config", "check", str(f)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"OK {f}")
    assert 'can.channel = "vcan0"' in out and "0.5 cores" in out
    assert "2 value(s) differ" in out


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[can]\nchanel = 1\n", "unknown key can.chanel"),
        ("[odometry]\nwheelbase_m = 9.0\n", "odometry.wheelbase_m = 9.0 is above the maximum"),
        ("[teleop]\ndeadman_s = 'soon'\n", "teleop.deadman_s: expected a number"),
        ("[daemon]\nslam_queue_size = 0\n", "daemon.slam_queue_size = 0 is below the minimum"),
        ("[nope]\n", "unknown section [nope]"),
        ("[can\n", "not valid TOML"),
        (
            "[transport]\nrouter_endpoint = 'tcp://0.0.0.0:7701'\nteleop_enabled = true\n",
            "CURVE",
        ),
    ],
)
def test_check_refuses_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, needle: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text, encoding="utf-8")
    assert main(["config", "check", str(f)]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(f) in err


def test_missing_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["config", "check", str(tmp_path / "none.toml")]) == 2
    assert "no such config file" in capsys.readouterr().err


def test_defaults_cover_every_key_and_load_back() -> None:
    data = tomllib.loads(defaults_toml())
    assert set(data) == set(SECTIONS)
    for name in SECTIONS:
        keys = {f.name for f in dataclasses.fields(section_class(name))}
        assert set(data[name]) == keys, name
    config_from_mapping(data, "defaults")


def test_example_config_has_every_section_and_key_and_checks_ok(
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = REPO / "systemd" / "carslam.toml"
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    assert set(data) == set(SECTIONS)
    for name in ("can", "odometry", "teleop", "daemon"):  # the other sections' owners add keys
        keys = {f.name for f in dataclasses.fields(section_class(name))}
        assert set(data[name]) == keys, f"run `carslam config example > {path}`"
    assert main(["config", "check", str(path)]) == 0
    cfg = config_from_mapping(data, str(path))
    assert cfg.can.interface == "socketcan" and cfg.can.channel == "can0"
    assert "OK" in capsys.readouterr().out


def test_configuration_doc_lists_every_key_of_the_daemon_sections() -> None:
    text = (REPO / "docs" / "configuration.md").read_text(encoding="utf-8")
    for name in ("can", "odometry", "teleop", "daemon"):
        assert f"## [{name}]" in text
        for f in dataclasses.fields(section_class(name)):
            assert f"| `{f.name}` |" in text, f"docs/configuration.md lacks {name}.{f.name}"


def test_example_command_is_the_example_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "example"]) == 0
    text = capsys.readouterr().out
    data = tomllib.loads(text)
    for name in SECTIONS:
        keys = {f.name for f in dataclasses.fields(section_class(name))}
        assert set(data[name]) == keys
    assert "# car: default 0.0" in text  # slam.cpu_budget_cores
    # the shipped example is this output (regenerate: carslam config example > systemd/...)
    shipped = (REPO / "systemd" / "carslam.toml").read_text(encoding="utf-8")
    assert shipped == text, "systemd/carslam.toml is stale: carslam config example > it"
