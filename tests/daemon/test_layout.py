"""The daemon package's boundaries: no command module, every filter it builds is closed, one
teleop command type from the wire to the controller, WATCHDOG_USEC read by sdnotify."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import make_config, unique_channel

from carslam.daemon import Daemon
from carslam.daemon.health import watchdog_period_s
from carslam.mapping.filter import SlamFilter


def test_the_daemon_imports_no_command_module() -> None:
    code = (
        "import sys, carslam.daemon\n"
        "bad = sorted(m for m in sys.modules if m.startswith('carslam.commands'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == ""


def test_every_filter_the_daemon_builds_is_closed(tmp_path: Path) -> None:
    built: list[Any] = []

    class Tracked(SlamFilter):
        closed = 0

        def close(self) -> None:
            self.closed += 1
            super().close()

    def factory(config: Any, seed: int) -> Tracked:
        f = Tracked(config, seed=seed)
        built.append(f)
        return f

    async def main() -> None:
        channel = unique_channel()
        bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        cfg = make_config(daemon={"warm_up_kernels": True})
        daemon = Daemon(
            cfg,
            bus=bus,
            serve=False,
            state_dir=tmp_path,
            notify=lambda **k: 0,
            slam_factory=factory,
        )
        task = asyncio.create_task(daemon.run())
        await asyncio.wait_for(daemon.ready.wait(), 120)
        assert [f.closed for f in built] == [0, 1]  # the warm-up filter at once
        daemon.request_stop()
        await task
        bus.shutdown()

    asyncio.run(main())
    assert len(built) == 2
    assert [f.closed for f in built] == [1, 1]


def test_one_teleop_command_type() -> None:
    from carslam import teleop
    from carslam.transport import schema

    assert schema.TeleopCommand is teleop.TeleopCommand
    wire = schema.encode(teleop.TeleopCommand(seq=3, throttle_pct=20, enable=True))
    cmd = schema.decode(wire, max_bytes=4096)
    assert isinstance(cmd, teleop.TeleopCommand)
    assert (cmd.seq, cmd.throttle_pct, cmd.enable, cmd.client) == (3, 20, True, "")


@pytest.mark.parametrize(
    ("configured", "env", "expected"),
    [
        (0.7, {"WATCHDOG_USEC": "10000000"}, 0.7),
        (0.0, {"WATCHDOG_USEC": "10000000"}, 5.0),
        (0.0, {"WATCHDOG_USEC": "40000"}, 0.05),
        (0.0, {}, 0.0),
        (0.0, {"WATCHDOG_USEC": "ten"}, 0.0),
        (0.0, {"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid() + 1)}, 0.0),
    ],
)
def test_watchdog_period_comes_from_sdnotify(
    monkeypatch: pytest.MonkeyPatch, configured: float, env: dict[str, str], expected: float
) -> None:
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert watchdog_period_s(configured) == pytest.approx(expected)
