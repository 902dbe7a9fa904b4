"""The explorer in the daemon drives through the command path a human uses; a human wins."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from carslam.daemon.explore import CLIENT, HOLD_LAST_S, ExploreDriver, GridFromOccupancy
from carslam.explore.config import ExploreConfig
from carslam.explore.planner import Path
from carslam.teleop import TeleopCommand, TeleopController
from carslam.teleop_config import TeleopConfig
from firmware_protocol.frames import DriveCmd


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


def _rise(ctl: TeleopController, t: float) -> DriveCmd:
    """The frame at ``t`` raises enable 0 -> 1: withheld (or enable 0) until an STM32_STATUS
    stamped after the last DRIVE_CMD comes in (6 ms after ``t``); then the frame 1 ms later."""
    held = ctl.drive_frame(t)
    assert held is None or held.enable == 0
    ctl.status_seen(t + 0.006)
    f = ctl.drive_frame(t + 0.007)
    assert f is not None
    return f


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
    frame = _rise(d.teleop, 0.03)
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
    assert _rise(d.teleop, 0.05).throttle_pct == -5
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


def test_while_a_plan_holds_the_explorer_the_last_command_is_repeated_then_the_car_held() -> None:
    d = _Daemon()
    drv = _driving(d)
    first = drv.tick(0.02)
    assert first is not None and first.throttle_pct > 0
    with drv._lock:  # what the explorer's thread holds while it plans
        rep = drv.tick(0.04)
        assert rep is not None and rep.throttle_pct == first.throttle_pct and rep.enable
        held = drv.tick(0.02 + HOLD_LAST_S + 0.02)
        assert held is not None and held.throttle_pct == 0 and held.enable
        assert held.steering_pct == first.steering_pct
    assert drv.counters["ticks_repeated"] == 1 and drv.counters["ticks_held"] == 1
    assert drv.tick(0.2) is not None and d.tx.taken[-1].client == CLIENT


def test_a_pause_on_the_loop_is_not_undone_by_the_planning_thread() -> None:
    d = _Daemon()
    drv = _driving(d)
    drv.tick(0.02)
    with drv._lock:  # a plan is running
        d.tx.take_command(TeleopCommand(seq=1, enable=True, client="laptop"))
        assert drv.state == "paused" and drv.explorer.state == "exploring"  # not synced yet
        drv.explorer.state = "returning"  # what the plan may decide meanwhile
        n = len(d.tx.taken)
        assert drv.tick(0.04) is None and len(d.tx.taken) == n  # nothing sent while paused
    assert drv.tick(0.06) is None
    assert drv.explorer.state == "paused" and drv.state == "paused"
    assert drv.human_overrides == 1


def test_pause_and_stop_send_one_neutral_command_at_once() -> None:
    d = _Daemon()
    drv = _driving(d)
    assert drv.tick(0.02) is not None
    assert drv.control("stop") == (True, "")
    last = d.tx.taken[-1]
    assert last.client == CLIENT and last.throttle_pct == 0 and not last.enable
    assert d.teleop.drive_frame(0.03).enable == 0  # the car stops now, not after the deadman
    assert drv.state == "stopped" and drv.tick(0.04) is None
    n = len(d.tx.taken)
    assert drv.control("pause") == (True, "") and len(d.tx.taken) == n  # nothing to neutralise
    assert drv.control("start") == (True, "") and drv.state == "exploring"


def test_start_is_refused_when_disabled_and_rearms_after_an_stm32_restart() -> None:
    d = _Daemon()
    off = ExploreDriver(d, ExploreConfig(enabled=False))
    assert off.control("start") == (False, "explore_disabled") and off.state == "idle"
    off.close()
    d.teleop.stm32_restarted()
    drv = ExploreDriver(d)
    assert drv.control("start") == (True, "")
    assert not d.teleop.rearm_required and drv.counters["rearms"] == 1
    rearm = d.tx.taken[-1]
    assert rearm.client == CLIENT and not rearm.enable  # enable 0 first: the re-arm rule
    d.teleop.stm32_restarted()  # while exploring: it pauses, a new start is needed
    drv.tick(0.1)
    assert drv.state == "paused" and drv.counters["rearm_pauses"] == 1


@dataclass
class _Scan:
    ranges_m: Any
    status: Any
    mount: tuple[float, float, float] = (0.1, 0.0, 0.0)
    t_s: float = 0.0

    def angles_rad(self) -> Any:
        return np.linspace(-np.pi, np.pi, len(self.ranges_m), endpoint=False)


@dataclass
class _Upd:
    pose: tuple[float, float, float]


def test_updates_run_on_the_explorers_thread_newest_first_and_keep_their_map() -> None:
    d = _Daemon()
    drv = ExploreDriver(d, threaded=True)
    seen: list[tuple[float, Any]] = []
    done = threading.Event()
    real = drv.explorer.on_scan

    def on_scan(t_s, pose, pts, grid=None):  # type: ignore[no-untyped-def]
        seen.append((t_s, grid))
        real(t_s, pose, pts, grid)
        if len(seen) == 2:
            done.set()

    drv.explorer.on_scan = on_scan  # type: ignore[method-assign]
    scan = _Scan(np.full(8, 2.0, np.float32), np.zeros(8, np.uint8))
    drv._on_scan_update(scan, _Upd((0.0, 0.0, 0.0)), -1.0)
    assert drv._next is None and not drv._busy  # idle: updates are not even queued
    drv.control("start")
    grid = GridFromOccupancy(np.zeros((40, 40), dtype=np.int8), (-1.0, -1.0), 0.05)
    with drv._lock:  # the first update waits for the lock on the thread
        for i in range(4):
            drv.grid = grid if i == 2 else None
            drv._on_scan_update(scan, _Upd((0.0, 0.0, 0.0)), float(i))
        assert drv.counters["scans_skipped"] == 2  # updates 1 and 2 were replaced by newer ones
    assert done.wait(10)
    assert [t for t, _ in seen] == [0.0, 3.0]  # the oldest (taken at once), then the newest
    assert seen[1][1] is grid  # the skipped update's map came along with the newest
    drv.close()
    assert drv._on_scan_update not in d.on_scan_update and d.tx.take_command == drv._take


def test_the_driven_poses_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    from carslam.explore import explorer as explorer_module

    monkeypatch.setattr(explorer_module, "MAX_DRIVEN", 5)
    ex = explorer_module.Explorer()
    for i in range(12):
        ex.on_scan(float(i), (0.1 * i, 0.0, 0.0), np.zeros((0, 2)))
    assert len(ex._driven) == 5 and ex._driven[-1][0] == pytest.approx(1.1)


def test_the_status_fits_the_explore_reply() -> None:
    from carslam.transport import schema

    drv = _driving(_Daemon())
    drv.tick(0.02)
    accepted, reason, state, counters = drv.request("status", "laptop")
    assert accepted and state == "exploring" and len(counters) <= schema.MAX_EXPLORE_COUNTERS
    reply = schema.ExploreReply(1, accepted, reason, state, counters)
    back = schema.decode(schema.encode(reply), max_bytes=1 << 16)
    assert isinstance(back, schema.ExploreReply) and back.counters["commands"] == 1
