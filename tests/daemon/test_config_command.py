"""``carslam config check`` / ``defaults`` and the annotated example systemd/carslam.toml."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from carslam.cli import main
from carslam.commands.config import _toml_value, defaults_toml
from carslam.config import SECTIONS, build, config_from_mapping, section_class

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
        ("[explore]\nwheelbase_m = 9.0\n", "explore.wheelbase_m = 9.0 is above the maximum"),
        ("[odometry]\nwheelbase_m = 0.26\n", "odometry.wheelbase_m has moved: set [explore]"),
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


#: the sections docs/configuration.md documents key by key ([slam]: docs/slam.md)
DOCUMENTED = ("can", "odometry", "teleop", "daemon", "explore")


def _doc_rows(text: str, name: str) -> dict[str, tuple[str, tuple[float, float] | str]]:
    """key -> (default, range) of the table under ``## [name]`` in docs/configuration.md."""
    start = text.index(f"## [{name}]")
    end = text.find("\n## ", start + 1)
    rows = re.findall(r"^\| `([a-z_0-9]+)` \| `(.*?)` \|(.*?)\|", text[start:end], re.M)
    return {key: (default, _range(rng.strip())) for key, default, rng in rows}


def _number(text: str) -> float:
    """A documented bound: ``0.05``, ``1e9`` or ``2^50``."""
    base, _, exp = text.partition("^")
    return float(base) ** int(exp) if exp else float(base)


def _range(text: str) -> tuple[float, float] | str:
    lo, sep, hi = text.partition("..")
    return (_number(lo), _number(hi)) if sep and '"' not in text else text


def _code_range(meta: Mapping[str, Any]) -> tuple[float, float] | str:
    if meta.get("choices") is not None:
        return ", ".join(_toml_value(c) for c in meta["choices"])
    lo, hi = meta.get("min"), meta.get("max")
    return (float(lo), float(hi)) if lo is not None and hi is not None else ""


@pytest.mark.parametrize("name", DOCUMENTED)
def test_configuration_doc_gives_each_keys_default_and_range_as_the_code(name: str) -> None:
    """Every key of the section has a row, and its default and range are the code's (the
    tables are what ``carslam config defaults`` prints, so an edited default shows here)."""
    rows = _doc_rows((REPO / "docs" / "configuration.md").read_text(encoding="utf-8"), name)
    cls = section_class(name)
    defaults = build(cls, {}, name)
    fields = dataclasses.fields(cls)
    assert sorted(rows) == sorted(f.name for f in fields), f"docs/configuration.md [{name}]"
    wrong = []
    for f in fields:
        want = (_toml_value(getattr(defaults, f.name)), _code_range(f.metadata))
        if rows[f.name] != want:
            wrong.append(f"{name}.{f.name}: documented {rows[f.name]}, code {want}")
    assert not wrong, "docs/configuration.md:\n" + "\n".join(wrong)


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
