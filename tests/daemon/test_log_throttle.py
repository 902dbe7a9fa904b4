"""An STM32 reset storm logs a few lines, counted, and every reset still requires a re-arm."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import make_config

from carslam.daemon import Daemon


def test_stm32_reset_storm_logs_a_few_lines(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    d = Daemon(make_config(), serve=False, state_dir=tmp_path, notify=lambda **k: False)

    class Info:
        state_name = "IDLE"
        fault_names: tuple[str, ...] = ()
        resets = 0

    info = Info()
    d.gateway.stm32_state = lambda: info  # type: ignore[method-assign,assignment,return-value]
    d.gateway.status_frames = lambda: 10  # type: ignore[method-assign]
    d.gateway.feed = lambda msg, now: ([], [])  # type: ignore[method-assign,assignment,return-value]
    with caplog.at_level(logging.WARNING, logger="carslam.daemon.core"):
        for i in range(1, 10_000):
            info.resets = i
            d._on_message(_Msg())  # type: ignore[arg-type]
    lines = [r for r in caplog.records if "restarted" in r.getMessage()]
    assert 1 <= len(lines) <= 16, len(lines)
    assert d.teleop.counters.rearms == 9_999 and d.teleop.rearm_required


class _Msg:
    timestamp = 1.0
