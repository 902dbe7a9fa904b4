"""Moving obstacles of a world: people and boxes walking a path (world.json ``obstacles``).

A world.json may list, beside its walls (additive: a world without the key is unchanged)::

    "obstacles": [
      {"kind": "person", "path": [[1.0, 1.0], [4.0, 1.0]], "speed_m_s": 0.8},
      {"kind": "box", "path": [[2, 3], [2, 1]], "speed_m_s": 0.3, "size_m": 0.4,
       "start_s": 5.0, "loop": false}
    ]

``kind``: ``person`` (a circle of ``radius_m``, default 0.2 m, drawn as a 12-gon) or ``box``
(a square of side ``size_m``, default 0.4 m); ``path``: at least one point (one point: it
stands); ``speed_m_s`` (default 0.8) along the path from ``start_s`` (default 0; it stands at
the first point before), back and forth (``loop`` true, the default) or once.  Their outlines
are segments added to the walls at every simulation step, so the lidar ray-casts them and the
car collides with them like with walls.  Pedestrians are polite: one whose next step would
bring it within ``YIELD_M`` of the car's body waits (a person does not walk into a car; a car
that drives into a person is still a collision), and after ``YIELD_WAIT_S`` turns back.
Their true positions are recorded at 10 Hz (:attr:`MovingObstacles.history`;
``obstacles.csv`` of a recording).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError

FloatArray = npt.NDArray[np.float64]
YIELD_M = 0.15
YIELD_WAIT_S = 2.0
HISTORY_PERIOD_S = 0.1
PERSON_SIDES = 12
KEYS = {"kind", "path", "speed_m_s", "radius_m", "size_m", "start_s", "loop", "name"}


@dataclass
class Obstacle:
    kind: str
    path: FloatArray  #: (n, 2)
    speed_m_s: float
    size_m: float  #: radius (person) or side (box)
    start_s: float
    loop: bool
    s_m: float = 0.0  #: distance walked along the (back-and-forth) path
    waited_s: float = 0.0  #: how long it has been waiting for the car

    def __post_init__(self) -> None:
        d = np.hypot(*np.diff(self.path, axis=0).T) if len(self.path) > 1 else np.zeros(0)
        self.cum = np.concatenate([[0.0], np.cumsum(d)])
        self.length_m = float(self.cum[-1])

    def position_at(self, s_m: float) -> tuple[float, float]:
        if self.length_m <= 0.0:
            return float(self.path[0, 0]), float(self.path[0, 1])
        if self.loop:
            period = 2.0 * self.length_m
            u = s_m % period
            if u > self.length_m:
                u = period - u
        else:
            u = min(s_m, self.length_m)
        i = int(np.searchsorted(self.cum, u, side="right")) - 1
        i = min(max(i, 0), len(self.path) - 2)
        f = (u - self.cum[i]) / max(self.cum[i + 1] - self.cum[i], 1e-12)
        p = self.path[i] + f * (self.path[i + 1] - self.path[i])
        return float(p[0]), float(p[1])

    def outline(self, x: float, y: float) -> FloatArray:
        """(k, 4) segments of the outline at (x, y)."""
        if self.kind == "person":
            a = np.linspace(0.0, 2.0 * math.pi, PERSON_SIDES + 1)
            px, py = x + self.size_m * np.cos(a), y + self.size_m * np.sin(a)
        else:
            h = 0.5 * self.size_m
            px = np.array([x - h, x + h, x + h, x - h, x - h])
            py = np.array([y - h, y - h, y + h, y + h, y - h])
        return np.column_stack([px[:-1], py[:-1], px[1:], py[1:]])

    @property
    def reach_m(self) -> float:
        """Radius of a circle around the centre that holds the outline."""
        return self.size_m if self.kind == "person" else self.size_m * math.sqrt(0.5)


def _num(v: Any, where: str, lo: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise InputError(f"{where}: expected a finite number, got {v!r}")
    if lo is not None and v < lo:
        raise InputError(f"{where}: must be >= {lo}, got {v!r}")
    return float(v)


def parse_obstacles(doc: Any, source: str) -> list[Obstacle]:
    """Validate a world.json's ``obstacles`` list (errors name the source and the key)."""
    if not isinstance(doc, list):
        raise InputError(f"{source}: obstacles must be a list")
    out = []
    for i, o in enumerate(doc):
        where = f"{source}: obstacles[{i}]"
        if not isinstance(o, Mapping):
            raise InputError(f"{where}: must be an object")
        unknown = set(o) - {
            "kind",
            "path",
            "speed_m_s",
            "radius_m",
            "size_m",
            "start_s",
            "loop",
            "name",
        }
        if unknown:
            raise InputError(f"{where}: unknown key {sorted(unknown)[0]!r}")
        kind = o.get("kind", "person")
        if kind not in ("person", "box"):
            raise InputError(f"{where}.kind: 'person' or 'box', got {kind!r}")
        path = o.get("path")
        if not isinstance(path, list) or not path:
            raise InputError(f"{where}.path: a non-empty list of [x, y]")
        pts = []
        for j, p in enumerate(path):
            if not isinstance(p, list | tuple) or len(p) != 2:
                raise InputError(f"{where}.path[{j}]: expected [x, y], got {p!r}")
            pts.append((_num(p[0], f"{where}.path[{j}]"), _num(p[1], f"{where}.path[{j}]")))
        size_key = "radius_m" if kind == "person" else "size_m"
        size = _num(o.get(size_key, 0.2 if kind == "person" else 0.4), f"{where}.{size_key}", 0.01)
        out.append(
            Obstacle(
                kind=kind,
                path=np.array(pts, dtype=np.float64),
                speed_m_s=_num(o.get("speed_m_s", 0.8), f"{where}.speed_m_s", 0.0),
                size_m=size,
                start_s=_num(o.get("start_s", 0.0), f"{where}.start_s", 0.0),
                loop=bool(o.get("loop", True)),
            )
        )
    return out


def _capsule_distance(
    x: float, y: float, pose: tuple[float, float, float], rear_m: float, front_m: float
) -> float:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = x - pose[0], y - pose[1]
    along = min(max(c * dx + s * dy, -rear_m), front_m)
    return math.hypot(dx - along * c, dy - along * s)


class MovingObstacles:
    """Every moving obstacle of a world, stepped with the simulation (see the module doc)."""

    def __init__(self, obstacles: list[Obstacle], static_walls: FloatArray) -> None:
        self.obstacles = obstacles
        self.static_walls = static_walls
        self.t_s = 0.0
        self.history: list[tuple[float, int, float, float]] = []
        self._next_history_s = 0.0
        self.positions = [o.position_at(0.0) for o in obstacles]
        self.walls = self._walls()
        self._record(0.0)

    @classmethod
    def from_world(cls, world: Any) -> MovingObstacles | None:
        doc = world.extra.get("obstacles") if world.extra else None
        if not doc:
            return None
        return cls(parse_obstacles(doc, f"world {world.name}"), world.walls)

    def _walls(self) -> FloatArray:
        parts = [self.static_walls]
        for o, (x, y) in zip(self.obstacles, self.positions):
            parts.append(o.outline(x, y))
        return np.ascontiguousarray(np.concatenate(parts))

    def _record(self, t_s: float) -> None:
        while t_s + 1e-9 >= self._next_history_s:
            for i, (x, y) in enumerate(self.positions):
                self.history.append((round(self._next_history_s, 3), i, x, y))
            self._next_history_s += HISTORY_PERIOD_S

    def step(
        self, t_s: float, car_pose: tuple[float, float, float], body: tuple[float, float, float]
    ) -> FloatArray:
        """Move to ``t_s``; returns the walls with the obstacles' outlines (static first)."""
        dt = t_s - self.t_s
        if dt <= 0.0:
            return self.walls
        rear, front, half = body
        for i, o in enumerate(self.obstacles):
            if t_s < o.start_s or o.speed_m_s <= 0.0:
                continue
            walk = o.speed_m_s * min(dt, t_s - o.start_s)
            nx, ny = o.position_at(o.s_m + walk)
            gap = _capsule_distance(nx, ny, car_pose, rear, front) - half - o.reach_m
            ox, oy = self.positions[i]
            now_gap = _capsule_distance(ox, oy, car_pose, rear, front) - half - o.reach_m
            if gap < YIELD_M and gap < now_gap:
                # polite: wait for the car; after YIELD_WAIT_S turn back along the path
                o.waited_s += dt
                if o.waited_s > YIELD_WAIT_S and o.loop and o.length_m > 0.0:
                    o.s_m = 2.0 * o.length_m - (o.s_m % (2.0 * o.length_m))
                    o.waited_s = 0.0
                continue
            o.waited_s = 0.0
            o.s_m += walk
            self.positions[i] = (nx, ny)
        self.t_s = t_s
        self.walls = self._walls()
        self._record(t_s)
        return self.walls

    def csv_text(self) -> str:
        lines = ["t,id,x,y"]
        lines += [f"{t:.3f},{i},{x:.4f},{y:.4f}" for t, i, x, y in self.history]
        return "\n".join(lines) + "\n"
