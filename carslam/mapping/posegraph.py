"""Loop closure after the run: a pose graph over the filter's best trajectory.

A particle filter does not redraw the past: a loop it closes late (or not at all, when the
drift is larger than its search window) leaves the map with both passes' walls.  This back
end takes the best particle's trajectory and the scans, and

1. picks **keyframes** along the trajectory (every ``keyframe_travel_m`` of travel or
   ``keyframe_turn_rad`` of turn); every scan is attached to the keyframe before it by its
   relative pose, so each scan gets a relaxed pose by composition;
2. links consecutive keyframes by **sequential edges**: the filter's own relative poses (they
   are scan-matched and tight), with an information that falls with the distance travelled;
3. finds **loop closures**: every ``search_every``-th keyframe is matched against a *submap*
   (the scans within ``submap_half_path_m`` of path around an old keyframe) of the
   trajectory's earlier passes, at least ``min_loop_path_m`` of path back and within
   ``candidate_radius_m`` of its current pose, over a large window (``+-search_radius_m``,
   ``+-search_yaw_rad``) by a branch-and-bound correlative search on precomputed max-grids
   (W. Hess, D. Kohler, H. Rapp, D. Andor, "Real-Time Loop Closure in 2D LIDAR SLAM", ICRA
   2016; :func:`carslam.mapping.kernels.bnb_search`), refined to sub-cell precision.  A match
   is a closure only with a score of at least ``min_score`` and a clear margin
   (``min_margin``) over the best match outside ``+-peak_exclusion_m`` / ``_rad`` of it: a
   corridor or a row of identical doors gives two peaks of the same height, a chance
   alignment in a large window seldom stands out;
4. relaxes the graph by Gauss-Newton on SE(2) with dynamic covariance scaling (P. Agarwal, G.
   D. Tipaldi, L. Spinello, C. Stachniss, W. Burgard, "Robust map optimization using dynamic
   covariance scaling", ICRA 2013) on the closures, so that a wrong one that survived the
   margin test cannot bend the graph.  The linear system is block tridiagonal (the chain)
   plus a low-rank term (the closures): solved by a block Cholesky of the chain and the
   Woodbury identity, so memory grows with keyframes x closures, not keyframes squared;
5. rebuilds the map from the relaxed poses (:func:`rebuild_map`: one grid, the filter's map
   update kernel).

:func:`relax_trajectory` does 1-4 for ``(scan, pose)`` pairs and returns the relaxed poses
and the ``"pose_graph"`` block of stats.json.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.config import setting
from carslam.mapping import kernels
from carslam.mapping.config import SlamConfig
from carslam.mapping.grid import OccupancyGrid, TileMaps
from carslam.mapping.scanmatch import prepare_scan
from carslam.sensor.types import LaserScan
from carslam.transform import between, compose, wrap

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PoseGraphOptions:
    """Settings of the pose-graph back end (one default for every log)."""

    keyframe_travel_m: float = setting(0.4, min=0.01, doc="a keyframe every this much travel")
    keyframe_turn_rad: float = setting(0.25, min=0.01, doc="... or this much turn")
    match_range_m: float = setting(
        12.0, min=1.0, doc="endpoints further than this are not used for loop matching"
    )
    search_every: int = setting(2, min=1, doc="search from every n-th keyframe")
    min_loop_path_m: float = setting(
        20.0, min=0.0, doc="a submap must lie at least this far back along the path"
    )
    candidate_radius_m: float = setting(
        3.0, min=0.0, doc="old keyframes within this distance of the current estimate"
    )
    submap_half_path_m: float = setting(
        4.0, min=0.1, doc="a submap: the scans within this much path of its keyframe"
    )
    query_half_path_m: float = setting(
        0.6, min=0.0, doc="the matched cloud: the scans within this much path of the keyframe"
    )
    max_query_points: int = setting(400, min=10, doc="at most this many matched endpoints")
    search_radius_m: float = setting(3.0, min=0.0, doc="search window half-width, position")
    search_yaw_rad: float = setting(0.14, min=0.0, doc="search window half-width, heading")
    field_sigma_m: float = setting(0.05, min=0.001, doc="the submap field's blur")
    min_score: float = setting(0.55, min=0.0, max=1.0, doc="a closure scores at least this")
    min_margin: float = setting(
        0.06, min=0.0, max=1.0, doc="... and beats the best distinct other peak by this"
    )
    peak_exclusion_m: float = setting(0.5, min=0.0, doc="another peak: this far away ...")
    peak_exclusion_rad: float = setting(0.06, min=0.0, doc="... or turned this much")
    seq_sigma_xy_m: float = setting(0.01, min=1e-6, doc="sequential edge, position std")
    seq_sigma_xy_per_sqrt_m: float = setting(
        0.03, min=0.0, doc="sequential edge, position std growth per sqrt(m) travelled"
    )
    seq_sigma_yaw_rad: float = setting(0.002, min=1e-6, doc="sequential edge, heading std")
    seq_sigma_yaw_per_sqrt_m: float = setting(
        0.006, min=0.0, doc="sequential edge, heading std growth per sqrt(m) travelled"
    )
    loop_sigma_xy_m: float = setting(0.05, min=1e-6, doc="closure, position std")
    loop_sigma_yaw_rad: float = setting(0.01, min=1e-6, doc="closure, heading std")
    confirm_path_m: float = setting(
        6.0, min=0.0, doc="a closure needs another one within this much path of it ..."
    )
    confirm_xy_m: float = setting(0.2, min=0.0, doc="... that puts the keyframes this close")
    confirm_yaw_rad: float = setting(0.03, min=0.0, doc="... and this close in heading")
    skip_after_closure_m: float = setting(
        2.0,
        min=0.0,
        doc="after a keyframe found a closure, the next this much path is not searched",
    )
    max_closures: int = setting(400, min=1, doc="at most this many closures (best scores)")
    dcs_phi: float = setting(10.0, min=1e-6, doc="dynamic covariance scaling's Phi")
    iterations: int = setting(20, min=1, doc="Gauss-Newton iterations at most")
    rounds: int = setting(
        2, min=1, doc="search again from the relaxed poses (other keyframes) this many times"
    )


@dataclass
class Closure:
    """One accepted loop-closure constraint: keyframe ``b``'s pose in keyframe ``a``'s frame."""

    a: int
    b: int
    z: FloatArray
    score: float
    second: float
    weight: float = 1.0


@dataclass
class SearchResult:
    """What :meth:`LoopMatcher.match` found: the pose, its score and the second peak's."""

    pose: FloatArray
    score: float
    second: float


# -- scans kept for matching ---------------------------------------------------------------------


class ScanPoints:
    """Every scan's matching endpoints (base frame, float32, within ``match_range_m``) in one
    flat array with offsets: a few MB for a whole log."""

    def __init__(self, config: SlamConfig, match_range_m: float, expected_scans: int = 0) -> None:
        self.config = config
        self.match_range_m = float(match_range_m)
        self._expected = max(int(expected_scans), 1)
        self.points = np.zeros((0, 2), dtype=np.float32)
        self._n_points = 0
        self._ends: list[int] = [0]
        self.offsets = np.zeros(1, dtype=np.int64)

    def add(self, scan: LaserScan) -> None:
        pts = prepare_scan(scan, self.config).points
        if pts.shape[0]:
            pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= self.match_range_m]
        k = int(pts.shape[0])
        end = self._n_points + k
        if end > self.points.shape[0]:
            # one flat buffer, sized from the scans so far for the whole run, grown by half
            # when short: no list of per-scan arrays and no concatenated second copy
            per_scan = end / len(self._ends)
            want = max(int(per_scan * self._expected * 1.05), end, 1024)
            if self.points.shape[0]:
                want = max(want, self.points.shape[0] * 3 // 2)
            grown = np.empty((want, 2), dtype=np.float32)
            grown[: self._n_points] = self.points[: self._n_points]
            self.points = grown
        self.points[self._n_points : end] = pts
        self._n_points = end
        self._ends.append(end)

    def finish(self) -> None:
        self.points = self.points[: self._n_points]
        self.offsets = np.asarray(self._ends, dtype=np.int64)
        self._ends = []

    def __len__(self) -> int:
        return int(self.offsets.shape[0] - 1)

    def cloud(self, indices: npt.NDArray[np.int64], poses: FloatArray) -> FloatArray:
        """The endpoints of scans ``indices`` at ``poses`` (one per index), stacked."""
        parts = []
        for i, pose in zip(indices.tolist(), poses):
            p = self.points[self.offsets[i] : self.offsets[i + 1]].astype(np.float64)
            if p.shape[0] == 0:
                continue
            c, s = math.cos(pose[2]), math.sin(pose[2])
            q = np.empty_like(p)
            q[:, 0] = pose[0] + c * p[:, 0] - s * p[:, 1]
            q[:, 1] = pose[1] + s * p[:, 0] + c * p[:, 1]
            parts.append(q)
        return np.concatenate(parts, axis=0) if parts else np.zeros((0, 2))


def voxel_filter(points: FloatArray, cell_m: float, max_points: int) -> FloatArray:
    """One point per ``cell_m`` cell (the first), then every k-th to at most ``max_points``."""
    if points.shape[0] == 0:
        return points
    cells = np.floor(points / cell_m).astype(np.int64)
    _, first = np.unique(cells[:, 0] * 1_000_003 + cells[:, 1], return_index=True)
    out = points[np.sort(first)]
    if out.shape[0] > max_points:
        out = out[:: math.ceil(out.shape[0] / max_points)]
    return np.ascontiguousarray(out)


# -- branch-and-bound matcher -------------------------------------------------------------------


def max_levels(field_: npt.NDArray[np.float32], n_levels: int) -> npt.NDArray[np.float32]:
    """``levels[h, r, c]`` = max of ``field_`` over ``[r, r + 2^h) x [c, c + 2^h)`` (zero
    outside), for ``h = 0 .. n_levels - 1``; the input must already be padded."""
    ny, nx = field_.shape
    out = np.zeros((n_levels, ny, nx), dtype=np.float32)
    out[0] = field_
    for h in range(1, n_levels):
        s = 1 << (h - 1)
        prev = out[h - 1]
        cur = out[h]
        cur[:] = prev
        np.maximum(cur[:, : nx - s], prev[:, s:], out=cur[:, : nx - s])
        np.maximum(cur[: ny - s, :], cur[s:, :].copy(), out=cur[: ny - s, :])
    return out


class LoopMatcher:
    """Scan-to-submap matching over a large window by branch and bound."""

    def __init__(self, resolution_m: float, options: PoseGraphOptions) -> None:
        self.res = float(resolution_m)
        self.opt = options

    def match(self, query: FloatArray, submap: FloatArray, guess: FloatArray) -> SearchResult:
        """The best pose of the ``query`` cloud (in its own frame) against ``submap`` (points
        in the submap's frame) near ``guess`` (the query frame's pose in the submap frame)."""
        opt = self.opt
        res = self.res
        reach = float(np.max(np.hypot(query[:, 0], query[:, 1]))) if query.shape[0] else 1.0
        yaw_step = max(math.acos(max(1.0 - res * res / (2.0 * max(reach, res) ** 2), -1.0)), 1e-4)
        kh = math.floor(opt.search_yaw_rad / yaw_step + 1e-9)
        yaws = guess[2] + yaw_step * np.arange(-kh, kh + 1)
        half = round(opt.search_radius_m / res)
        width = 2 * half + 1
        top = max(0, math.ceil(math.log2(width)))
        c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
        ux = c * query[None, :, 0] - s * query[None, :, 1] + guess[0] - half * res
        uy = s * query[None, :, 0] + c * query[None, :, 1] + guess[1] - half * res
        ox = math.floor(float(ux.min()) / res) * res
        oy = math.floor(float(uy.min()) / res) * res
        px = np.floor((ux - ox) / res).astype(np.int32)
        py = np.floor((uy - oy) / res).astype(np.int32)
        nx = int(px.max()) + width + (1 << top) + 1
        ny = int(py.max()) + width + (1 << top) + 1
        fld = self._field(submap, ox, oy, nx, ny)
        levels = max_levels(fld, top + 1)
        del fld
        out = np.zeros(4)
        none = np.array([0.0, 0.0, 0.0, 0.0, -1.0])
        score = kernels.bnb_search(levels, px, py, width, 0.0, none, out)
        k, dx, dy = int(out[1]), int(out[2]), int(out[3])
        second = -1.0
        if score > 0.0:
            excl = np.array(
                [
                    float(k),
                    float(dx),
                    float(dy),
                    math.floor(opt.peak_exclusion_rad / yaw_step),
                    math.floor(opt.peak_exclusion_m / res),
                ]
            )
            out2 = np.zeros(4)
            floor_score = max(score - opt.min_margin, 0.0)
            second = kernels.bnb_search(levels, px, py, width, floor_score, excl, out2)
            if second < 0.0:
                second = floor_score  # no distinct peak above the margin: at most this
        pose = np.array(
            [guess[0] + (dx - half) * res, guess[1] + (dy - half) * res, float(yaws[k])]
        )
        pose, score_ref = self._refine(levels[0], ox, oy, query, pose, yaw_step)
        return SearchResult(pose=pose, score=max(score, score_ref), second=second)

    def _field(
        self, points: FloatArray, ox: float, oy: float, nx: int, ny: int
    ) -> npt.NDArray[np.float32]:
        res = self.res
        cx = np.floor((points[:, 0] - ox) / res).astype(np.int64)
        cy = np.floor((points[:, 1] - oy) / res).astype(np.int64)
        ok = (cx >= 0) & (cy >= 0) & (cx < nx) & (cy < ny)
        hit = np.zeros((ny, nx), dtype=bool)
        hit[cy[ok], cx[ok]] = True
        fld = np.zeros((ny, nx), dtype=np.float32)
        sig2 = 2.0 * self.opt.field_sigma_m**2
        r = 2
        for a in range(-r, r + 1):
            for b in range(-r, r + 1):
                w = np.float32(math.exp(-((a * a + b * b) * res * res) / sig2))
                if w < 0.05:
                    continue
                src = hit[max(0, -b) : ny - max(0, b), max(0, -a) : nx - max(0, a)]
                dst = fld[max(0, b) : ny - max(0, -b), max(0, a) : nx - max(0, -a)]
                np.maximum(dst, np.where(src, w, np.float32(0.0)), out=dst)
        return fld

    def _refine(
        self,
        fld: npt.NDArray[np.float32],
        ox: float,
        oy: float,
        query: FloatArray,
        pose: FloatArray,
        yaw_step: float,
    ) -> tuple[FloatArray, float]:
        """Sub-cell refinement on the bilinear field: a 9 x 9 x 5 grid of quarter steps."""
        res = self.res
        best_pose, best = pose, -1.0
        offs = (np.arange(9) - 4) * res / 8.0
        for dyaw in (np.arange(5) - 2) * yaw_step / 4.0:
            yaw = pose[2] + dyaw
            c, s = math.cos(yaw), math.sin(yaw)
            qx = c * query[:, 0] - s * query[:, 1] + pose[0]
            qy = s * query[:, 0] + c * query[:, 1] + pose[1]
            gx = (qx[None, None, :] + offs[:, None, None] - ox) / res - 0.5
            gy = (qy[None, None, :] + offs[None, :, None] - oy) / res - 0.5
            gx = np.broadcast_to(gx, (9, 9, qx.shape[0]))
            gy = np.broadcast_to(gy, (9, 9, qx.shape[0]))
            sc = _bilinear(fld, gx, gy).mean(axis=2)
            i, j = np.unravel_index(int(np.argmax(sc)), sc.shape)
            if sc[i, j] > best:
                best = float(sc[i, j])
                best_pose = np.array([pose[0] + offs[i], pose[1] + offs[j], yaw])
        return best_pose, best


def _bilinear(fld: npt.NDArray[np.float32], gx: FloatArray, gy: FloatArray) -> FloatArray:
    ny, nx = fld.shape
    x0 = np.clip(np.floor(gx).astype(np.int64), 0, nx - 2)
    y0 = np.clip(np.floor(gy).astype(np.int64), 0, ny - 2)
    fx = np.clip(gx - x0, 0.0, 1.0)
    fy = np.clip(gy - y0, 0.0, 1.0)
    v00 = fld[y0, x0]
    v01 = fld[y0, x0 + 1]
    v10 = fld[y0 + 1, x0]
    v11 = fld[y0 + 1, x0 + 1]
    return np.asarray(
        (1 - fy) * ((1 - fx) * v00 + fx * v01) + fy * ((1 - fx) * v10 + fx * v11),
        dtype=np.float64,
    )


# -- the optimiser --------------------------------------------------------------------------------


def _rot(yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _edge_terms(
    xi: FloatArray, xj: FloatArray, z: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Error ``e = t2v(Z^-1 (Xi^-1 Xj))`` and its Jacobians ``A = de/dxi``, ``B = de/dxj``."""
    ri_t = _rot(xi[2]).T
    rz_t = _rot(z[2]).T
    dt = xj[:2] - xi[:2]
    e = np.empty(3)
    e[:2] = rz_t @ (ri_t @ dt - z[:2])
    e[2] = float(wrap(xj[2] - xi[2] - z[2]))
    c, s = math.cos(xi[2]), math.sin(xi[2])
    dri_t = np.array([[-s, c], [-c, -s]])  # d(Ri^T)/d(yaw_i)
    a = np.zeros((3, 3))
    a[:2, :2] = -rz_t @ ri_t
    a[:2, 2] = rz_t @ (dri_t @ dt)
    a[2, 2] = -1.0
    b = np.zeros((3, 3))
    b[:2, :2] = rz_t @ ri_t
    b[2, 2] = 1.0
    return e, a, b


class _BlockChain:
    """A symmetric positive-definite block-tridiagonal matrix (3x3 blocks ``diag[i]``,
    ``upper[i] = T[i, i+1]``), factored once (block LDL^T) and solved for many right-hand
    sides."""

    def __init__(self, diag: FloatArray, upper: FloatArray) -> None:
        n = diag.shape[0]
        self.upper = upper
        self.dinv = np.empty_like(diag)
        self.low = np.empty_like(diag)  # low[i] = L[i, i-1]
        self.dinv[0] = np.linalg.inv(diag[0])
        for i in range(1, n):
            self.low[i] = upper[i - 1].T @ self.dinv[i - 1]
            self.dinv[i] = np.linalg.inv(diag[i] - self.low[i] @ upper[i - 1])

    def solve(self, rhs: FloatArray) -> FloatArray:
        """``T^-1 rhs`` for ``rhs`` of shape ``(n, 3, k)``."""
        n = rhs.shape[0]
        y = np.empty_like(rhs)
        y[0] = rhs[0]
        for i in range(1, n):
            y[i] = rhs[i] - self.low[i] @ y[i - 1]
        x = y  # in place: y[i] is not needed once x[i] is written
        x[n - 1] = self.dinv[n - 1] @ y[n - 1]
        for i in range(n - 2, -1, -1):
            x[i] = self.dinv[i] @ (y[i] - self.upper[i] @ x[i + 1])
        return x


#: closures per block of right-hand sides in the Woodbury solve (bounds its memory)
_CHUNK = 64


def _solve_chain_plus_closures(
    chain: _BlockChain,
    grad: FloatArray,
    ua: FloatArray,
    ub: FloatArray,
    ia: npt.NDArray[np.int64],
    ib: npt.NDArray[np.int64],
) -> FloatArray:
    """``(T + U U^T)^-1 (-grad)`` by the Woodbury identity: ``U`` has one 3-column block per
    closure ``q``, nonzero only in the rows of its nodes (``ua[q]`` at node ``ia[q]``, ``ub[q]``
    at ``ib[q]``).  ``T^-1 U`` is formed a chunk of closures at a time and only ``U^T T^-1 U``
    (3m x 3m) is kept."""
    n = grad.shape[0]
    m = ia.shape[0]
    t_b = chain.solve(-grad[:, :, None].copy())[:, :, 0]
    if m == 0:
        return t_b

    def ut_times(x: FloatArray) -> FloatArray:  # U^T x, x (n, 3, k) -> (3m, k)
        out = np.einsum("qji,qjk->qik", ua, x[ia]) + np.einsum("qji,qjk->qik", ub, x[ib])
        return out.reshape(3 * m, -1)

    small = np.eye(3 * m)
    for q0 in range(0, m, _CHUNK):
        q1 = min(q0 + _CHUNK, m)
        block = np.zeros((n, 3, 3 * (q1 - q0)))
        for q in range(q0, q1):
            c = 3 * (q - q0)
            block[ia[q], :, c : c + 3] += ua[q]
            block[ib[q], :, c : c + 3] += ub[q]
        small[:, 3 * q0 : 3 * q1] += ut_times(chain.solve(block))
        del block
    y = np.linalg.solve(small, ut_times(t_b[:, :, None])[:, 0])
    # (T + U U^T)^-1 r = T^-1 (r - U y)
    r = -grad.copy()
    y3 = y.reshape(m, 3)
    np.add.at(r, ia, -np.einsum("qij,qj->qi", ua, y3))
    np.add.at(r, ib, -np.einsum("qij,qj->qi", ub, y3))
    return chain.solve(r[:, :, None])[:, :, 0]


@dataclass
class Edge:
    """A constraint: node ``b``'s pose in node ``a``'s frame is ``z``, information ``info``."""

    a: int
    b: int
    z: FloatArray
    info: FloatArray
    robust: bool = False
    weight: float = field(default=1.0)


def optimize(
    poses: FloatArray, edges: list[Edge], *, iterations: int = 20, dcs_phi: float = 1.0
) -> tuple[FloatArray, dict[str, Any]]:
    """Gauss-Newton over the node poses (node 0 fixed).  ``edges`` with ``b == a + 1`` form the
    chain (every consecutive pair needs one); the others are closures, robust ones (``robust``)
    weighted by dynamic covariance scaling (their ``weight`` is updated in place)."""
    x = np.array(poses, dtype=np.float64, copy=True)
    n = x.shape[0]
    chain = [e for e in edges if e.b == e.a + 1]
    loops = [e for e in edges if e.b != e.a + 1]
    if len(chain) != n - 1 or n < 2:
        raise ValueError("optimize needs one sequential edge per consecutive pair of nodes")
    chain.sort(key=lambda e: e.a)
    info: dict[str, Any] = {"iterations": 0, "chi2_start": None, "chi2_end": None}
    robust_on = False
    for it in range(2 * iterations):
        diag = np.zeros((n, 3, 3))
        upper = np.zeros((max(n - 1, 1), 3, 3))
        grad = np.zeros((n, 3))
        chi2 = 0.0
        diag[0] += np.eye(3) * 1e9  # the anchor
        for e in chain:
            err, a, b = _edge_terms(x[e.a], x[e.b], e.z)
            om = e.info
            chi2 += float(err @ om @ err)
            diag[e.a] += a.T @ om @ a
            diag[e.b] += b.T @ om @ b
            upper[e.a] += a.T @ om @ b
            grad[e.a] += a.T @ om @ err
            grad[e.b] += b.T @ om @ err
        m = len(loops)
        ua = np.zeros((m, 3, 3))
        ub = np.zeros((m, 3, 3))
        ia = np.array([e.a for e in loops], dtype=np.int64)
        ib = np.array([e.b for e in loops], dtype=np.int64)
        for q, e in enumerate(loops):
            err, a, b = _edge_terms(x[e.a], x[e.b], e.z)
            om = e.info
            c2 = float(err @ om @ err)
            if e.robust and robust_on:
                s = min(1.0, 2.0 * dcs_phi / (dcs_phi + c2))
                e.weight = s * s
            om = om * e.weight
            chi2 += c2 * e.weight
            grad[e.a] += a.T @ om @ err
            grad[e.b] += b.T @ om @ err
            lt = np.linalg.cholesky(om + np.eye(3) * 1e-12)  # om = L L^T: J^T om J = (J^T L)(..)^T
            ua[q] = a.T @ lt
            ub[q] = b.T @ lt
        if it == 0:
            info["chi2_start"] = chi2
        dx = _solve_chain_plus_closures(_BlockChain(diag, upper), grad, ua, ub, ia, ib)
        x += dx
        x[:, 2] = wrap(x[:, 2])
        info["iterations"] = it + 1
        info["chi2_end"] = chi2
        if float(np.max(np.abs(dx))) < 1e-6 or it + 1 == iterations:
            if robust_on:
                break
            robust_on = True
    return x, info


# -- the whole back end ---------------------------------------------------------------------------


def select_keyframes(poses: FloatArray, travel_m: float, turn_rad: float) -> npt.NDArray[np.int64]:
    """Scan indices of the keyframes: the first scan, then each scan that is ``travel_m`` or
    ``turn_rad`` away (along the path) from the last keyframe."""
    keys = [0]
    dist = 0.0
    turn = 0.0
    for i in range(1, poses.shape[0]):
        dist += math.hypot(poses[i, 0] - poses[i - 1, 0], poses[i, 1] - poses[i - 1, 1])
        turn += abs(float(wrap(poses[i, 2] - poses[i - 1, 2])))
        if dist >= travel_m or turn >= turn_rad:
            keys.append(i)
            dist = turn = 0.0
    return np.asarray(keys, dtype=np.int64)


def _seq_info(rel: FloatArray, opt: PoseGraphOptions) -> FloatArray:
    d = math.hypot(rel[0], rel[1])
    sxy2 = opt.seq_sigma_xy_m**2 + opt.seq_sigma_xy_per_sqrt_m**2 * d
    syaw2 = opt.seq_sigma_yaw_rad**2 + opt.seq_sigma_yaw_per_sqrt_m**2 * d
    return np.diag([1.0 / sxy2, 1.0 / sxy2, 1.0 / syaw2])


def confirm_closures(
    closures: list[Closure], kf: FloatArray, kpath: FloatArray, opt: PoseGraphOptions
) -> tuple[list[Closure], int]:
    """The closures that another closure (of another keyframe within ``confirm_path_m`` of
    path) agrees with: both put their keyframes where the chain between them says (within
    ``confirm_xy_m`` / ``confirm_yaw_rad``).  A chance alignment seldom has a twin; a real
    loop is seen from several keyframes.  Returns ``(confirmed, count of the others)``."""
    if not closures:
        return [], 0
    placed = np.array([compose(kf[c.a], c.z) for c in closures])
    bs = np.array([c.b for c in closures])
    keep = np.zeros(len(closures), dtype=bool)
    for i, c in enumerate(closures):
        near = np.flatnonzero((bs != c.b) & (np.abs(kpath[bs] - kpath[c.b]) <= opt.confirm_path_m))
        if near.size == 0:
            continue
        # where closure i puts the other keyframes, through the chain from its own
        chain = between(kf[c.b], kf[bs[near]])
        via = compose(np.repeat(placed[i][None, :], near.size, axis=0), chain)
        d = np.hypot(via[:, 0] - placed[near, 0], via[:, 1] - placed[near, 1])
        dyaw = np.abs(wrap(via[:, 2] - placed[near, 2]))
        keep[i] = bool(np.any((d <= opt.confirm_xy_m) & (dyaw <= opt.confirm_yaw_rad)))
    return [c for c, k in zip(closures, keep) if k], int((~keep).sum())


def relax_trajectory(
    scans: Iterable[LaserScan],
    trajectory: FloatArray,
    config: SlamConfig,
    options: PoseGraphOptions | None = None,
) -> tuple[FloatArray, dict[str, Any]]:
    """The relaxed trajectory (every scan) and the ``"pose_graph"`` block of stats.json.

    ``scans`` are the log's scans in trajectory order (one per row of ``trajectory``)."""
    opt = options or PoseGraphOptions()
    cpu0 = time.process_time()
    traj = np.asarray(trajectory, dtype=np.float64)
    n = traj.shape[0]
    store = ScanPoints(config, opt.match_range_m, n)
    for k, scan in enumerate(scans):
        if k >= n:
            break
        store.add(scan)
    store.finish()
    if len(store) != n:
        raise ValueError(f"{len(store)} scans for a trajectory of {n} poses")
    step = np.hypot(np.diff(traj[:, 0]), np.diff(traj[:, 1]))
    path = np.concatenate([[0.0], np.cumsum(step)])
    keys = select_keyframes(traj, opt.keyframe_travel_m, opt.keyframe_turn_rad)
    kf = traj[keys]
    kpath = path[keys]
    nk = keys.shape[0]
    edges: list[Edge] = []
    for a in range(nk - 1):
        rel = between(kf[a], kf[a + 1])
        edges.append(Edge(a, a + 1, rel, _seq_info(rel, opt)))
    matcher = LoopMatcher(config.resolution_m, opt)
    loop_info = np.diag(
        [
            1.0 / opt.loop_sigma_xy_m**2,
            1.0 / opt.loop_sigma_xy_m**2,
            1.0 / opt.loop_sigma_yaw_rad**2,
        ]
    )
    searches = skipped = 0
    rejected = {"low_score": 0, "ambiguous": 0, "few_points": 0, "unconfirmed": 0}
    closures: list[Closure] = []
    est = kf
    opt_info: dict[str, Any] = {}
    for rnd in range(opt.rounds):
        found: list[Closure] = []
        skip_until_m = -1.0
        for b in range(rnd % opt.search_every, nk, opt.search_every):
            if kpath[b] < skip_until_m:
                skipped += 1
                continue
            old = np.flatnonzero(kpath <= kpath[b] - opt.min_loop_path_m)
            if old.size == 0:
                continue
            d = np.hypot(est[old, 0] - est[b, 0], est[old, 1] - est[b, 1])
            near = old[d <= opt.candidate_radius_m]
            if near.size == 0:
                continue
            dn = np.hypot(est[near, 0] - est[b, 0], est[near, 1] - est[b, 1])
            targets = [int(near[np.argmin(dn)])]
            other = near[np.abs(kpath[near] - kpath[targets[0]]) > opt.min_loop_path_m]
            if other.size:
                do = np.hypot(est[other, 0] - est[b, 0], est[other, 1] - est[b, 1])
                targets.append(int(other[np.argmin(do)]))
            qsel = np.flatnonzero(np.abs(path - kpath[b]) <= opt.query_half_path_m)
            query = store.cloud(qsel, between(kf[b], traj[qsel]))
            query = voxel_filter(query, config.resolution_m, opt.max_query_points)
            if query.shape[0] < config.match_min_beams:
                rejected["few_points"] += 1
                continue
            for a in targets:
                ssel = np.flatnonzero(np.abs(path - kpath[a]) <= opt.submap_half_path_m)
                ssel = ssel[path[ssel] <= kpath[b] - opt.min_loop_path_m / 2.0]
                submap = store.cloud(ssel, between(kf[a], traj[ssel]))
                searches += 1
                res = matcher.match(query, submap, between(est[a], est[b]))
                if res.score < opt.min_score:
                    rejected["low_score"] += 1
                    continue
                if res.score - res.second < opt.min_margin:
                    rejected["ambiguous"] += 1
                    continue
                found.append(Closure(a, b, res.pose, res.score, res.second))
                skip_until_m = kpath[b] + opt.skip_after_closure_m
        found, unconfirmed = confirm_closures(found, est, kpath, opt)
        rejected["unconfirmed"] += unconfirmed
        closures.extend(found)
        if len(closures) > opt.max_closures:
            closures = sorted(closures, key=lambda c: -c.score)[: opt.max_closures]
        closures.sort(key=lambda c: (c.b, c.a))
        graph = edges + [Edge(c.a, c.b, c.z, loop_info.copy(), robust=True) for c in closures]
        est, opt_info = optimize(est, graph, iterations=opt.iterations, dcs_phi=opt.dcs_phi)
        for c, e in zip(closures, graph[len(edges) :]):
            c.weight = e.weight
        if not found:
            break
    del store
    relaxed_kf = est
    down = sum(1 for c in closures if c.weight < 0.5)
    # every scan: its keyframe's relaxed pose composed with the scan's pose relative to it
    owner = np.searchsorted(keys, np.arange(n), side="right") - 1
    relaxed = compose(relaxed_kf[owner], between(kf[owner], traj))
    move = relaxed - traj
    move_m = np.hypot(move[:, 0], move[:, 1])
    move_rad = np.abs(wrap(move[:, 2]))
    stats: dict[str, Any] = {
        "keyframes": int(nk),
        "searches": searches,
        "keyframes_skipped": skipped,
        "closures_accepted": len(closures),
        "closures_rejected": rejected,
        "closures_down_weighted": down,
        "optimizer": opt_info,
        "correction_m": {"mean": float(move_m.mean()), "max": float(move_m.max())},
        "correction_deg": {
            "mean": float(np.degrees(move_rad.mean())),
            "max": float(np.degrees(move_rad.max())),
        },
        "closures": [
            {
                "from_scan": int(keys[c.a]),
                "to_scan": int(keys[c.b]),
                "score": round(c.score, 4),
                "second": round(c.second, 4),
                "weight": round(c.weight, 4),
            }
            for c in closures
        ],
        "cpu_s": time.process_time() - cpu0,
    }
    return relaxed, stats


def rebuild_map(scans: Iterable[LaserScan], poses: FloatArray, config: SlamConfig) -> OccupancyGrid:
    """One grid of every scan at ``poses`` (the filter's map update kernel)."""
    maps = TileMaps(1, config.resolution_m, config.tile_cells)
    for k, scan in enumerate(scans):
        if k >= poses.shape[0]:
            break
        pose = poses[k]
        if not np.all(np.isfinite(pose)):
            continue
        prepared = prepare_scan(scan, config)
        if prepared.ends.shape[0] == 0:
            continue
        reach = prepared.max_reach_m + 1.0
        maps.ensure_covers(pose[0] - reach, pose[1] - reach, pose[0] + reach, pose[1] + reach, 4.0)
        maps.integrate(pose[None, :].copy(), prepared.origin, prepared.ends, prepared.is_hit)
    return maps.occupancy_grid(0, config.occupied_threshold)
