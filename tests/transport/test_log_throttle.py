"""Storms of rejections log a few lines, not one each (unknown CURVE keys here; STM32 reset
storms in tests/daemon/test_log_throttle.py)."""

from __future__ import annotations

import logging
from collections import Counter

import pytest

from carslam.transport.curve import _AllowList


def test_unknown_curve_keys_log_a_few_lines(caplog: pytest.LogCaptureFixture) -> None:
    stats: Counter[str] = Counter()
    allow = _AllowList(frozenset({b"good" * 10}), stats)
    with caplog.at_level(logging.WARNING, logger="carslam.transport.curve"):
        for i in range(385):
            assert not allow.callback("*", f"{i:040d}".encode())
        assert allow.callback("*", b"good" * 10)
    assert stats["curve_denied"] == 385 and stats["curve_allowed"] == 1
    assert 1 <= len(caplog.records) <= 10
