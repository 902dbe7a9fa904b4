"""``carslam demo --explore``: the command line and explore.json's keys, exactly as named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from carslam.cli import main

KEYS = {
    "coverage",
    "collisions",
    "deadman_trips",
    "time_to_95_s",
    "path_length_m",
    "finished",
    "explore_cpu_cores",
}


@pytest.mark.slow
def test_demo_explore_writes_explore_json_and_the_map(tmp_path: Path) -> None:
    out = tmp_path / "out"
    rc = main(["demo", "--explore", "--world", "office", "--duration", "6", "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "explore.json").read_text())
    assert set(doc) == KEYS
    assert 0.3 < doc["coverage"] <= 1.0  # the first scans already see much of the room
    assert doc["collisions"] == 0 and doc["deadman_trips"] == 0
    assert doc["finished"] is False  # 6 s is not enough to finish and come back
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "recording" / "truth.csv").is_file()


def test_demo_explore_refuses_a_bad_duration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["demo", "--explore", "--duration", "-1", "--out", str(tmp_path)]) != 0
    assert "--duration must be positive" in capsys.readouterr().err
    assert not (tmp_path / "explore.json").exists()


@pytest.mark.slow
def test_demo_explore_live_explores_through_the_daemon_in_real_time(tmp_path: Path) -> None:
    out = tmp_path / "live"
    argv = ["demo", "--explore", "--live", "--world", "office", "--duration", "20", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 0
    doc = json.loads((out / "explore.json").read_text())
    assert set(doc) == KEYS
    assert doc["coverage"] >= 0.9 and doc["time_to_95_s"] is not None  # ~8 s in the office
    assert doc["collisions"] == 0 and doc["deadman_trips"] == 0
    assert doc["path_length_m"] > 2.0 and 0 < doc["explore_cpu_cores"] < 0.5
    details = json.loads((out / "explore-details.json").read_text())
    assert details["explorer"]["commands"] > 500 and details["explorer"]["update_errors"] == 0
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "recording" / "truth.csv").is_file()


def test_demo_live_goes_with_explore(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--live", "--out", str(tmp_path)]) == 2
    assert "--live goes with --explore" in capsys.readouterr().err
