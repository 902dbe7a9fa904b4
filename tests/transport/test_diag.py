"""ProcessStats measures this process's CPU between samples."""

from __future__ import annotations

import time

from carslam.transport.diag import ProcessStats


def test_busy_loop_shows_about_one_core() -> None:
    stats = ProcessStats()
    end = time.monotonic() + 0.3
    x = 0
    while time.monotonic() < end:
        x += 1
    s = stats.sample()
    # one thread spinning; the machine is shared, so only a loose lower bound
    assert 0.05 < s["cpu_cores"] <= 1.5
    assert s["rss_mb"] > 1 and s["threads"] >= 1
    time.sleep(0.2)
    assert stats.sample()["cpu_cores"] < 0.5  # idle since the last sample
