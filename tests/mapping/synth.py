"""Synthetic worlds for the mapping tests: a ray caster against line segments."""

from __future__ import annotations

import math

import numpy as np

from carslam.sensor.types import BinStatus, LaserScan, OdometryPose


def room_segments() -> np.ndarray:
    """An 8 m x 6 m room with a box and a pillar: (k, 4) segments x0 y0 x1 y1."""
    walls = [
        (-4.0, -3.0, 4.0, -3.0),
        (4.0, -3.0, 4.0, 3.0),
        (4.0, 3.0, -4.0, 3.0),
        (-4.0, 3.0, -4.0, -3.0),
        # a box
        (1.0, 0.5, 2.0, 0.5),
        (2.0, 0.5, 2.0, 1.3),
        (2.0, 1.3, 1.0, 1.3),
        (1.0, 1.3, 1.0, 0.5),
        # a slanted wall piece
        (-3.0, -1.0, -1.5, -2.2),
        # a pillar
        (-1.0, 1.5, -0.6, 1.5),
        (-0.6, 1.5, -0.6, 1.9),
        (-0.6, 1.9, -1.0, 1.9),
        (-1.0, 1.9, -1.0, 1.5),
    ]
    return np.array(walls, dtype=np.float64)


def cast(
    segments: np.ndarray, x: float, y: float, angles: np.ndarray, max_range: float
) -> np.ndarray:
    """Range along each world-frame angle from (x, y) to the nearest segment (inf if none)."""
    dx, dy = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x0, y0, x1, y1 = (segments[:, i][None, :] for i in range(4))
    ex, ey = x1 - x0, y1 - y0
    denom = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((x0 - x) * ey - (y0 - y) * ex) / denom
        u = ((x0 - x) * dy - (y0 - y) * dx) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
    r = np.where(ok, t, np.inf).min(axis=1)
    r[r > max_range] = np.inf
    return r  # type: ignore[no-any-return,unused-ignore]


def make_scan(
    segments: np.ndarray,
    pose: np.ndarray,
    *,
    n_bins: int = 360,
    fov_rad: float = 2.0 * math.pi,
    mount: tuple[float, float, float] = (0.1, 0.0, 0.0),
    max_range: float = 12.0,
    noise_m: float = 0.0,
    rng: np.random.Generator | None = None,
    source_index: int = -1,
    t_s: float = 0.0,
) -> LaserScan:
    """A scan of the world from the base pose ``pose`` with the laser at ``mount``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx = pose[0] + c * mount[0] - s * mount[1]
    ly = pose[1] + s * mount[0] + c * mount[1]
    inc = fov_rad / n_bins
    angle_min = 0.0 if fov_rad >= 2.0 * math.pi - 1e-9 else -fov_rad / 2.0
    local = angle_min + inc * np.arange(n_bins)
    r = cast(segments, lx, ly, local + pose[2] + mount[2], max_range)
    status = np.where(np.isfinite(r), BinStatus.HIT, BinStatus.NO_RETURN).astype(np.uint8)
    if noise_m > 0.0 and rng is not None:
        r = r + rng.normal(0.0, noise_m, r.shape)
    r = np.where(np.isfinite(r), r, 0.0)
    return LaserScan(
        t_s=t_s,
        ranges_m=r,
        status=status,
        angle_min_rad=angle_min,
        angle_increment_rad=inc,
        range_max_m=max_range,
        mount=mount,
        source_index=source_index,
    )


def odom(pose: np.ndarray, t_s: float = 0.0) -> OdometryPose:
    return OdometryPose(t_s=t_s, x_m=float(pose[0]), y_m=float(pose[1]), yaw_rad=float(pose[2]))


def drive(n: int, turn_rad: float = 0.02) -> np.ndarray:
    """Poses of a smooth loop inside :func:`room_segments` (an ellipse, heading along it)."""
    a = turn_rad * np.arange(n)
    poses = np.zeros((n, 3))
    poses[:, 0] = 2.6 * np.cos(a)
    poses[:, 1] = -0.6 + 1.2 * np.sin(a)
    poses[:, 2] = np.arctan2(1.2 * np.cos(a), -2.6 * np.sin(a))
    return poses
