"""Moving obstacles in the simulator: parsed from world.json, ray-cast, collided with, recorded."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from carslam.errors import InputError
from carslam.sim.drives import CommandScript
from carslam.sim.model import CarModel
from carslam.sim.obstacles import MovingObstacles, parse_obstacles
from carslam.sim.runner import run_offline
from carslam.sim.source import SimSource
from carslam.sim.world import box_walls, world_from_dict


def _world(obstacles: list[dict] | None) -> dict:
    doc = {
        "dimensions": [6.0, 4.0],
        "walls": box_walls(0.0, 0.0, 6.0, 4.0),
        "start_pose": [1.0, 2.0, 0.0],
    }
    if obstacles is not None:
        doc["obstacles"] = obstacles
    return doc


@pytest.mark.parametrize(
    "bad",
    [
        "x",
        [{"kind": "dog", "path": [[1, 1]]}],
        [{"path": []}],
        [{"path": [[1, "a"]]}],
        [{"path": [[1, 1]], "speed_m_s": -1}],
        [{"path": [[1, 1]], "colour": "red"}],
    ],
)
def test_bad_obstacles_are_refused_naming_the_key(bad: object) -> None:
    with pytest.raises(InputError, match="obstacles"):
        world_from_dict(_world(bad), "w.json")  # type: ignore[arg-type]


def test_a_person_walks_back_and_forth_at_its_speed() -> None:
    (o,) = parse_obstacles([{"path": [[1.0, 1.0], [3.0, 1.0]], "speed_m_s": 0.5}], "w")
    mo = MovingObstacles([o], np.zeros((0, 4)))
    far = (5.0, 3.5, 0.0)
    body = (0.06, 0.34, 0.095)
    for k in range(1, 41):
        mo.step(k * 0.1, far, body)
    assert math.isclose(mo.positions[0][0], 3.0, abs_tol=1e-9)  # 4 s at 0.5 m/s: the far end
    for k in range(41, 81):
        mo.step(k * 0.1, far, body)
    assert math.isclose(mo.positions[0][0], 1.0, abs_tol=1e-9)  # and back
    assert mo.walls.shape == (12, 4)
    assert len(mo.history) == 81


def test_the_lidar_sees_a_person_and_the_car_collides_with_a_box() -> None:
    world = world_from_dict(
        _world([{"kind": "box", "path": [[2.5, 2.0]], "size_m": 0.4}]), "w.json"
    )
    src = SimSource(world, CarModel(profile="ideal"))
    src.step(0.01)
    rev = src.lidar.start(0.01, 360)
    src.step(0.3)
    # bin 0 looks straight ahead from the lidar (x = 1.1 m): the box's face is at x = 2.3 m
    assert abs(rev.true_range_m[0] - 1.2) < 0.01
    # drive into it: the box stops the car like a wall
    script = CommandScript(np.array([[0.0, 0.0, 0.0], [0.5, 30.0, 0.0], [8.0, 0.0, 0.0]]))
    res = run_offline(world, CarModel(profile="ideal"), script, progress=False)
    assert len(res.collisions) == 1
    assert res.collisions[0]["x_m"] < 2.3 - 0.34 + 0.01


def test_no_obstacles_leaves_the_simulator_as_it_was(tmp_path: Path) -> None:
    plain = world_from_dict(_world(None), "w.json")
    empty = world_from_dict(_world([]), "w.json")
    for w in (plain, empty):
        src = SimSource(w)
        assert src.obstacles is None
        assert src.vehicle.walls is w.walls and src.lidar.walls is w.walls
    script = CommandScript(np.array([[0.0, 0.0, 0.0], [0.5, 20.0, 30.0], [4.0, 0.0, 0.0]]))
    run_offline(plain, CarModel(), script, progress=False, out_dir=tmp_path / "a")
    assert not (tmp_path / "a" / "obstacles.csv").exists()
    moving = world_from_dict(
        _world([{"path": [[4.5, 0.5], [4.5, 3.5]], "speed_m_s": 0.5}]), "w.json"
    )
    run_offline(moving, CarModel(), script, progress=False, out_dir=tmp_path / "b")
    rows = (tmp_path / "b" / "obstacles.csv").read_text().splitlines()
    assert rows[0] == "t,id,x,y" and len(rows) > 30
