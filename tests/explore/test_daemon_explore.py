"""The explorer in the daemon drives through the command path a human uses; a human wins."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from carslam.daemon.explore import CLIENT, ExploreDriver, GridFromOccupancy
from carslam.explore.planner import Path
from carslam.teleop import TeleopCommand, TeleopController
from carslam.teleop_config import TeleopConfig


@dataclass
class _Tx:
    teleop: TeleopController
    now: list[float]
    taken: list[TeleopCommand] = field(default_factory=list)

    def take_command(self, cmd: TeleopCommand) -> bool:
        self.taken.append(cmd)
        return self.teleop.command(cmd, self.now[0])


class _Daemon:
    """The parts of :class:`carslam.daemon.Daemon` the driver uses, with the real controller."""

    def __init__(self) -> None:
        self.clock = [0.0]
        self.teleop = TeleopController(TeleopConfig())
        self.tx = _Tx(self.teleop, self.clock)
        self.on_pose: list[Any] = []
        self.on_scan_update: list[Any] = []
        self.degraded_reasons: tuple[str, ...] = ()
        self.slam = None

    def now(self) -> float:
        return self.clock[0]

    def take_command(self, cmd: TeleopCommand) -> bool:
        return self.tx.take_command(cmd)


def _driving(d: _Daemon) -> ExploreDriver:
    drv = ExploreDriver(d)
    ex = drv.explorer
    grid = GridFromOccupancy(np.zeros((80, 120), dtype=np.int8), (-1.0, -2.0), 0.05)
    drv._on_pose(0.0, (0.0, 0.0, 0.0))
    ex.on_scan(0.0, (0.0, 0.0, 0.0), np.zeros((0, 2)), grid)
    drv.control("start")
    pts = np.column_stack([np.linspace(0, 3, 61), np.zeros(61), np.zeros(61), np.ones(61)])
    ex.follower.set_path(Path(pts, 3.0, 0))
    return drv


def test_commands_go_through_the_controller_as_the_explore_client() -> None:
    d = _Daemon()
    drv = _driving(d)
    d.clock[0] = 0.02
    cmd = drv.tick(0.02)
    assert cmd is not None and cmd.client == CLIENT and cmd.enable and cmd.throttle_pct > 0
    assert d.tx.taken[-1] is cmd
    frame = d.teleop.drive_frame(0.03)
    assert frame.enable and frame.throttle_pct == cmd.throttle_pct
    # the controller's deadman still applies: no tick for 0.3 s -> throttle 0
    assert d.teleop.drive_frame(0.35).throttle_pct == 0


def test_a_human_command_pauses_the_explorer_and_wins() -> None:
    d = _Daemon()
    drv = _driving(d)
    drv.tick(0.02)
    human = TeleopCommand(seq=1, throttle_pct=-5, steering_pct=0, enable=True, client="laptop")
    d.tx.take_command(human)
    assert drv.explorer.state == "paused" and drv.human_overrides == 1
    assert drv.tick(0.04) is None  # the explorer sends nothing while paused
    assert d.teleop.drive_frame(0.05).throttle_pct == -5
    drv.control("start")
    assert drv.explorer.state == "exploring"


def test_an_estop_pauses_the_explorer_and_degraded_stops_the_car() -> None:
    d = _Daemon()
    drv = _driving(d)
    d.degraded_reasons = ("slam_stalled",)
    cmd = drv.tick(0.02)
    assert cmd is not None and cmd.throttle_pct == 0
    d.degraded_reasons = ()
    d.tx.take_command(TeleopCommand(seq=5, estop=True, client="laptop"))
    assert drv.explorer.state == "paused"  # paused by the human's command itself
    drv.control("start")
    assert drv.tick(0.05) is None and drv.explorer.state == "paused"  # the latch holds it
    assert d.teleop.drive_frame(0.06).throttle_pct == 0
