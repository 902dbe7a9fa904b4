"""Per-particle occupancy grids that share memory: copy-on-write tiles in one pool.

GMapping gives every particle its own map and shares unchanged parts through reference-counted
patches (Grisetti et al. 2007, section V).  Here every particle's grid is a small table of tile
numbers into one pool of ``T x T``-cell tiles (:mod:`carslam.mapping.kernels` describes the cell
channels).  Resampling copies *tables*, not cells: the copies share every tile, and a tile is
duplicated only when a particle first writes into it while another still refers to it
(:func:`~carslam.mapping.kernels.integrate_scans`).  Tiles no particle refers to any more go
back to a free stack after resampling.  The map grows as the car explores by re-indexing the
tables (new rows/columns of "unknown" tiles); cell coordinates never change, so nothing is
copied but the tables.

Memory.  The pool lives in a private anonymous memory mapping (:class:`TilePool`).  Enlarging
it is ``mremap(2)`` (Python's ``mmap.resize``): the kernel moves the pages, so growth copies
no cells and never holds the old and the new pool at once, and the free tail of the pool is
untouched zero pages that cost no RAM until a tile is first used.  Where ``mremap`` is not
available (or a view of the pool is still held elsewhere) the pool falls back to
allocate-and-copy.  The peak resident size of the maps is therefore the peak number of tiles in
use, not 2.5x the pool's capacity.

:class:`OccupancyGrid` is the exported, dense map of one particle (ROS ``nav_msgs/OccupancyGrid``
conventions: row 0 is the lowest y, ``origin_xy_m`` is the lower-left corner of cell (0, 0)).
"""

from __future__ import annotations

import math
import mmap
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.mapping import kernels

FloatArray = npt.NDArray[np.float64]

#: rows per band when a grid is converted for export (bounds the temporaries)
EXPORT_ROWS = 256


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """A dense occupancy map: probability of each cell being occupied, NaN where unknown."""

    origin_xy_m: tuple[float, float]  #: map-frame position of the lower-left corner of cell (0, 0)
    resolution_m: float
    probability: npt.NDArray[np.float32]  #: (rows, cols); row 0 = lowest y; NaN = unknown
    occupied_threshold: float = 0.25  #: probabilities above this are walls (GMapping occ_thresh)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.probability.shape[0]), int(self.probability.shape[1]))

    @property
    def width_m(self) -> float:
        return self.probability.shape[1] * self.resolution_m

    @property
    def height_m(self) -> float:
        return self.probability.shape[0] * self.resolution_m

    def to_occupancy_int8(self) -> npt.NDArray[np.int8]:
        """ROS ``nav_msgs/OccupancyGrid`` data: -1 unknown, else 0..100.

        ``probability`` is GMapping's hit ratio, for which a wall is anything above
        ``occupied_threshold`` (0.25).  So that ROS tools with map_server's defaults
        (``occupied_thresh`` 0.65, ``free_thresh`` 0.196) show the same walls, the ratio is
        remapped piecewise linearly: ``[0, threshold] -> [0, 65]``, ``[threshold, 1] ->
        [65, 100]`` (monotone; 0 stays 0, 1 stays 100).  Computed in bands of
        :data:`EXPORT_ROWS` rows, so the float64 temporaries stay small on a large map.
        """
        p = self.probability
        out = np.full(p.shape, -1, dtype=np.int8)
        thr = min(max(self.occupied_threshold, 1e-6), 1.0 - 1e-6)
        for r in range(0, p.shape[0], EXPORT_ROWS):
            band = p[r : r + EXPORT_ROWS]
            known = np.isfinite(band)
            v = band[known].astype(np.float64)
            scaled = np.where(v <= thr, 0.65 * v / thr, 0.65 + 0.35 * (v - thr) / (1.0 - thr))
            out[r : r + EXPORT_ROWS][known] = np.clip(np.rint(scaled * 100.0), 0, 100).astype(
                np.int8
            )
        return out

    def to_trinary_int8(self) -> npt.NDArray[np.int8]:
        """Like slam_gmapping's published map: -1 unknown, 100 above the threshold, else 0."""
        p = self.probability
        out = np.full(p.shape, -1, dtype=np.int8)
        known = np.isfinite(p)
        out[known] = np.where(p[known] > self.occupied_threshold, 100, 0).astype(np.int8)
        return out

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(row, col) of the cell containing the map-frame point (may be outside the grid)."""
        col = math.floor((x_m - self.origin_xy_m[0]) / self.resolution_m)
        row = math.floor((y_m - self.origin_xy_m[1]) / self.resolution_m)
        return row, col


class TilePool:
    """A float32 ``(capacity, channels, T, T)`` array that grows in place when it can.

    The array is a view of a private anonymous ``mmap``; :meth:`grow` drops that view and
    resizes the mapping (``mremap``, no copy), or - if resizing is impossible - allocates a new
    mapping and copies.  Anyone holding ``array`` across :meth:`grow` keeps a view of the old
    storage (which forces the copying path); callers re-read ``array`` after growing.
    """

    def __init__(self, capacity: int, channels: int, tile_cells: int) -> None:
        if capacity < 1:
            raise ValueError(f"tile pool capacity must be >= 1, got {capacity}")
        self.cell_shape = (int(channels), int(tile_cells), int(tile_cells))
        self.tile_bytes = 4 * channels * tile_cells * tile_cells
        self.resized_in_place = 0  #: growths done by mremap
        self.copied = 0  #: growths done by allocate-and-copy
        self._mm: mmap.mmap | None = None
        self.array = self._allocate(int(capacity))

    @property
    def capacity(self) -> int:
        return int(self.array.shape[0])

    def _view(self, mm: mmap.mmap, capacity: int) -> npt.NDArray[np.float32]:
        flat = np.frombuffer(mm, dtype=np.float32, count=capacity * self.tile_bytes // 4)
        return flat.reshape((capacity, *self.cell_shape))

    def _allocate(self, capacity: int) -> npt.NDArray[np.float32]:
        private = getattr(mmap, "MAP_PRIVATE", None)
        if private is None:  # no POSIX mmap flags (Windows): plain zeroed array
            self._mm = None
            return np.zeros((capacity, *self.cell_shape), dtype=np.float32)
        # MAP_PRIVATE: a shared anonymous mapping cannot grow with mremap (SIGBUS past the end)
        self._mm = mmap.mmap(-1, capacity * self.tile_bytes, flags=private)
        return self._view(self._mm, capacity)

    def release(self, free_tiles: npt.NDArray[np.integer]) -> int:
        """Give the memory of unused tiles back to the system; returns the bytes released.

        ``madvise(MADV_DONTNEED)`` on the whole pages inside runs of consecutive free tiles: the
        pages read as zeros afterwards and cost no RAM until written again (a tile is cleared
        or overwritten when it is allocated anyway).  A no-op without mmap/madvise support.
        """
        mm = self._mm
        advise = getattr(mmap, "MADV_DONTNEED", None)
        if mm is None or advise is None or not hasattr(mm, "madvise") or len(free_tiles) == 0:
            return 0
        idx = np.sort(np.asarray(free_tiles, dtype=np.int64))
        breaks = np.flatnonzero(np.diff(idx) != 1) + 1
        starts = np.concatenate([idx[:1], idx[breaks]])
        ends = np.concatenate([idx[breaks - 1], idx[-1:]]) + 1
        page = mmap.PAGESIZE
        released = 0
        for lo, hi in zip(starts.tolist(), ends.tolist()):
            a = -(-lo * self.tile_bytes // page) * page  # first whole page of the run
            b = hi * self.tile_bytes // page * page
            if b > a:
                try:
                    mm.madvise(advise, a, b - a)
                except OSError:
                    return released
                released += b - a
        return released

    def grow(self, capacity: int) -> npt.NDArray[np.float32]:
        """Enlarge to ``capacity`` tiles (new tiles are zero); returns the new ``array``."""
        old = self.capacity
        if capacity <= old:
            return self.array
        mm = self._mm
        if mm is not None:
            del self.array  # our view must go before the mapping may move
            try:
                mm.resize(capacity * self.tile_bytes)
            except (BufferError, OSError, SystemError, TypeError, ValueError):
                self.array = self._view(mm, old)
            else:
                self.array = self._view(mm, capacity)
                self.resized_in_place += 1
                return self.array
        previous = self.array
        self.array = self._allocate(capacity)
        self.array[:old] = previous
        self.copied += 1
        return self.array


class TileMaps:
    """The grids of ``n`` particles: a tile pool, reference counts and one table per particle.

    ``tables[p, i, j]`` is the tile of particle ``p`` covering global tile row ``ty0 + i``,
    column ``tx0 + j`` (-1 = unknown).
    """

    def __init__(self, n_particles: int, resolution_m: float, tile_cells: int, capacity: int = 64):
        if tile_cells & (tile_cells - 1) or tile_cells < 1:
            raise ValueError(f"tile_cells must be a power of two, got {tile_cells}")
        self.res = float(resolution_m)
        self.tile_cells = int(tile_cells)
        self.shift = int(tile_cells).bit_length() - 1
        t = self.tile_cells
        self.pool = TilePool(capacity, kernels.N_CHANNELS, t)
        self.tiles = self.pool.array
        self.refcount = np.zeros(capacity, dtype=np.int32)
        self.free_stack = np.arange(capacity - 1, -1, -1, dtype=np.int32)
        self.free_top = np.array([capacity], dtype=np.int64)
        self.tx0 = 0
        self.ty0 = 0
        self.tables = np.full((n_particles, 0, 0), -1, dtype=np.int32)
        self.grown = 0  #: how often the tables were re-indexed
        self.pool_grown = 0  #: how often the pool was enlarged

    # -- sizes ---------------------------------------------------------------------------------

    @property
    def n_particles(self) -> int:
        return int(self.tables.shape[0])

    @property
    def capacity(self) -> int:
        return int(self.tiles.shape[0])

    @property
    def tiles_in_use(self) -> int:
        return self.capacity - int(self.free_top[0])

    @property
    def tile_bytes(self) -> int:
        return self.pool.tile_bytes

    def bytes_in_use(self) -> int:
        return self.tiles_in_use * self.tile_bytes + int(self.tables.nbytes)

    def tile_size_m(self) -> float:
        return self.tile_cells * self.res

    # -- growth --------------------------------------------------------------------------------

    def ensure_covers(
        self, x_lo: float, y_lo: float, x_hi: float, y_hi: float, margin_m: float
    ) -> bool:
        """Grow the tables so that the box is inside them (with ``margin_m`` more on a side
        that grows).  Returns True if the tables were re-indexed."""
        ts = self.tile_size_m()
        need = (
            math.floor(x_lo / ts),
            math.floor(y_lo / ts),
            math.floor(x_hi / ts),
            math.floor(y_hi / ts),
        )
        _, nty, ntx = self.tables.shape
        if nty and ntx:
            have = (self.tx0, self.ty0, self.tx0 + ntx - 1, self.ty0 + nty - 1)
            if (
                need[0] >= have[0]
                and need[1] >= have[1]
                and need[2] <= have[2]
                and need[3] <= have[3]
            ):
                return False
        else:
            have = (need[0], need[1], need[2], need[3])
        m = math.ceil(margin_m / ts)
        new_tx0 = min(have[0], need[0] - m) if need[0] < have[0] or not nty else have[0]
        new_ty0 = min(have[1], need[1] - m) if need[1] < have[1] or not nty else have[1]
        new_tx1 = max(have[2], need[2] + m) if need[2] > have[2] or not nty else have[2]
        new_ty1 = max(have[3], need[3] + m) if need[3] > have[3] or not nty else have[3]
        tables = np.full(
            (self.n_particles, new_ty1 - new_ty0 + 1, new_tx1 - new_tx0 + 1), -1, dtype=np.int32
        )
        if nty and ntx:
            oi, oj = self.ty0 - new_ty0, self.tx0 - new_tx0
            tables[:, oi : oi + nty, oj : oj + ntx] = self.tables
        self.tables = tables
        self.tx0, self.ty0 = new_tx0, new_ty0
        self.grown += 1
        return True

    def grow_pool(self, at_least: int) -> None:
        """Make room for ``at_least`` more free tiles (the pool grows by half or more)."""
        extra = max(int(at_least), self.capacity // 2, 16)
        old = self.capacity
        del self.tiles  # TilePool.grow can move the storage only if no view of it is left
        self.tiles = self.pool.grow(old + extra)
        self.refcount = np.concatenate([self.refcount, np.zeros(extra, dtype=np.int32)])
        top = int(self.free_top[0])
        free = np.concatenate(
            [np.arange(old + extra - 1, old - 1, -1, dtype=np.int32), self.free_stack[:top]]
        )
        self.free_stack = free
        self.free_top[0] = free.shape[0]
        self.pool_grown += 1

    # -- particles -----------------------------------------------------------------------------

    def integrate(
        self,
        poses: FloatArray,
        origin: FloatArray,
        ends: FloatArray,
        is_hit: npt.NDArray[np.uint8],
        rows: npt.NDArray[np.int64] | None = None,
    ) -> None:
        """Ray-trace one scan into the grids ``rows`` (default: all) at ``poses``, copy-on-write."""
        tables = self.tables if rows is None else np.ascontiguousarray(self.tables[rows])
        if tables.shape[0] != poses.shape[0]:
            raise ValueError(f"{poses.shape[0]} poses for {tables.shape[0]} grids")
        p = 0
        n = poses.shape[0]
        while p < n:
            p = kernels.integrate_scans(
                self.tiles,
                self.refcount,
                self.free_stack,
                self.free_top,
                tables,
                self.tx0,
                self.ty0,
                self.shift,
                self.res,
                poses,
                origin,
                ends,
                is_hit,
                p,
            )
            if p < n:
                self.grow_pool(self._bbox_tiles(poses[p], origin, ends) + n)
        if rows is not None:
            self.tables[rows] = tables

    def _bbox_tiles(self, pose: FloatArray, origin: FloatArray, ends: FloatArray) -> int:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pts = np.vstack([origin[None, :], ends])
        x = pose[0] + c * pts[:, 0] - s * pts[:, 1]
        y = pose[1] + s * pts[:, 0] + c * pts[:, 1]
        ts = self.tile_size_m()
        nx = math.floor(x.max() / ts) - math.floor(x.min() / ts) + 1
        ny = math.floor(y.max() / ts) - math.floor(y.min() / ts) + 1
        return int(nx * ny)

    def reindex(self, ancestors: npt.NDArray[np.int64]) -> None:
        """After resampling: particle ``k`` takes the grid of old particle ``ancestors[k]``.

        Tables are copied, tiles shared; reference counts are recounted and tiles no table
        refers to go back to the free stack.
        """
        self.tables = np.ascontiguousarray(self.tables[np.asarray(ancestors, dtype=np.int64)])
        self.recount()

    def share_from(self, source: int) -> None:
        """Every particle takes the grid of particle ``source`` (used after the first scan)."""
        self.reindex(np.full(self.n_particles, source, dtype=np.int64))

    def recount(self) -> None:
        """Recompute reference counts from the tables and rebuild the free stack."""
        # bincount of tile + 1 (bin 0 = the -1 entries): no boolean gather of the tables
        binned = np.bincount(self.tables.reshape(-1) + 1, minlength=self.capacity + 1)
        counts = binned[1:].astype(np.int32)
        self.refcount = counts
        free = np.flatnonzero(counts == 0)[::-1].astype(np.int32)
        self.free_stack = np.concatenate(
            [free, np.zeros(self.capacity - free.shape[0], dtype=np.int32)]
        )
        self.free_top[0] = free.shape[0]

    # -- export --------------------------------------------------------------------------------

    def dense(self, particle: int) -> tuple[npt.NDArray[np.float32], int, int]:
        """(cells[rows, cols, channel], cx0, cy0): the particle's whole table as a dense array;
        dense cell (0, 0) is global cell (cx0, cy0)."""
        table = self.tables[particle]
        nty, ntx = table.shape
        t = self.tile_cells
        out = np.zeros((nty * t, ntx * t, kernels.N_CHANNELS), dtype=np.float32)
        for i, j in zip(*np.nonzero(table >= 0)):
            out[i * t : (i + 1) * t, j * t : (j + 1) * t] = self.tiles[table[i, j]].transpose(
                1, 2, 0
            )
        return out, self.tx0 * t, self.ty0 * t

    def occupancy_grid(self, particle: int, occupied_threshold: float = 0.25) -> OccupancyGrid:
        """The particle's map cropped to the observed cells.

        Built tile by tile: a first pass finds the bounding box of the cells with visits, a
        second divides hits by visits straight into the cropped float32 array, so the export
        of a large map costs that array and nothing of the size of the whole table.
        """
        self.pool.release(self.free_stack[: int(self.free_top[0])])
        table = self.tables[particle]
        t = self.tile_cells
        tiles = [
            (i, j, int(table[i, j])) for i, j in zip(*(a.tolist() for a in np.nonzero(table >= 0)))
        ]
        r0 = c0 = math.inf
        r1 = c1 = -math.inf
        for i, j, tile in tiles:
            known = self.tiles[tile, kernels.VISITS] > 0
            rows = np.flatnonzero(known.any(axis=1))
            if rows.size == 0:
                continue
            cols = np.flatnonzero(known.any(axis=0))
            r0, r1 = min(r0, i * t + int(rows[0])), max(r1, i * t + int(rows[-1]) + 1)
            c0, c1 = min(c0, j * t + int(cols[0])), max(c1, j * t + int(cols[-1]) + 1)
        if r0 == math.inf:
            return OccupancyGrid(
                origin_xy_m=(0.0, 0.0),
                resolution_m=self.res,
                probability=np.full((0, 0), np.nan, dtype=np.float32),
                occupied_threshold=occupied_threshold,
            )
        r0, r1, c0, c1 = int(r0), int(r1), int(c0), int(c1)
        prob = np.full((r1 - r0, c1 - c0), np.nan, dtype=np.float32)
        for i, j, tile in tiles:
            # the part of tile (i, j) inside the crop, in tile and in crop coordinates
            a, b = max(r0 - i * t, 0), min(r1 - i * t, t)
            c, d = max(c0 - j * t, 0), min(c1 - j * t, t)
            if a >= b or c >= d:
                continue
            v = self.tiles[tile, kernels.VISITS, a:b, c:d]
            h = self.tiles[tile, kernels.HITS, a:b, c:d]
            ra, ca = i * t + a - r0, j * t + c - c0
            np.divide(h, v, out=prob[ra : ra + b - a, ca : ca + d - c], where=v > 0)
        return OccupancyGrid(
            origin_xy_m=((self.tx0 * t + c0) * self.res, (self.ty0 * t + r0) * self.res),
            resolution_m=self.res,
            probability=prob,
            occupied_threshold=occupied_threshold,
        )
