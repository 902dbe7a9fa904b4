"""GMapping's odometry motion model and SE(2) helpers.

The odometry increment between two processed scans, ``delta = odom_prev^-1 (+) odom_now``
(expressed in the robot frame at the previous scan), is perturbed with zero-mean Gaussian
noise whose standard deviations grow linearly with the motion, exactly as in openslam
GMapping's ``MotionModel::drawFromMotion``:

    sigma_x   = srr |dx| + str |dyaw| + 0.3 srr |dy|
    sigma_y   = srr |dy| + str |dyaw| + 0.3 srr |dx|
    sigma_yaw = stt |dyaw| + srt sqrt(dx^2 + dy^2)

and composed onto each particle: ``x_new = x (+) (delta + noise)``.  The four terms are
GMapping's ``srr`` (translation from translation), ``srt`` (rotation from translation),
``str`` (translation from rotation) and ``stt`` (rotation from rotation).  The Gaussian noise is
drawn by the caller (one seeded ``np.random.Generator`` for the whole filter).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from carslam.transform import compose, wrap

FloatArray = npt.NDArray[np.float64]


def fraction(t: FloatArray, alpha: float) -> FloatArray:
    """The part ``alpha`` in [0, 1] of the rigid motion ``t`` (x, y, yaw): ``exp(alpha log t)``.

    Screw interpolation in SE(2): every point moves along the arc about ``t``'s centre of
    rotation, so ``fraction(t, 1) == t`` and ``fraction(t, 0)`` is the identity whatever the
    centre's distance (a rotation about the map origin applied to a pose far from it does not
    become a long linear jump).
    """
    x, y, yaw = (float(v) for v in np.asarray(t, dtype=np.float64))
    yaw = float(wrap(yaw))
    a = alpha * yaw
    if abs(a) < 1e-12:
        return np.array([alpha * x, alpha * y, a])
    # log: the twist u with V(yaw) u = (x, y); exp: V(alpha yaw) (alpha u)
    u = np.linalg.solve(_v_matrix(yaw), np.array([x, y]))
    moved = _v_matrix(a) @ (alpha * u)
    return np.array([moved[0], moved[1], a])


def _v_matrix(yaw: float) -> FloatArray:
    """SE(2)'s ``V``: the translation of ``exp((u, yaw))`` is ``V(yaw) u`` (V(0) = I)."""
    if abs(yaw) < 1e-12:
        return np.eye(2)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[s, -(1.0 - c)], [1.0 - c, s]]) / yaw


class MotionModel:
    """GMapping's odometry noise model with the four terms (srr, srt, str, stt)."""

    def __init__(self, srr: float, srt: float, str_: float, stt: float) -> None:
        self.srr, self.srt, self.str, self.stt = float(srr), float(srt), float(str_), float(stt)

    def sigmas(self, delta: FloatArray) -> FloatArray:
        """Standard deviations (x, y, yaw) of the noise added to the increment ``delta``."""
        dx, dy, dth = (abs(float(v)) for v in delta)
        sxy = 0.3 * self.srr
        return np.array(
            [
                self.srr * dx + self.str * dth + sxy * dy,
                self.srr * dy + self.str * dth + sxy * dx,
                self.stt * dth + self.srt * float(np.hypot(dx, dy)),
            ]
        )

    def sample(self, poses: FloatArray, delta: FloatArray, normals: FloatArray) -> FloatArray:
        """Move every pose (n, 3) by ``delta`` plus noise; ``normals`` (n, 3) are N(0, 1)."""
        noisy = np.asarray(delta, dtype=np.float64)[None, :] + normals * self.sigmas(delta)
        return compose(poses, noisy)

    def predict(self, poses: FloatArray, delta: FloatArray) -> FloatArray:
        """Move every pose by ``delta`` without noise (the mean of :meth:`sample`)."""
        return compose(poses, np.broadcast_to(np.asarray(delta, dtype=np.float64), poses.shape))

    def covariance(self, yaw_rad: float, delta: FloatArray, floor: FloatArray) -> FloatArray:
        """Map-frame covariance (3x3) of a pose after the increment, to first order, with the
        standard deviations floored at ``floor`` (x/y, x/y, yaw)."""
        sig = np.maximum(self.sigmas(delta), floor)
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return rot @ np.diag(sig**2) @ rot.T
