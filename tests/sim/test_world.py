"""Worlds: built-ins, the world.json contract, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from carslam.errors import InputError, SimulationError
from carslam.sim import kernels
from carslam.sim.world import builtin_worlds, load_world


def test_builtins_are_the_four_worlds() -> None:
    assert set(builtin_worlds()) >= {"office", "small", "medium", "large"}


@pytest.mark.parametrize("name", ["office", "small", "medium", "large"])
def test_builtin_world_is_sane(name: str) -> None:
    w = load_world(name)
    width, height = w.dimensions_m
    assert w.walls.shape[1] == 4 and w.n_walls >= 8
    # every wall inside the dimensions
    assert np.all(w.walls[:, [0, 2]] >= -1e-9) and np.all(w.walls[:, [0, 2]] <= width + 1e-9)
    assert np.all(w.walls[:, [1, 3]] >= -1e-9) and np.all(w.walls[:, [1, 3]] <= height + 1e-9)
    x, y, yaw = w.start_pose
    clearance = kernels.body_clearance(x, y, yaw, w.walls, 0.06, 0.34)
    assert clearance > 0.3
    # closed: a ray from the start in any direction hits a wall
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    r = np.empty(720)
    idx = np.empty(720, dtype=np.int64)
    kernels.cast_rays(np.full(720, x), np.full(720, y), ang, w.walls, r, idx)
    assert np.all(np.isfinite(r))


def test_office_is_the_thesis_room() -> None:
    assert load_world("office").dimensions_m == (5.3, 4.8)


def test_feature_count_grows() -> None:
    n = [load_world(name).n_walls for name in ("small", "medium", "large")]
    assert n == sorted(n) and n[0] < n[2]
    areas = [np.prod(load_world(name).dimensions_m) for name in ("small", "medium", "large")]
    assert areas == sorted(areas)


def test_round_trip_through_a_file(tmp_path: Path) -> None:
    w = load_world("small")
    w.save(tmp_path / "world.json")
    doc = json.loads((tmp_path / "world.json").read_text())
    assert set(doc) >= {"dimensions", "walls", "start_pose"}
    w2 = load_world(tmp_path / "world.json")
    np.testing.assert_allclose(w2.walls, w.walls, atol=1e-6)
    assert w2.start_pose == pytest.approx(w.start_pose)


@pytest.mark.parametrize(
    ("doc", "needle"),
    [
        ({"walls": [[0, 0, 1, 0]]}, "dimensions"),
        ({"dimensions": [1, 1]}, "walls"),
        ({"dimensions": [1, 1], "walls": [[0, 0, 1]]}, "walls[0]"),
        ({"dimensions": [1, 1], "walls": [[0, 0, 1, "a"]]}, "walls[0][3]"),
        ({"dimensions": [1, 1], "walls": [[0, 0, 0, 0]]}, "zero length"),
        ({"dimensions": [-1, 1], "walls": [[0, 0, 1, 0]]}, "positive"),
        ({"dimensions": [1, 1], "walls": [[0, 0, 1, 0]], "start_pose": [0, 0]}, "start_pose"),
    ],
)
def test_bad_world_names_file_and_key(tmp_path: Path, doc: dict, needle: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as exc:
        load_world(path)
    assert str(path) in str(exc.value) and needle in str(exc.value)


def test_bad_json_names_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{"dimensions": [1, 1],\n "walls": [}')
    with pytest.raises(InputError, match=r"bad.json:2"):
        load_world(path)


def test_unknown_world() -> None:
    with pytest.raises(SimulationError, match=r"unknown world 'nowhere'.*office"):
        load_world("nowhere")
