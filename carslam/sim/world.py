"""Worlds: a room as a set of wall segments (the thesis's form, and the recording contract's).

A world is ``{"dimensions": [width_m, height_m], "walls": [[x1, y1, x2, y2], ...],
"start_pose": [x_m, y_m, yaw_rad]}`` (docs/protocol.md, "Recorded data sets"): every wall is a
line segment in the world frame (metres, x right, y up, REP-103), an obstacle is the closed
polygon of its sides. The vehicle model and the lidar ray caster see nothing but these
segments. Four worlds are built in (``carslam/sim/worlds/*.json``): ``office`` (the thesis's test
room, 5.3 x 4.8 m, two cupboards dividing it, table legs) and ``small``, ``medium``, ``large`` in
the spirit of the thesis's three simulation maps; a user passes the path of their own file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError, SimulationError

WORLDS_PACKAGE = "carslam.sim"


def builtin_worlds() -> tuple[str, ...]:
    """Names of the built-in worlds."""
    folder = resources.files(WORLDS_PACKAGE).joinpath("worlds")
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json")))


@dataclass(frozen=True, eq=False)
class World:
    """A 2-D world of wall segments."""

    name: str
    dimensions_m: tuple[float, float]
    walls: npt.NDArray[np.float64]  #: (n, 4) rows x1, y1, x2, y2 in metres
    start_pose: tuple[float, float, float]  #: x_m, y_m, yaw_rad of the rear-axle centre
    description: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        walls = np.ascontiguousarray(self.walls, dtype=np.float64)
        if walls.ndim != 2 or walls.shape[1] != 4:
            raise SimulationError(f"world {self.name}: walls must be an (n, 4) array")
        object.__setattr__(self, "walls", walls)

    @property
    def n_walls(self) -> int:
        return int(self.walls.shape[0])

    def to_json_dict(self) -> dict[str, Any]:
        """The contract's world.json content (plus ``name`` and ``description``)."""
        doc: dict[str, Any] = {
            "name": self.name,
            "dimensions": [float(v) for v in self.dimensions_m],
            "walls": [[round(float(v), 6) for v in row] for row in self.walls],
            "start_pose": [float(v) for v in self.start_pose],
        }
        if self.description:
            doc["description"] = self.description
        doc.update(self.extra)
        return doc

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json_dict(), indent=1) + "\n", encoding="utf-8")

    def distance_to_walls(self, x_m: float, y_m: float) -> float:
        """Shortest distance from the point to any wall (metres)."""
        p = np.array([x_m, y_m])
        a, b = self.walls[:, 0:2], self.walls[:, 2:4]
        ab = b - a
        denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
        s = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
        closest = a + s[:, None] * ab
        return float(np.min(np.hypot(*(closest - p).T))) if self.n_walls else math.inf


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _numbers(value: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise InputError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))


def world_from_dict(doc: Any, source: str, name: str | None = None) -> World:
    """Validate a parsed world.json; errors name ``source`` and the key."""
    if not isinstance(doc, Mapping):
        raise InputError(f"{source}: a world must be a JSON object")
    for key in ("dimensions", "walls"):
        if key not in doc:
            raise InputError(f"{source}: missing key {key!r}")
    width, height = _numbers(doc["dimensions"], 2, f"{source}: dimensions")
    if width <= 0 or height <= 0:
        raise InputError(f"{source}: dimensions must be positive, got {[width, height]}")
    walls_doc = doc["walls"]
    if not isinstance(walls_doc, list) or not walls_doc:
        raise InputError(f"{source}: walls must be a non-empty list of [x1, y1, x2, y2]")
    rows = []
    for i, row in enumerate(walls_doc):
        vals = _numbers(row, 4, f"{source}: walls[{i}]")
        if vals[0] == vals[2] and vals[1] == vals[3]:
            raise InputError(f"{source}: walls[{i}] has zero length")
        rows.append(vals)
    if "start_pose" in doc:
        start = _numbers(doc["start_pose"], 3, f"{source}: start_pose")
    else:
        start = (width / 2.0, height / 2.0, 0.0)
    if "obstacles" in doc:  # moving people / boxes (carslam.sim.obstacles): checked here
        from carslam.sim.obstacles import parse_obstacles

        parse_obstacles(doc["obstacles"], source)
    known = {"name", "dimensions", "walls", "start_pose", "description"}
    extra = {k: v for k, v in doc.items() if k not in known}
    world = World(
        name=str(name or doc.get("name") or Path(source).stem),
        dimensions_m=(width, height),
        walls=np.array(rows, dtype=np.float64),
        start_pose=(start[0], start[1], start[2]),
        description=str(doc.get("description", "")),
        extra=extra,
    )
    return world


def load_world(name_or_path: str | Path) -> World:
    """A built-in world by name (``office``, ``small``, ``medium``, ``large``) or a world.json."""
    text = str(name_or_path)
    if text in builtin_worlds():
        ref = resources.files(WORLDS_PACKAGE).joinpath("worlds", f"{text}.json")
        return world_from_dict(json.loads(ref.read_text(encoding="utf-8")), f"world {text}", text)
    path = Path(text)
    if not path.is_file():
        raise SimulationError(
            f"unknown world {text!r}: not a built-in ({', '.join(builtin_worlds())}) "
            "and no such file"
        )
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}:{exc.lineno}: not valid JSON: {exc.msg}") from None
    return world_from_dict(doc, str(path))


def box_walls(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    """The four sides of an axis-aligned rectangle, counter-clockwise."""
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]
