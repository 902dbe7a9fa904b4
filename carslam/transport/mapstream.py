"""Map streaming: dirty tiles with sequence numbers, keyframes, and the clone pattern.

Publisher side, :class:`MapTiler` keeps the last *published* grid.  Each update is diffed
against it tile by tile (``tile_cells`` square tiles; numpy ``any`` over a padded reshape) and
only the tiles with a changed cell travel, in one or more ``map`` messages with consecutive
sequence numbers (split to stay under the message size limit).  A keyframe (``key``: start from
all-unknown, then every tile that is not entirely unknown) is sent first, every
``keyframe_period_s``, and whenever a delta cannot express the change (another resolution, or
an origin shift that is not a whole number of cells).  When the grid GROWS (or shrinks), the
delta carries the new geometry and both ends first shift the old cells by the origin
difference (:func:`shift_grid`) and then diff / apply tiles, so growth costs only the tiles that
really changed.

Subscriber side, :class:`MapAssembler` implements the ZeroMQ guide's "clone" pattern (ch. 5,
"Reliable Pub-Sub"): subscribe first, buffer deltas, ask the ROUTER for a snapshot (a keyframe
with the publisher's current sequence number), apply it, then the buffered deltas newer than
it.  A gap in the sequence (a delta lost at a full queue), a change of publisher stream id
(daemon restart) or a delta that does not fit sets :attr:`MapAssembler.need_snapshot` again.
The invariant the tests check: after the assembler has caught up, its grid equals the grid
last given to the publisher, cell for cell.

Grids are int8 (-1 unknown, 0..100), row 0 = lowest y, ``origin_xy_m`` = map-frame corner of
cell (0, 0) (nav_msgs/OccupancyGrid conventions).
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from carslam.errors import ConfigError, TransportError
from carslam.transport.schema import MAX_MAP_SIDE_CELLS, MapMsg

UNKNOWN = -1
#: a shift counts as "whole cells" when within this fraction of a cell of an integer
SHIFT_TOLERANCE_CELLS = 1e-3
#: bytes reserved in a map message for everything but the cells and the tile index
MESSAGE_OVERHEAD_BYTES = 512

Grid = npt.NDArray[np.int8]


@dataclass(frozen=True, eq=False)
class MapState:
    """A published map: what a snapshot returns and what the assembler holds."""

    stream: int
    seq: int
    grid: Grid  #: (height, width) int8
    origin_xy_m: tuple[float, float]
    resolution_m: float


def check_grid(
    grid: object, origin_xy_m: object, resolution_m: object
) -> tuple[Grid, float, float, float]:
    """Validate a map given to the publisher: (grid, ox, oy, res), or raise TransportError."""
    if not isinstance(grid, np.ndarray) or grid.ndim != 2:
        raise TransportError(f"map grid must be a 2-D numpy array, got {type(grid).__name__}")
    if grid.dtype != np.int8:
        raise TransportError(f"map grid must be int8 (-1 unknown, 0..100), got {grid.dtype}")
    if grid.shape[0] > MAX_MAP_SIDE_CELLS or grid.shape[1] > MAX_MAP_SIDE_CELLS:
        raise TransportError(f"map grid {grid.shape} exceeds {MAX_MAP_SIDE_CELLS} cells a side")
    try:
        ox, oy = (float(v) for v in origin_xy_m)  # type: ignore[attr-defined]
        res = float(resolution_m)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise TransportError(
            f"map origin_xy_m {origin_xy_m!r} / resolution_m {resolution_m!r} are not numbers"
        ) from None
    if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(res) and res > 0):
        raise TransportError(f"map origin ({ox}, {oy}) / resolution {res} must be finite, res > 0")
    return grid, ox, oy, res


def cell_offset(
    old_origin_xy_m: tuple[float, float], new_origin_xy_m: tuple[float, float], resolution_m: float
) -> tuple[int, int] | None:
    """(rows, cols) where old cell (0, 0) lands in the new grid; None if not whole cells."""
    out = []
    for old, new in (
        (old_origin_xy_m[1], new_origin_xy_m[1]),
        (old_origin_xy_m[0], new_origin_xy_m[0]),
    ):
        cells = (old - new) / resolution_m
        whole = round(cells)
        if abs(cells - whole) > SHIFT_TOLERANCE_CELLS:
            return None
        out.append(int(whole))
    return out[0], out[1]


def shift_grid(old: Grid, offset_rc: tuple[int, int], new_shape: tuple[int, int]) -> Grid:
    """A ``new_shape`` grid of unknown cells with ``old`` copied in at ``offset_rc`` (clipped)."""
    new = np.full(new_shape, UNKNOWN, dtype=np.int8)
    dr, dc = offset_rc
    r0, c0 = max(0, dr), max(0, dc)
    r1 = min(new_shape[0], dr + old.shape[0])
    c1 = min(new_shape[1], dc + old.shape[1])
    if r1 > r0 and c1 > c0:
        new[r0:r1, c0:c1] = old[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
    return new


def _tile_any(mask: npt.NDArray[np.bool_], tile: int) -> npt.NDArray[np.uint32]:
    """(k, 2) (tile_row, tile_col) of the tiles where ``mask`` has a True cell, row-major."""
    h, w = mask.shape
    if h == 0 or w == 0:
        return np.zeros((0, 2), dtype=np.uint32)
    # OR over each band of `tile` rows, then over each band of columns (ragged edges included)
    rows = np.logical_or.reduceat(mask, np.arange(0, h, tile), axis=0)
    hit = np.logical_or.reduceat(rows, np.arange(0, w, tile), axis=1)
    return np.argwhere(hit).astype(np.uint32).reshape(-1, 2)


def dirty_tiles(old: Grid, new: Grid, tile: int) -> npt.NDArray[np.uint32]:
    """Tiles of ``new`` where any cell differs from ``old`` (same shape)."""
    return _tile_any(old != new, tile)


def known_tiles(grid: Grid, tile: int) -> npt.NDArray[np.uint32]:
    """Tiles of ``grid`` with at least one cell that is not unknown (what a keyframe carries)."""
    return _tile_any(grid != UNKNOWN, tile)


def pack_tiles(grid: Grid, tile_rc: npt.NDArray[np.uint32], tile: int) -> npt.NDArray[np.int8]:
    """The cells of the listed tiles, concatenated, each tile in C order."""
    parts = [
        grid[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile].ravel()
        for r, c in tile_rc.astype(np.int64)
    ]
    if not parts:
        return np.zeros(0, dtype=np.int8)
    return np.concatenate(parts).astype(np.int8, copy=False)


def apply_tiles(grid: Grid, msg: MapMsg) -> None:
    """Write the tiles of ``msg`` into ``grid`` (which has the message's geometry)."""
    t = msg.tile_cells
    pos = 0
    for r, c in msg.tile_rc.astype(np.int64):
        h, w = msg.tile_shape(int(r), int(c))
        grid[r * t : r * t + h, c * t : c * t + w] = msg.cells[pos : pos + h * w].reshape(h, w)
        pos += h * w


def apply_map_message(state: MapState | None, msg: MapMsg) -> MapState | None:
    """The state after ``msg``; None if ``msg`` is a delta that cannot apply to ``state``."""
    shape = (msg.height, msg.width)
    if msg.key:
        grid = np.full(shape, UNKNOWN, dtype=np.int8)
    else:
        if state is None or state.stream != msg.stream or state.resolution_m != msg.resolution_m:
            return None
        if state.grid.shape == shape and state.origin_xy_m == msg.origin_xy_m:
            grid = state.grid.copy()
        else:
            offset = cell_offset(state.origin_xy_m, msg.origin_xy_m, msg.resolution_m)
            if offset is None:
                return None
            grid = shift_grid(state.grid, offset, shape)
    apply_tiles(grid, msg)
    return MapState(msg.stream, msg.seq, grid, msg.origin_xy_m, msg.resolution_m)


class MapTiler:
    """Turns successive grids into keyframe / delta :class:`MapMsg` s (publisher side).

    ``prepare(grid, origin, res)`` returns the messages and keeps the result pending;
    ``commit()`` makes it the published state (call it once the first message went out) and
    ``rollback()`` forgets it (nothing was sent; the next update diffs against the old state).
    """

    def __init__(
        self,
        *,
        stream: int,
        tile_cells: int,
        keyframe_period_s: float,
        max_message_bytes: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        budget = max_message_bytes - MESSAGE_OVERHEAD_BYTES
        if tile_cells * tile_cells + 8 > budget:
            raise ConfigError(
                f"transport.map_tile_cells = {tile_cells} gives {tile_cells**2}-byte tiles that "
                f"do not fit in transport.max_message_bytes = {max_message_bytes}"
            )
        self.stream = stream
        self.tile_cells = tile_cells
        self.keyframe_period_s = keyframe_period_s
        self.cell_budget_bytes = budget
        self.clock = clock
        self.state: MapState | None = None
        self.seq = 0  #: sequence number of the last committed message
        self.stats: Counter[str] = Counter()
        self._pending: tuple[MapState | None, int, bool, Grid, npt.NDArray[np.uint32]] | None = None
        self._last_key_s = -math.inf
        self._force_key = False

    def force_keyframe(self) -> None:
        """Make the next update a keyframe (e.g. after a partially sent delta)."""
        self._force_key = True

    def prepare(
        self, grid: Grid, origin_xy_m: tuple[float, float], resolution_m: float
    ) -> list[MapMsg]:
        grid, ox, oy, res = check_grid(grid, origin_xy_m, resolution_m)
        origin = (ox, oy)
        now = self.clock()
        old = self.state
        base: Grid | None = None
        if (
            old is not None
            and not self._force_key
            and now - self._last_key_s < self.keyframe_period_s
            and old.resolution_m == res
        ):
            if old.grid.shape == grid.shape and old.origin_xy_m == origin:
                base = old.grid
            else:
                offset = cell_offset(old.origin_xy_m, origin, res)
                if offset is not None:
                    base = shift_grid(old.grid, offset, grid.shape)
        key = base is None
        tile = self.tile_cells
        if key:
            rc = known_tiles(grid, tile)
        else:
            assert base is not None and old is not None
            rc = dirty_tiles(base, grid, tile)
            if rc.shape[0] == 0 and old.grid.shape == grid.shape and old.origin_xy_m == origin:
                self._pending = None
                self.stats["unchanged"] += 1
                return []
        chunks = self._chunks(grid, rc)
        msgs = []
        seq = self.seq
        h, w = grid.shape
        for i, chunk in enumerate(chunks):
            seq += 1
            msgs.append(
                MapMsg(
                    stream=self.stream,
                    seq=seq,
                    key=key and i == 0,
                    origin_xy_m=origin,
                    resolution_m=res,
                    width=w,
                    height=h,
                    tile_cells=tile,
                    tile_rc=chunk,
                    cells=pack_tiles(grid, chunk, tile),
                )
            )
        if base is not None and base is old.grid:  # type: ignore[union-attr]
            # same geometry: commit copies only the dirty tiles into the published grid
            self._pending = (None, seq, key, grid, rc)
        else:
            snapshot = MapState(self.stream, seq, grid.copy(), origin, res)
            self._pending = (snapshot, seq, key, grid, rc)
        return msgs

    def _chunks(self, grid: Grid, rc: npt.NDArray[np.uint32]) -> list[npt.NDArray[np.uint32]]:
        t = self.tile_cells
        h, w = grid.shape
        sizes = (
            np.minimum(t, h - rc[:, 0].astype(np.int64) * t)
            * np.minimum(t, w - rc[:, 1].astype(np.int64) * t)
            + 8
        )
        chunks: list[npt.NDArray[np.uint32]] = []
        start, acc = 0, 0
        for i, size in enumerate(sizes.tolist()):
            if acc + size > self.cell_budget_bytes:
                chunks.append(rc[start:i])
                start, acc = i, 0
            acc += size
        chunks.append(rc[start:])
        return chunks

    def commit(self, *, complete: bool = True) -> None:
        """The prepared messages went out (``complete=False``: only some of them)."""
        if self._pending is None:
            return
        state, seq, key, grid, rc = self._pending
        if state is None:
            assert self.state is not None
            published = self.state.grid
            t = self.tile_cells
            for r, c in rc.astype(np.int64):
                published[r * t : (r + 1) * t, c * t : (c + 1) * t] = grid[
                    r * t : (r + 1) * t, c * t : (c + 1) * t
                ]
            old = self.state
            state = MapState(self.stream, seq, published, old.origin_xy_m, old.resolution_m)
        self.state, self.seq = state, seq
        self._pending = None
        if key:
            self._last_key_s = self.clock()
            self._force_key = False
            self.stats["keyframes"] += 1
        else:
            self.stats["deltas"] += 1
        if not complete:
            self.force_keyframe()

    def rollback(self) -> None:
        self._pending = None
        self.stats["rolled_back"] += 1

    def snapshot(self) -> MapState | None:
        """The last published map with its sequence number (for the snapshot server).

        Its grid is updated in place by the next commit: copy it to keep it."""
        return self.state


def snapshot_message(state: MapState, tile_cells: int) -> MapMsg:
    """A keyframe message holding the whole of ``state`` (no size split: a ROUTER reply)."""
    rc = known_tiles(state.grid, tile_cells)
    h, w = state.grid.shape
    return MapMsg(
        stream=state.stream,
        seq=state.seq,
        key=True,
        origin_xy_m=state.origin_xy_m,
        resolution_m=state.resolution_m,
        width=w,
        height=h,
        tile_cells=tile_cells,
        tile_rc=rc,
        cells=pack_tiles(state.grid, rc, tile_cells),
    )


class MapAssembler:
    """Rebuilds the publisher's map from snapshot + deltas (subscriber side, clone pattern)."""

    def __init__(self, *, max_buffered: int = 256) -> None:
        self.state: MapState | None = None
        self.need_snapshot = True
        self.stats: Counter[str] = Counter()
        self._buffer: deque[MapMsg] = deque(maxlen=max_buffered)
        self.version = 0  #: increments whenever the grid changes (for redraws)

    def on_message(self, msg: MapMsg) -> None:
        """A ``map`` message from the PUB socket."""
        st = self.state
        if msg.key and (st is None or st.stream != msg.stream or msg.seq > st.seq):
            self._set(apply_map_message(None, msg))
            self.stats["keyframes"] += 1
            self._drain()
            return
        if st is None or st.stream != msg.stream or self.need_snapshot:
            if not self.need_snapshot:
                # a delta with no base: a restarted publisher, or the first keyframe was missed
                # (a "no map yet" snapshot reply, then the SUB joined after the keyframe)
                self.stats["stream_changes" if st is not None else "missed_keyframes"] += 1
                self.need_snapshot = True
            self._buffer.append(msg)
            return
        if msg.seq <= st.seq:
            self.stats["stale"] += 1
            return
        if msg.seq > st.seq + 1:
            self.stats["gaps"] += 1
            self.stats["missed"] += msg.seq - st.seq - 1
            self.need_snapshot = True
            self._buffer.append(msg)
            return
        self._apply(msg)

    def on_snapshot(self, msg: MapMsg | None) -> None:
        """The map of a snapshot reply (None: the publisher has no map yet)."""
        self.stats["snapshots"] += 1
        if msg is None:
            # nothing published yet: the first keyframe will arrive on the PUB socket
            self.need_snapshot = False
            self._buffer.clear()
            return
        st = self.state
        if (
            st is not None
            and st.stream == msg.stream
            and st.seq >= msg.seq
            and not self.need_snapshot
        ):
            return  # we are already ahead of this snapshot
        self._set(apply_map_message(None, msg))
        self._drain()

    def _apply(self, msg: MapMsg) -> None:
        new = apply_map_message(self.state, msg)
        if new is None:
            self.stats["unappliable"] += 1
            self.need_snapshot = True
            self._buffer.append(msg)
            return
        self._set(new)
        self.stats["deltas"] += 1

    def _set(self, state: MapState | None) -> None:
        self.state = state
        self.need_snapshot = state is None
        self.version += 1

    def _drain(self) -> None:
        pending = sorted(self._buffer, key=lambda m: m.seq)
        self._buffer.clear()
        for msg in pending:
            st = self.state
            if st is None or msg.stream != st.stream or msg.seq <= st.seq:
                continue
            if msg.seq != st.seq + 1:
                self.stats["gaps"] += 1
                self.need_snapshot = True
                self._buffer.extend(m for m in pending if m.seq >= msg.seq)
                return
            self._apply(msg)
