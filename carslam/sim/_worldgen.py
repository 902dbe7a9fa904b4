"""Regenerate the built-in worlds and their tours: ``python -m carslam.sim._worldgen``.

The JSON worlds in ``carslam/sim/worlds/`` and the route CSVs in ``carslam/sim/drives/`` are
package data written by this script, so the layouts stay reviewable as code. Routes are corner
polylines smoothed by Chaikin corner cutting (Chaikin 1974) and resampled every 0.1 m; the
pure-pursuit driver follows them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from carslam.sim.world import box_walls

HERE = Path(__file__).resolve().parent
Walls = list[list[float]]


def post(x: float, y: float, size: float = 0.04) -> Walls:
    """A square post (table leg, pillar) centred at (x, y)."""
    h = size / 2.0
    return box_walls(x - h, y - h, x + h, y + h)


def wall_with_doors(
    x0: float, y0: float, x1: float, y1: float, doors: list[tuple[float, float]]
) -> Walls:
    """A straight wall from (x0, y0) to (x1, y1) with gaps at the given fractions of length."""
    out: Walls = []
    length = math.hypot(x1 - x0, y1 - y0)
    cuts = [0.0]
    for a, b in sorted(doors):
        cuts += [a / length, b / length]
    cuts.append(1.0)
    for s0, s1 in zip(cuts[0::2], cuts[1::2]):
        if s1 > s0:
            out.append(
                [x0 + s0 * (x1 - x0), y0 + s0 * (y1 - y0), x0 + s1 * (x1 - x0), y0 + s1 * (y1 - y0)]
            )
    return out


def smooth(points: list[tuple[float, float]], corner_m: float = 0.6) -> np.ndarray:
    """Round every corner of the polyline, then resample every 0.1 m.

    Each interior vertex is replaced by two points ``corner_m`` before and after it (less on
    short segments), then four rounds of Chaikin corner cutting (end points kept) turn the
    result into a smooth curve whose corners have radii of about ``corner_m``.
    """
    p = np.asarray(points, dtype=float)
    cut = [p[0]]
    for i in range(1, len(p) - 1):
        d_in, d_out = p[i] - p[i - 1], p[i + 1] - p[i]
        l_in, l_out = np.hypot(*d_in), np.hypot(*d_out)
        a, b = min(corner_m, l_in / 2.5), min(corner_m, l_out / 2.5)
        cut += [p[i] - a * d_in / l_in, p[i] + b * d_out / l_out]
    cut.append(p[-1])
    p = np.asarray(cut)
    for _ in range(4):
        q = 0.75 * p[:-1] + 0.25 * p[1:]
        r = 0.25 * p[:-1] + 0.75 * p[1:]
        mid = np.empty((2 * len(q), 2))
        mid[0::2], mid[1::2] = q, r
        p = np.vstack([p[:1], mid, p[-1:]])
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(s[-1] / 0.1), 2)
    si = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(si, s, p[:, 0]), np.interp(si, s, p[:, 1])])


def office() -> tuple[dict, list[tuple[float, float]], float]:
    w, h = 5.3, 4.8
    walls = box_walls(0.0, 0.0, w, h)
    walls += box_walls(2.35, 1.25, 2.95, 2.40)  # cupboard 1 (1.15 x 0.6 m)
    walls += box_walls(2.35, 2.40, 2.95, 3.55)  # cupboard 2, back to back with 1: the divider
    for x in (0.10, 0.66):  # table against the left wall: 0.6 x 1.4 m, four legs
        for y in (1.60, 3.00):
            walls += post(x, y)
    walls += box_walls(4.85, 1.90, 5.30, 2.90)  # cabinet on the right wall
    walls += box_walls(4.70, 4.30, 5.30, 4.80)  # boxes in the top-right corner
    walls += box_walls(0.0, 4.35, 0.9, 4.80)  # shelf in the top-left corner
    walls += post(3.45, 2.45, 0.10)  # bin beside the cupboards
    ccw = [(4.05, 0.62), (4.05, 4.15), (1.3, 4.15), (1.3, 0.62)]
    route = [*ccw, *ccw[:-1]]
    # U-turn (teardrop) in the left half, then one clockwise loop
    route += [(1.3, 3.0), (1.85, 2.2), (1.55, 1.55), (1.0, 1.9), (1.3, 2.9)]
    route += [(1.3, 4.15), (4.05, 4.15), (4.05, 0.62), (1.4, 0.62)]
    world = {
        "name": "office",
        "description": "the thesis's test room: 5.3 x 4.8 m, two cupboards dividing it, table legs",
        "dimensions": [w, h],
        "walls": walls,
        "start_pose": [1.0, 0.62, 0.0],
    }
    return world, route, 0.45


def small() -> tuple[dict, list[tuple[float, float]], float]:
    w, h = 8.0, 6.0
    walls = box_walls(0.0, 0.0, w, h)
    walls += box_walls(2.6, 2.2, 5.4, 3.8)  # central island
    walls += box_walls(0.0, 4.6, 1.2, 6.0)  # cupboard top-left
    walls += box_walls(6.9, 0.0, 8.0, 1.0)  # cupboard bottom-right
    walls += box_walls(3.6, 5.6, 4.8, 6.0)  # radiator niche on the top wall
    walls += post(0.8, 0.8, 0.25)
    walls += post(7.2, 5.2, 0.25)
    walls += [[0.0, 2.4, 0.6, 2.4], [0.6, 2.4, 0.6, 3.0]]  # low wall stub on the left
    loop = [(1.6, 1.1), (6.2, 1.1), (6.2, 4.8), (1.6, 4.8)]
    route = [*loop, *loop, (1.6, 1.1), (5.2, 1.1)]
    route += [(6.4, 2.0), (7.3, 3.0), (6.6, 3.8), (6.2, 2.6), (6.2, 1.1)]  # teardrop, then CW
    route += [(1.6, 1.1), (1.6, 4.8), (4.0, 4.8)]
    world = {
        "name": "small",
        "description": "8 x 6 m room with a central island, cupboards and pillars",
        "dimensions": [w, h],
        "walls": walls,
        "start_pose": [1.6, 2.6, -math.pi / 2],
    }
    return world, route, 0.5


def medium() -> tuple[dict, list[tuple[float, float]], float]:
    w, h = 14.0, 10.0
    walls = box_walls(0.0, 0.0, w, h)
    walls += box_walls(5.0, 3.5, 9.0, 6.5)  # stairwell block in the middle
    walls += wall_with_doors(0.0, 5.0, 5.0, 5.0, [(2.0, 3.4)])  # west rooms: door x 2.0..3.4
    walls += wall_with_doors(9.0, 5.0, 14.0, 5.0, [(1.6, 3.0)])  # east rooms: x 10.6..12.0
    walls += wall_with_doors(7.0, 0.0, 7.0, 3.5, [(1.0, 2.4)])  # south rooms: y 1.0..2.4
    walls += wall_with_doors(7.0, 6.5, 7.0, 10.0, [(1.1, 2.5)])  # north rooms: y 7.6..9.0
    walls += box_walls(0.0, 0.0, 1.0, 2.0)  # SW cupboard
    walls += box_walls(12.5, 8.4, 14.0, 10.0)  # NE shelf
    walls += box_walls(3.0, 8.8, 4.6, 10.0)  # N desk
    walls += box_walls(10.0, 0.0, 11.8, 0.7)  # S bench
    walls += post(3.5, 0.9, 0.3) + post(12.4, 7.0, 0.3) + post(12.8, 2.6, 0.3)
    walls += [[0.0, 7.0, 1.2, 7.0], [13.0, 3.8, 14.0, 3.8], [4.2, 0.0, 4.2, 0.6]]
    loop = [
        (2.7, 1.7), (5.6, 1.7), (8.4, 1.7), (11.3, 1.7), (11.3, 4.0), (11.3, 6.0),
        (11.3, 8.3), (8.4, 8.3), (5.6, 8.3), (2.7, 8.3), (2.7, 6.0), (2.7, 4.0),
    ]  # fmt: skip
    route = [*loop, (2.7, 1.7), (5.6, 1.7), (8.4, 1.7), (11.3, 1.7), (11.3, 4.0)]
    world = {
        "name": "medium",
        "description": "14 x 10 m floor: four rooms with doors around a stairwell block",
        "dimensions": [w, h],
        "walls": walls,
        "start_pose": [2.7, 3.4, -math.pi / 2],
    }
    return world, route, 0.6


def large() -> tuple[dict, list[tuple[float, float]], float]:
    w, h = 30.0, 20.0
    walls = box_walls(0.0, 0.0, w, h)
    # the long corridor along the bottom (y 0..2.2): plain walls, deliberately featureless
    walls += wall_with_doors(0.0, 2.2, 30.0, 2.2, [(3.2, 4.6), (26.6, 28.0)])
    walls += wall_with_doors(6.0, 2.2, 6.0, 20.0, [(4.0, 5.6), (12.0, 13.6)])  # y 6.2/14.2
    walls += wall_with_doors(24.0, 2.2, 24.0, 20.0, [(8.0, 9.6), (14.2, 15.8)])  # y 10.2/16.4
    walls += wall_with_doors(6.0, 11.0, 24.0, 11.0, [(2.0, 3.6), (14.0, 15.6)])  # x 8/20
    walls += box_walls(10.0, 5.0, 19.0, 7.6)  # central block of the south hall
    walls += box_walls(11.0, 13.0, 13.0, 15.5)  # archive shelves in the north hall
    walls += box_walls(16.0, 13.0, 17.5, 15.5)
    walls += post(8.0, 17.5, 0.4) + post(15.0, 18.0, 0.4) + post(21.5, 13.0, 0.4)
    walls += post(21.5, 4.0, 0.4) + post(8.0, 4.0, 0.4)
    walls += box_walls(0.0, 9.0, 1.2, 11.0) + box_walls(26.5, 18.0, 30.0, 20.0)
    walls += box_walls(0.0, 17.5, 2.0, 20.0) + box_walls(28.5, 6.0, 30.0, 8.0)
    walls += [[4.5, 12.0, 6.0, 12.0], [24.0, 6.0, 25.5, 6.0], [28.4, 14.0, 30.0, 14.0]]
    # west strip -> corridor east -> east strip north -> north hall -> south hall -> west strip
    # (the loop closes only here, late) -> back into the corridor; <= 120 s at 0.9 m/s
    route = [
        (3.9, 3.6), (3.9, 1.1), (8.0, 1.1), (16.0, 1.1), (24.0, 1.1), (27.3, 1.1),
        (27.3, 3.6), (27.0, 10.0), (27.0, 17.2), (25.2, 17.2), (22.8, 17.2), (19.0, 17.2),
        (19.0, 12.0), (20.8, 12.0), (20.8, 10.0), (20.8, 9.2), (14.0, 9.2), (8.8, 9.2),
        (8.0, 7.0), (6.0, 7.0), (3.2, 7.0), (3.2, 13.2), (3.2, 15.0), (3.5, 15.0),
        (3.9, 13.0), (3.9, 8.0), (3.9, 3.6), (3.9, 1.1), (5.0, 1.1),
    ]  # fmt: skip
    world = {
        "name": "large",
        "description": "30 x 20 m building: a long featureless corridor and a loop closing late",
        "dimensions": [w, h],
        "walls": walls,
        "start_pose": [3.9, 6.0, -math.pi / 2],
    }
    return world, route, 0.9


def write_all() -> None:
    for make in (office, small, medium, large):
        world, corners, speed = make()
        name = world["name"]
        (HERE / "worlds" / f"{name}.json").write_text(
            json.dumps({**world, "walls": [[round(v, 4) for v in r] for r in world["walls"]]})
            + "\n",
            encoding="utf-8",
        )
        path = smooth([tuple(world["start_pose"][:2]), *corners])
        lines = ["x,y,speed"] + [f"{x:.3f},{y:.3f},{speed:.2f}" for x, y in path]
        (HERE / "drives" / f"{name}.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    write_all()
