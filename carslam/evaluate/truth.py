"""Errors of a SLAM trajectory against ground truth (the simulator's ``truth.csv``).

The SLAM map frame starts wherever the filter put its first pose (normally the origin), while
``truth.csv`` is in the world frame of the simulated room.  Two metrics, both on positions of
the reference point (rear-axle centre for the car):

Average position error (the measure of the thesis carslam grew from).
    The estimate is expressed in the world frame through the truth pose at the *first*
    trajectory time ``t0``: ``w(t) = truth(t0) (+) est(t0)^-1 (+) est(t)``.  Truth is
    interpolated linearly at every trajectory time (yaw along the shorter arc); the error is
    the mean Euclidean distance ``|w(t) - truth(t)|`` over all trajectory times inside the
    truth's time span.  It grows with drift and also charges an error in the initial heading
    to every later pose, which is what a user of the map sees.
ATE RMSE (absolute trajectory error, Sturm et al., "A benchmark for the evaluation of RGB-D
SLAM systems", IROS 2012).
    The estimate's positions are aligned to the truth's by the least-squares rigid motion
    (rotation + translation, no scale: Horn 1987 / Umeyama 1991 in 2-D), and the root mean
    square of the remaining distances is reported.  It does not depend on the anchoring.

Both use the same matched times.  Trajectory rows outside the truth's time span are counted in
``unmatched_poses``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError
from carslam.transform import compose, invert
from carslam.transform import wrap as wrap_angle

FloatArray = npt.NDArray[np.float64]


def interpolate_poses(
    t_ref: FloatArray, poses_ref: FloatArray, t_query: FloatArray
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Poses at ``t_query`` by linear interpolation of ``(t_ref, poses_ref)``.

    ``t_ref`` is sorted first (stable), yaw is unwrapped so it interpolates along the shorter
    arc.  Returns ``(poses (m, 3), inside (m,))``; rows outside ``[t_ref[0], t_ref[-1]]`` are
    NaN and ``inside`` False.
    """
    t_ref = np.asarray(t_ref, dtype=np.float64)
    poses_ref = np.asarray(poses_ref, dtype=np.float64).reshape(-1, 3)
    t_query = np.asarray(t_query, dtype=np.float64)
    order = np.argsort(t_ref, kind="stable")
    t_ref, poses_ref = t_ref[order], poses_ref[order]
    inside = (t_query >= t_ref[0]) & (t_query <= t_ref[-1])
    out = np.full((t_query.shape[0], 3), np.nan)
    if np.any(inside):
        q = t_query[inside]
        yaw = np.unwrap(poses_ref[:, 2])
        out[inside, 0] = np.interp(q, t_ref, poses_ref[:, 0])
        out[inside, 1] = np.interp(q, t_ref, poses_ref[:, 1])
        out[inside, 2] = wrap_angle(np.interp(q, t_ref, yaw))
    return out, inside


def align_se2(src_xy: FloatArray, dst_xy: FloatArray) -> tuple[float, FloatArray]:
    """Rigid motion ``(theta_rad, t_xy)`` minimising ``sum |R(theta) src + t - dst|^2``.

    The 2-D closed form of Horn / Umeyama without scale: with centred point sets ``a``, ``b``,
    ``theta = atan2(sum(a x b), sum(a . b))`` and ``t = mean(dst) - R mean(src)``.
    """
    src_xy = np.asarray(src_xy, dtype=np.float64).reshape(-1, 2)
    dst_xy = np.asarray(dst_xy, dtype=np.float64).reshape(-1, 2)
    mu_s, mu_d = src_xy.mean(axis=0), dst_xy.mean(axis=0)
    a, b = src_xy - mu_s, dst_xy - mu_d
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    dot = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    theta = math.atan2(cross, dot)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return theta, mu_d - rot @ mu_s


@dataclass(frozen=True)
class TruthResult:
    """The numbers of the truth metrics (keys of ``eval.json``)."""

    avg_position_error_m: float
    max_position_error_m: float
    final_position_error_m: float
    avg_yaw_error_deg: float
    ate_rmse_m: float
    ate_max_m: float
    ate_alignment_rad: float
    matched_poses: int
    unmatched_poses: int

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)

    def report(self) -> str:
        return "\n".join(
            [
                f"truth: {self.matched_poses} poses matched ({self.unmatched_poses} outside"
                " the truth's time span)",
                f"  average position error {self.avg_position_error_m:.4f} m"
                f" (max {self.max_position_error_m:.4f} m,"
                f" final {self.final_position_error_m:.4f} m)",
                f"  average yaw error      {self.avg_yaw_error_deg:.3f} deg",
                f"  ATE RMSE               {self.ate_rmse_m:.4f} m (max {self.ate_max_m:.4f} m,"
                f" alignment {math.degrees(self.ate_alignment_rad):.2f} deg)",
            ]
        )


def evaluate_truth(
    t_est: FloatArray, est: FloatArray, t_truth: FloatArray, truth: FloatArray
) -> TruthResult:
    """Average position error (anchored at the first pose) and ATE RMSE (aligned)."""
    t_est = np.asarray(t_est, dtype=np.float64).reshape(-1)
    est = np.asarray(est, dtype=np.float64).reshape(-1, 3)
    if t_est.size == 0 or np.asarray(t_truth).size == 0:
        raise InputError("truth metric needs a non-empty trajectory and truth")
    ref, inside = interpolate_poses(t_truth, truth, t_est)
    if not inside[0]:
        raise InputError(
            f"the trajectory's first time {t_est[0]:.6f} s is outside the truth's time span"
            f" {float(np.min(t_truth)):.6f}..{float(np.max(t_truth)):.6f} s: different clocks?"
        )
    anchor = compose(ref[0], invert(est[0]))
    world = compose(anchor, est)
    w, r, e = world[inside], ref[inside], est[inside]
    dist = np.hypot(w[:, 0] - r[:, 0], w[:, 1] - r[:, 1])
    yaw_err = np.abs(wrap_angle(w[:, 2] - r[:, 2]))
    theta, t_xy = align_se2(e[:, :2], r[:, :2])
    c, s = math.cos(theta), math.sin(theta)
    aligned = e[:, :2] @ np.array([[c, s], [-s, c]]) + t_xy
    ate = np.hypot(aligned[:, 0] - r[:, 0], aligned[:, 1] - r[:, 1])
    return TruthResult(
        avg_position_error_m=float(np.mean(dist)),
        max_position_error_m=float(np.max(dist)),
        final_position_error_m=float(dist[-1]),
        avg_yaw_error_deg=float(np.degrees(np.mean(yaw_err))),
        ate_rmse_m=float(np.sqrt(np.mean(ate**2))),
        ate_max_m=float(np.max(ate)),
        ate_alignment_rad=float(theta),
        matched_poses=int(np.count_nonzero(inside)),
        unmatched_poses=int(np.count_nonzero(~inside)),
    )
