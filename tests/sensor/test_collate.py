"""OrderedMultiQueue: a scan waits for odometry up to its time, or for the stall timeout."""

from __future__ import annotations

import pytest

from carslam.sensor.collate import OrderedMultiQueue


def _queue(timeout_s: float = 0.5, capacity: int = 4) -> OrderedMultiQueue:
    q = OrderedMultiQueue(timeout_s=timeout_s)
    q.add_stream("odometry")
    q.add_stream("scan", waits_for=("odometry",), capacity=capacity)
    return q


def test_odometry_passes_at_once_scan_waits() -> None:
    q = _queue()
    assert [r.item for r in q.push("odometry", 1.00, "o1", now_s=1.001)] == ["o1"]
    assert q.push("scan", 1.05, "s1", now_s=1.06) == []
    assert [r.item for r in q.push("odometry", 1.04, "o2", now_s=1.061)] == ["o2"]
    released = q.push("odometry", 1.05, "o3", now_s=1.062)
    assert [(r.stream, r.item, r.forced) for r in released] == [
        ("odometry", "o3", False),
        ("scan", "s1", False),
    ]
    assert q.stats()["scan"]["released"] == 1 and q.stats()["scan"]["forced"] == 0


def test_release_order_is_time_order() -> None:
    q = _queue()
    q.push("scan", 2.0, "s2", now_s=2.1)
    q.push("scan", 1.0, "s1", now_s=2.1)
    out = q.push("odometry", 2.5, "o", now_s=2.2)
    assert [r.item for r in out] == ["s1", "s2", "o"]


def test_stalled_odometry_forces_release_after_timeout() -> None:
    q = _queue(timeout_s=0.5)
    q.push("odometry", 1.0, "o", now_s=1.0)
    assert q.push("scan", 1.2, "s", now_s=1.3) == []
    assert q.pop_ready(1.45) == []
    out = q.pop_ready(1.5)  # odometry silent for 0.5 s
    assert [(r.item, r.forced) for r in out] == [("s", True)]
    assert q.stats()["scan"]["forced"] == 1


def test_item_timeout_when_odometry_flows_but_lags() -> None:
    q = _queue(timeout_s=0.25)
    q.push("scan", 5.0, "s", now_s=5.0)
    now = 5.0
    for i in range(10):  # odometry keeps arriving but never reaches t = 5.0
        now = 5.0 + (i + 1) * 0.0625  # exact in binary
        out = q.push("odometry", 1.0 + i * 0.01, i, now_s=now)
        if any(r.stream == "scan" for r in out):
            break
    assert now == 5.25
    assert q.stats()["scan"]["forced"] == 1


def test_never_heard_dependency_gets_one_timeout() -> None:
    q = _queue(timeout_s=0.5)
    assert q.push("scan", 0.0, "s", now_s=0.0) == []
    assert q.pop_ready(0.49) == []
    assert [r.forced for r in q.pop_ready(0.5)] == [True]


def test_capacity_drops_oldest_and_counts() -> None:
    q = _queue(capacity=2)
    for i in range(4):
        q.push("scan", float(i), i, now_s=0.0)
    assert q.stats()["scan"]["dropped_full"] == 2
    out = q.push("odometry", 10.0, "o", now_s=0.1)
    assert [r.item for r in out if r.stream == "scan"] == [2, 3]


def test_late_item_dropped_and_counted() -> None:
    q = _queue()
    q.push("odometry", 3.0, "o", now_s=3.0)
    q.push("scan", 2.0, "s2", now_s=3.0)
    late = q.push("scan", 1.0, "s1", now_s=3.1)
    assert late == []
    assert q.stats()["scan"]["dropped_late"] == 1


def test_flush_releases_everything() -> None:
    q = _queue()
    q.push("scan", 1.0, "a", now_s=0.0)
    q.push("scan", 0.5, "b", now_s=0.0)
    out = q.flush()
    assert [r.item for r in out] == ["b", "a"] and all(r.forced for r in out)
    assert q.depth("scan") == 0


def test_bad_setup_refused() -> None:
    q = OrderedMultiQueue(timeout_s=1.0)
    with pytest.raises(ValueError, match="unknown stream"):
        q.add_stream("scan", waits_for=("odometry",))
    with pytest.raises(ValueError):
        OrderedMultiQueue(timeout_s=0.0)
    with pytest.raises(KeyError, match="nope"):
        q.push("nope", 0.0, None, now_s=0.0)
