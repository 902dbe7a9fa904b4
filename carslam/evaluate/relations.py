"""The relations metric of Kümmerle et al. (2009) for a SLAM trajectory.

R. Kümmerle, B. Steder, C. Dornhege, M. Ruhnke, G. Grisetti, C. Stachniss, A. Kleiner:
"On measuring the accuracy of SLAM algorithms", Autonomous Robots 27(4):387-407, 2009.

A relation ``(t1, t2, d*)`` is the reference relative pose of the robot at ``t2`` in its own
frame at ``t1``.  For an estimated trajectory ``x(t)`` the estimated relation is
``d = x(t1)^-1 (+) x(t2)`` (SE(2) composition) and the error is ``e = d* ^-1 (+) d``.  Per
relation:

- translational error ``|e_xy| = |d_xy - d*_xy|`` in metres (the rotation in ``d*^-1`` does not
  change the length),
- rotational error ``|wrap(d_yaw - d*_yaw)|``, reported in degrees,

and their squares (m², deg²).  The paper's tables give the mean and standard deviation of the
absolute and of the squared errors over all relations; the standard deviation here is the
population one (``ddof=0``).  Because relations are relative, the metric does not depend on
the frame the trajectory is expressed in.

Matching.  A relation's times are matched to trajectory rows by *exact* timestamp value (the
Freiburg relation files name FLASER ``ipc_timestamp`` s, and ``trajectory.csv`` writes them
with all six decimals), or, with ``time_tolerance_s > 0``, to the nearest row within that
tolerance.  A relation with a time that matches no row is counted in ``relations_missing`` and
left out.  If a timestamp occurs more than once in the trajectory with different poses, the
first occurrence (in file order) is used and the relation is counted in
``relations_ambiguous``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError
from carslam.io.carmen import Relations
from carslam.transform import between
from carslam.transform import wrap as wrap_angle

FloatArray = npt.NDArray[np.float64]


def relative_poses(p1: FloatArray, p2: FloatArray) -> FloatArray:
    """``p1^-1 (+) p2`` row by row for (n, 3) arrays of (x, y, yaw)."""
    p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 3)
    p2 = np.asarray(p2, dtype=np.float64).reshape(-1, 3)
    return between(p1, p2)


@dataclass(frozen=True)
class RelationsResult:
    """The numbers of the relations metric (keys of ``eval.json``)."""

    trans_error_m_mean: float
    trans_error_m_std: float
    rot_error_deg_mean: float
    rot_error_deg_std: float
    trans_sq_error_m2_mean: float
    trans_sq_error_m2_std: float
    rot_sq_error_deg2_mean: float
    rot_sq_error_deg2_std: float
    trans_error_m_max: float
    rot_error_deg_max: float
    relations_total: int
    relations_used: int
    relations_missing: int
    relations_ambiguous: int

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)

    def report(self) -> str:
        """A few readable lines in the style of the paper's tables."""
        return "\n".join(
            [
                f"relations: {self.relations_used} used of {self.relations_total}"
                f" ({self.relations_missing} missing, {self.relations_ambiguous} ambiguous)",
                f"  translational error  {self.trans_error_m_mean:.4f} +- "
                f"{self.trans_error_m_std:.4f} m   (max {self.trans_error_m_max:.4f} m)",
                f"  rotational error     {self.rot_error_deg_mean:.4f} +- "
                f"{self.rot_error_deg_std:.4f} deg (max {self.rot_error_deg_max:.4f} deg)",
                f"  squared translation  {self.trans_sq_error_m2_mean:.6f} +- "
                f"{self.trans_sq_error_m2_std:.6f} m^2",
                f"  squared rotation     {self.rot_sq_error_deg2_mean:.4f} +- "
                f"{self.rot_sq_error_deg2_std:.4f} deg^2",
            ]
        )


class _TimeIndex:
    """Timestamp -> row lookup, exact or nearest within a tolerance."""

    def __init__(self, t_s: FloatArray, poses: FloatArray, tolerance_s: float) -> None:
        self.tolerance_s = tolerance_s
        self.first: dict[float, int] = {}
        self.ambiguous: set[float] = set()
        for i, t in enumerate(t_s.tolist()):
            j = self.first.get(t)
            if j is None:
                self.first[t] = i
            elif not np.array_equal(poses[i], poses[j]):
                self.ambiguous.add(t)
        self.t_s = t_s
        self.order = np.argsort(t_s, kind="stable")
        self.sorted_t = t_s[self.order]

    def find(self, t: float) -> tuple[int, bool]:
        """(row or -1, ambiguous)."""
        row = self.first.get(t)
        if row is not None:
            return row, t in self.ambiguous
        if self.tolerance_s <= 0.0 or self.sorted_t.size == 0:
            return -1, False
        k = int(np.searchsorted(self.sorted_t, t))
        best, best_dt = -1, math.inf
        for kk in (k - 1, k):
            if 0 <= kk < self.sorted_t.size:
                dt = abs(float(self.sorted_t[kk]) - t)
                if dt < best_dt:
                    best, best_dt = int(self.order[kk]), dt
        if best_dt > self.tolerance_s:
            return -1, False
        return best, float(self.t_s[best]) in self.ambiguous


def relation_errors(
    t_s: FloatArray,
    poses: FloatArray,
    relations: Relations,
    *,
    time_tolerance_s: float = 0.0,
) -> tuple[FloatArray, FloatArray, int, int]:
    """Per-relation ``(trans_error_m, rot_error_rad, missing, ambiguous)`` for matched relations.

    ``t_s`` (n,) and ``poses`` (n, 3) are the trajectory rows; relations whose times do not
    match a row are counted in ``missing``.
    """
    t_s = np.asarray(t_s, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if t_s.shape[0] != poses.shape[0]:
        raise InputError(f"trajectory has {t_s.shape[0]} times but {poses.shape[0]} poses")
    index = _TimeIndex(t_s, poses, time_tolerance_s)
    rows1: list[int] = []
    rows2: list[int] = []
    keep: list[int] = []
    missing = ambiguous = 0
    for k, (a, b) in enumerate(zip(relations.t1_s.tolist(), relations.t2_s.tolist())):
        i, amb_i = index.find(a)
        j, amb_j = index.find(b)
        if i < 0 or j < 0:
            missing += 1
            continue
        ambiguous += int(amb_i or amb_j)
        rows1.append(i)
        rows2.append(j)
        keep.append(k)
    est = relative_poses(poses[rows1], poses[rows2])
    ref = relations.delta[keep] if keep else np.zeros((0, 3))
    trans = np.hypot(est[:, 0] - ref[:, 0], est[:, 1] - ref[:, 1])
    rot = np.abs(wrap_angle(est[:, 2] - ref[:, 2]))
    return trans, rot, missing, ambiguous


def evaluate_relations(
    t_s: FloatArray,
    poses: FloatArray,
    relations: Relations,
    *,
    time_tolerance_s: float = 0.0,
) -> RelationsResult:
    """The Kümmerle relations metric of the trajectory (``t_s``, ``poses``).

    Raises :class:`InputError` if no relation matches the trajectory at all.
    """
    trans, rot, missing, ambiguous = relation_errors(
        t_s, poses, relations, time_tolerance_s=time_tolerance_s
    )
    if trans.size == 0:
        raise InputError(
            f"none of the {len(relations)} relations matches a trajectory time"
            + (f" ({relations.path})" if relations.path else "")
            + "; are the trajectory times the log's ipc_timestamps?"
        )
    rot_deg = np.degrees(rot)
    return RelationsResult(
        trans_error_m_mean=float(np.mean(trans)),
        trans_error_m_std=float(np.std(trans)),
        rot_error_deg_mean=float(np.mean(rot_deg)),
        rot_error_deg_std=float(np.std(rot_deg)),
        trans_sq_error_m2_mean=float(np.mean(trans**2)),
        trans_sq_error_m2_std=float(np.std(trans**2)),
        rot_sq_error_deg2_mean=float(np.mean(rot_deg**2)),
        rot_sq_error_deg2_std=float(np.std(rot_deg**2)),
        trans_error_m_max=float(np.max(trans)),
        rot_error_deg_max=float(np.max(rot_deg)),
        relations_total=len(relations),
        relations_used=int(trans.size),
        relations_missing=missing,
        relations_ambiguous=ambiguous,
    )
