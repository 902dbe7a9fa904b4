"""The SLAM benchmark's table logic (targets met / not met), without running SLAM."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from bench import slam


def _intel(**over: Any) -> dict[str, Any]:
    r = {
        "name": "intel",
        "particles": 30,
        "scans": 13631,
        "processed_scans": 13000,
        "trans_error_m_mean": 0.02,
        "trans_error_m_std": 0.01,
        "rot_error_deg_mean": 0.5,
        "rot_error_deg_std": 0.4,
        "cpu_ms_per_processed_scan": 12.0,
        "peak_rss_mb": 80.0,
        "wall_s_parent": 200.0,
    }
    r.update(over)
    return r


def test_row_targets() -> None:
    row = slam._row("intel", _intel())
    assert row["met"] == "met"
    assert row["trans_err_m"] == "0.0200+-0.0100"
    assert "cpu<=18ms" in row["targets"] and "rss<=100MB" in row["targets"]
    row = slam._row("intel", _intel(rot_error_deg_mean=0.9, peak_rss_mb=120.0))
    assert row["met"] == "NOT met: rot<=0.8deg, rss<=100MB"
    row = slam._row(
        "sim-small", {"avg_position_error_m": 0.06, "ate_rmse_m": 0.03, "peak_rss_mb": 50.0}
    )
    assert row["met"] == "NOT met: pos<=0.05m"
    assert row["pos_err_m/ATE_m"] == "0.0600/0.0300"


def test_main_with_fake_runner(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    monkeypatch.setattr(slam, "write_json", lambda name, payload: tmp_path / f"{name}.json")
    calls: list[str] = []

    def runner(name: str, work: Path, particles: int, seed: int, max_scans: int | None) -> Any:
        calls.append(name)
        return _intel() if name == "intel" else {"name": name, "error": "no data"}

    assert slam.main(["--only", "intel,aces"], runner=runner) == 0
    out = capsys.readouterr().out
    assert calls == ["intel", "aces"]
    assert "unavailable: no data" in out and "met" in out
    with pytest.raises(SystemExit):
        slam.main(["--only", "mars"], runner=runner)
