"""The thesis-style map plot: world, true path, the car as a triangle, and one lidar scan.

matplotlib is an optional dependency (``carslam[plot]``); it is imported here, lazily, with the
non-interactive Agg backend, so ``carslam sim --plot`` works without a display.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.errors import SimulationError
from carslam.sim.source import ScanSnapshot
from carslam.sim.world import World


def require_matplotlib() -> None:
    """Raise SimulationError (how to install it) when matplotlib is missing."""
    _pyplot()


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise SimulationError("--plot needs matplotlib: pip install 'carslam[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def scan_points_world(
    scan: ScanSnapshot, lidar_mount: tuple[float, float, float]
) -> npt.NDArray[np.float64]:
    """(m, 2) world points of the scan's returns, placed with the true poses and nominal mount."""
    n = scan.ranges_mm.size
    ok = scan.ranges_mm > 0
    poses = scan.poses[ok]
    r = scan.ranges_mm[ok].astype(np.float64) / 1000.0
    k = np.flatnonzero(ok)
    mx, my, myaw = lidar_mount
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    ox, oy = poses[:, 0] + c * mx - s * my, poses[:, 1] + s * mx + c * my
    a = poses[:, 2] + myaw + 2.0 * math.pi * k / n
    return np.column_stack([ox + r * np.cos(a), oy + r * np.sin(a)])


def plot_run(
    path: str | Path,
    world: World,
    truth_xy: npt.NDArray[np.float64],
    pose: tuple[float, float, float],
    scan: ScanSnapshot | None = None,
    lidar_mount: tuple[float, float, float] = (0.10, 0.0, 0.0),
    title: str = "",
) -> Path:
    """Write the plot to ``path`` (PNG) and return it."""
    plt = _pyplot()
    w, h = world.dimensions_m
    fig, ax = plt.subplots(figsize=(8.0, 8.0 * h / max(w, 1e-6) + 0.5))
    for x1, y1, x2, y2 in world.walls:
        ax.plot([x1, x2], [y1, y2], color="black", linewidth=1.5)
    if truth_xy.size:
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], color="tab:blue", linewidth=1.0, label="true path")
    if scan is not None:
        pts = scan_points_world(scan, lidar_mount)
        ax.scatter(pts[:, 0], pts[:, 1], s=4, color="tab:red", label="lidar scan")
    x, y, yaw = pose
    size = 0.3
    tri = np.array([[size, 0.0], [-0.4 * size, 0.5 * size], [-0.4 * size, -0.5 * size]])
    c, s = math.cos(yaw), math.sin(yaw)
    tri = tri @ np.array([[c, s], [-s, c]]) + (x, y)
    ax.fill(tri[:, 0], tri[:, 1], color="tab:green", label="car")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"world {world.name}")
    ax.legend(loc="upper right", fontsize="small")
    ax.grid(True, linewidth=0.3)
    out = Path(path)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out
