"""SE(2) pose math, the one place for it: wrap, compose, between, interpolate.

A pose is ``(x, y, yaw)``: metres and radians, yaw counter-clockwise from +x.  ``a (+) b``
(:func:`compose`) is pose ``b``, given in the frame of pose ``a``, expressed in ``a``'s parent
frame; ``a^-1 (+) b`` (:func:`between`) is pose ``b`` in the frame of ``a``, so
``compose(a, between(a, b)) == b`` up to rounding.  Angles are wrapped to ``[-pi, pi)``.

Two flavours with the same formulas, kept apart because their arithmetic differs in the last
bit and every caller's results must stay reproducible:

- arrays (``numpy``; ``(3,)`` or ``(..., 3)``, broadcasting): :func:`wrap`, :func:`compose`,
  :func:`between`, :func:`interpolate`, :func:`invert`;
- plain floats (``math``; the daemon's and the odometry's per-sample path, no array
  overhead): :func:`wrap_angle`, :func:`compose_pose`, :func:`between_pose`,
  :func:`interpolate_pose`.

:func:`wrap_angle_atan2` is the other convention, ``(-pi, pi]`` via ``atan2``, that the
simulator's vehicle model uses for its true heading (the two differ exactly at +-pi).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
#: (x_m, y_m, yaw_rad)
Pose = tuple[float, float, float]

__all__ = [
    "FloatArray",
    "Pose",
    "between",
    "between_pose",
    "compose",
    "compose_pose",
    "interpolate",
    "interpolate_pose",
    "invert",
    "wrap",
    "wrap_angle",
    "wrap_angle_atan2",
]


# ---------------------------------------------------------------------------- plain floats


def wrap_angle(a_rad: float) -> float:
    """Angle in [-pi, pi)."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def wrap_angle_atan2(a_rad: float) -> float:
    """Angle in (-pi, pi] (``atan2(sin a, cos a)``: +pi stays +pi)."""
    return math.atan2(math.sin(a_rad), math.cos(a_rad))


def compose_pose(a: Pose, b: Pose) -> Pose:
    """``a (+) b`` for plain-float poses."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_angle(a[2] + b[2]))


def between_pose(a: Pose, b: Pose) -> Pose:
    """``a^-1 (+) b`` for plain-float poses: ``b`` in the frame of ``a``."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return (c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[2] - a[2]))


def interpolate_pose(a: Pose, b: Pose, f: float) -> Pose:
    """The pose ``f`` of the way from ``a`` to ``b``: position linearly, yaw along the
    shorter arc (plain floats; :func:`interpolate` for arrays)."""
    dyaw = wrap_angle(b[2] - a[2])
    return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), wrap_angle(a[2] + f * dyaw))


# ---------------------------------------------------------------------------------- arrays


def wrap(a: FloatArray | float) -> FloatArray:
    """Angles wrapped to [-pi, pi) (element-wise, float64)."""
    return np.asarray((np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def compose(a: FloatArray, b: FloatArray, *, wrap_yaw: bool = True) -> FloatArray:
    """``a (+) b`` for (3,) or (..., 3) poses (broadcasting).

    ``wrap_yaw=False`` leaves the yaw a plain sum: for continuous (unwrapped) yaw tracks that
    are interpolated afterwards."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    out[..., 1] = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    out[..., 2] = wrap(a[..., 2] + b[..., 2]) if wrap_yaw else a[..., 2] + b[..., 2]
    return out


def between(a: FloatArray, b: FloatArray, *, wrap_yaw: bool = True) -> FloatArray:
    """``a^-1 (+) b`` for (3,) or (..., 3) poses: ``b`` in the frame of ``a``
    (``wrap_yaw=False``: the yaw difference unwrapped, as in :func:`compose`)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap(b[..., 2] - a[..., 2]) if wrap_yaw else b[..., 2] - a[..., 2]
    return out


def invert(a: FloatArray) -> FloatArray:
    """``a^-1`` for (3,) or (..., 3) poses."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap(-a[..., 2])], axis=-1)


def interpolate(a: FloatArray, b: FloatArray, alpha: FloatArray | float) -> FloatArray:
    """The pose ``alpha`` of the way from ``a`` to ``b`` (0 gives ``a``, 1 gives ``b``).

    Position linearly, yaw along the shorter arc (wrapped); ``alpha`` broadcasts.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w = np.asarray(alpha, dtype=np.float64)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape, (*w.shape, 1)))
    out[..., 0] = a[..., 0] + w * (b[..., 0] - a[..., 0])
    out[..., 1] = a[..., 1] + w * (b[..., 1] - a[..., 1])
    out[..., 2] = wrap(a[..., 2] + w * wrap(b[..., 2] - a[..., 2]))
    return out
