"""Drive files, the pure-pursuit driver and the built-in tours."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from carslam.errors import InputError, SimulationError
from carslam.sim import kernels
from carslam.sim.drives import (
    STANDBY_S,
    START_S,
    CommandScript,
    DriveCommand,
    RouteDriver,
    builtin_drives,
    load_drive,
)
from carslam.sim.model import CarModel
from carslam.sim.source import SimSource
from carslam.sim.world import World, load_world

from .helpers import box_world


def test_command_script_semantics(tmp_path: Path) -> None:
    path = tmp_path / "cmds.csv"
    path.write_text("t,throttle,steering\n1.0,10,-20\n2.5,15.4,30\n4.0,0,0\n")
    d = load_drive(path)
    assert isinstance(d, CommandScript) and d.duration_s == 4.0 and d.name == "cmds"
    pose = (0.0, 0.0, 0.0)
    assert d.command(0.2, pose) == DriveCommand(0, 0, False)
    assert d.command(0.99, pose) == DriveCommand(0, 0, False)
    assert d.command(1.0, pose) == DriveCommand(10, -20, True)
    assert d.command(2.5, pose) == DriveCommand(15, 30, True)
    assert d.command(4.0, pose) == DriveCommand(0, 0, False)
    assert not d.finished(3.9) and d.finished(4.0)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("a,b,c\n1,2,3\n", ":1: header must be"),
        ("t,throttle,steering\n1,2\n", ":2: expected 3 values"),
        ("t,throttle,steering\n1,2,x\n", ":2: not a number"),
        ("t,throttle,steering\n1,2,3\n1,2,3\n", "times must increase"),
        ("t,throttle,steering\n1,200,3\n2,0,0\n", "within -100..100"),
        ("x,y,speed\n1,2,0\n2,2,0\n", "speeds must be positive"),
        ("t,throttle,steering\n", "no header or no rows"),
        ("x,y\n1,nan\n2,2\n", "finite"),
    ],
)
def test_bad_drive_files_name_file_and_line(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError) as exc:
        load_drive(path)
    assert str(path) in str(exc.value) and needle in str(exc.value)


def test_unknown_drive() -> None:
    with pytest.raises(SimulationError, match="unknown drive"):
        load_drive("nowhere")


def _follow(world: World, drive: RouteDriver, limit_s: float) -> tuple[np.ndarray, SimSource]:
    """Physics + driver only (no emulator): commands at 50 Hz, truth at 100 Hz."""
    src = SimSource(world, CarModel.from_profile("ideal"), drive)
    poses = []
    t = 0.0
    k = 0
    while t < limit_s and not drive.finished(t):
        src.step(t)
        if k % 2 == 0:
            cmd = src.host_command(t)
            assert cmd is not None
            src.apply_command(cmd.throttle_pct, cmd.steering_pct, cmd.enable)
        poses.append((t, *src.pose()))
        k += 1
        t = k * 0.01
    return np.array(poses), src


def test_pure_pursuit_follows_a_straight_line_and_stops_at_the_end() -> None:
    world = box_world(30.0, 10.0, (2.0, 4.0, 0.0))
    pts = np.column_stack([np.linspace(2.0, 22.0, 201), np.full(201, 5.0)])
    drive = RouteDriver(pts, np.full(201, 0.8), CarModel().car)
    poses, src = _follow(world, drive, 60.0)
    assert drive.done_at_s is not None
    late = poses[poses[:, 0] > START_S + 8.0]
    assert np.max(np.abs(late[:, 2] - 5.0)) < 0.05  # converged onto the line
    assert src.pose()[0] == pytest.approx(22.0, abs=0.4)
    assert abs(src.vehicle.v_m_s) < 0.05  # stood at the end


@pytest.mark.parametrize("name", ["office", "small", "medium", "large"])
def test_builtin_tour_covers_the_world_safely(name: str) -> None:
    world = load_world(name)
    drive = load_drive(name)
    assert isinstance(drive, RouteDriver)
    assert drive.duration_s <= 120.0  # the estimate (before driving) is within the spec too
    poses, src = _follow(world, drive, 200.0)
    assert drive.done_at_s is not None, f"tour {name} did not reach its end"
    assert 60.0 <= drive.duration_s <= 120.0  # docs/simulator.md: tours of ~60-120 s
    assert src.collisions == []
    # well clear of every wall
    step = poses[::10]
    clearance = [
        kernels.body_clearance(x, y, yaw, world.walls, 0.06, 0.34) for _, x, y, yaw in step
    ]
    assert min(clearance) > 0.2
    # it revisits places (a loop closes): a point passed again at least 20 s later
    xy, t = step[:, 1:3], step[:, 0]
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    later = (t[None, :] - t[:, None]) > 20.0
    assert np.any((d < 0.5) & later)
    # it moves through the world: the path's bounding box covers a good part of it
    w, h = world.dimensions_m
    span = np.ptp(xy[:, 0]) * np.ptp(xy[:, 1])
    assert span > 0.25 * w * h


def test_builtin_drives_exist() -> None:
    assert set(builtin_drives()) >= {"office", "small", "medium", "large", "circle"}
    assert STANDBY_S < START_S
    assert math.isfinite(load_drive("circle").duration_s)
