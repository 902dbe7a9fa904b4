"""``python -m bench sweep``: a tiny sweep of short Intel stretches on a Dask LocalCluster,
then resumed with one more seed (only the new jobs run)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from bench import sweep

pytest.importorskip("dask.distributed")


def test_grid_and_jobs(tmp_path: Path) -> None:
    grid = sweep.parse_grid(["particles=1,2", "loop_search_margin=6.5", "match_residual=line"])
    assert grid == [
        ("particles", [1, 2]),
        ("loop_search_margin", [6.5]),
        ("match_residual", ["line"]),
    ]
    log = tmp_path / "x.clf"
    log.write_text("")
    (tmp_path / "x.relations").write_text("")
    jobs = sweep.make_jobs([str(log)], [0, 3], grid, tmp_path / "w", 10)
    assert len(jobs) == 4
    assert {j["seed"] for j in jobs} == {0, 3}
    assert jobs[0]["relations"].endswith("x.relations")
    assert len({j["out"] for j in jobs}) == 4  # one folder per job
    with pytest.raises(SystemExit):
        sweep.parse_grid(["particles"])


@pytest.mark.slow
def test_sweep_on_a_local_cluster_resumes(tmp_path: Path, intel_dataset: tuple[Path, Path]) -> None:
    log, _ = intel_dataset
    work, results = tmp_path / "work", tmp_path / "results"
    argv = ["--logs", str(log), "--set", "particles=1,2", "--max-scans", "300"]
    argv += ["--work", str(work), "--results", str(results), "--workers", "2"]
    assert sweep.main([*argv, "--seeds", "0"]) == 0
    doc = json.loads((results / "sweep.json").read_text())
    assert doc["jobs"] == 2 and doc["jobs_run"] == 2
    rows = doc["rows"]
    assert sorted(r["particles"] for r in rows) == [1, 2]
    for r in rows:
        assert r["scans"] == 300 and r["relations_used"] > 0
        assert 0.0 <= r["trans_error_m_mean"] < 0.5
        assert r["consistent"] in (True, False) and r["peak_rss_mb"] > 10
    done = {p: p.stat().st_mtime_ns for p in work.rglob("job.json")}
    assert len(done) == 2
    # resumed with a second seed: the two finished jobs are not run again
    assert sweep.main([*argv, "--seeds", "0,1"]) == 0
    doc = json.loads((results / "sweep.json").read_text())
    assert doc["jobs"] == 4 and doc["jobs_run"] == 2 and doc["jobs_resumed"] == 2
    assert {p: p.stat().st_mtime_ns for p in done} == done
    with (results / "sweep.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 4 and {r["seed"] for r in table} == {"0", "1"}
    assert (results / "sweep.png").stat().st_size > 1000
