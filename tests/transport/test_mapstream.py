"""Dirty tiles reassemble to exactly the published map: growth, gaps, restarts, late joiners."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carslam.errors import ConfigError, TransportError
from carslam.transport import mapstream as ms
from carslam.transport import schema as s


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def tiler(clock: Clock, *, tile: int = 8, period: float = 5.0, max_bytes: int = 1 << 20):
    return ms.MapTiler(
        stream=42, tile_cells=tile, keyframe_period_s=period, max_message_bytes=max_bytes,
        clock=clock,
    )  # fmt: skip


def wire(msgs: list[s.MapMsg]) -> list[s.MapMsg]:
    """Through the real codec, as a subscriber sees them."""
    out = []
    for m in msgs:
        back = s.decode_pub(s.encode_pub(m), max_bytes=1 << 24)
        assert isinstance(back, s.MapMsg)
        out.append(back)
    return out


def publish(t: ms.MapTiler, grid, origin, res=0.05) -> list[s.MapMsg]:
    msgs = t.prepare(grid, origin, res)
    t.commit()
    return wire(msgs)


def paint(rng, grid, n=30) -> None:
    h, w = grid.shape
    for _ in range(n):
        grid[rng.integers(0, h), rng.integers(0, w)] = rng.integers(0, 101)


def assert_same(asm: ms.MapAssembler, grid, origin) -> None:
    assert asm.state is not None and not asm.need_snapshot
    np.testing.assert_array_equal(asm.state.grid, grid)
    assert asm.state.origin_xy_m == origin


def test_first_publication_is_keyframe_then_only_dirty_tiles() -> None:
    clock = Clock()
    t = tiler(clock)
    grid = np.full((40, 50), -1, np.int8)
    grid[3, 4] = 100
    (key,) = publish(t, grid, (0.0, 0.0))
    assert key.key and key.seq == 1 and key.tile_rc.tolist() == [[0, 0]]
    grid[20, 49] = 0
    grid[21, 48] = 0
    clock.t = 1.0
    (delta,) = publish(t, grid, (0.0, 0.0))
    assert not delta.key and delta.seq == 2 and delta.tile_rc.tolist() == [[2, 6]]
    assert delta.cells.size == 8 * 2  # clipped edge tile: 8 rows x 2 columns
    assert t.prepare(grid, (0.0, 0.0), 0.05) == []  # nothing changed: nothing sent
    clock.t = 6.0
    (key2,) = publish(t, grid, (0.0, 0.0))
    assert key2.key and key2.seq == 3


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_random_growth_and_edits_reassemble_exactly(seed) -> None:
    rng = np.random.default_rng(seed)
    clock = Clock()
    t = tiler(clock, tile=int(rng.integers(3, 12)), period=1e9)
    asm = ms.MapAssembler()
    res = 0.05
    grid = np.full((int(rng.integers(1, 30)), int(rng.integers(1, 30))), -1, np.int8)
    origin = (0.0, 0.0)
    for _ in range(12):
        paint(rng, grid, 10)
        if rng.random() < 0.4:  # grow (or shrink) by whole cells on any side
            left, bottom = (int(v) for v in rng.integers(-3, 6, 2))
            right, top = (int(v) for v in rng.integers(-3, 6, 2))
            h, w = grid.shape
            nh, nw = max(1, h + bottom + top), max(1, w + left + right)
            origin = (origin[0] - left * res, origin[1] - bottom * res)
            grid = ms.shift_grid(grid, (bottom, left), (nh, nw))
        for m in publish(t, grid, origin, res):
            asm.on_message(m)
        if asm.need_snapshot:  # only before the first keyframe
            pytest.fail("assembler lost sync without a gap")
        assert_same(asm, grid, origin)
    assert t.stats["keyframes"] == 1


def test_non_integer_shift_or_resolution_change_sends_keyframe() -> None:
    clock = Clock()
    t = tiler(clock)
    asm = ms.MapAssembler()
    grid = np.zeros((10, 10), np.int8)
    for m in publish(t, grid, (0.0, 0.0)):
        asm.on_message(m)
    (m,) = publish(t, grid, (0.013, 0.0))
    assert m.key
    asm.on_message(m)
    assert_same(asm, grid, (0.013, 0.0))
    (m,) = publish(t, grid, (0.013, 0.0), res=0.1)
    assert m.key


def test_late_joiner_gets_snapshot_then_buffered_deltas() -> None:
    clock = Clock()
    rng = np.random.default_rng(1)
    t = tiler(clock, period=1e9)
    grid = np.full((64, 64), -1, np.int8)
    for _ in range(5):
        paint(rng, grid)
        publish(t, grid, (1.0, 2.0))
    asm = ms.MapAssembler()
    # joins: subscribes, deltas 6 and 7 arrive before the snapshot (taken at seq 6)
    paint(rng, grid)
    (d6,) = publish(t, grid, (1.0, 2.0))
    snap_state = t.snapshot()
    assert snap_state is not None and snap_state.seq == 6
    snap = wire([ms.snapshot_message(snap_state, t.tile_cells)])[0]
    paint(rng, grid)
    (d7,) = publish(t, grid, (1.0, 2.0))
    asm.on_message(d6)
    asm.on_message(d7)
    assert asm.need_snapshot and asm.state is None
    asm.on_snapshot(snap)
    assert_same(asm, grid, (1.0, 2.0))
    assert asm.state is not None and asm.state.seq == 7


def test_missed_first_keyframe_after_an_empty_snapshot_asks_again() -> None:
    """A client that joins before the daemon has a map gets "no map yet"; if its SUB socket
    then misses the first keyframe (slow joiner), the deltas alone must make it ask again."""
    clock = Clock()
    rng = np.random.default_rng(3)
    t = tiler(clock, period=1e9)
    asm = ms.MapAssembler()
    asm.on_snapshot(None)
    assert not asm.need_snapshot and asm.state is None
    grid = np.full((32, 32), -1, np.int8)
    publish(t, grid, (0.0, 0.0))  # the keyframe: missed
    paint(rng, grid)
    for m in publish(t, grid, (0.0, 0.0)):
        asm.on_message(m)
    assert asm.need_snapshot and asm.state is None and asm.stats["missed_keyframes"] == 1
    state = t.snapshot()
    assert state is not None
    asm.on_snapshot(wire([ms.snapshot_message(state, t.tile_cells)])[0])
    assert_same(asm, grid, (0.0, 0.0))


def test_missed_delta_triggers_resync() -> None:
    clock = Clock()
    rng = np.random.default_rng(2)
    t = tiler(clock, period=1e9)
    asm = ms.MapAssembler()
    grid = np.full((32, 32), -1, np.int8)
    for m in publish(t, grid, (0.0, 0.0)):
        asm.on_message(m)
    paint(rng, grid)
    publish(t, grid, (0.0, 0.0))  # lost at a full queue
    paint(rng, grid)
    for m in publish(t, grid, (0.0, 0.0)):
        asm.on_message(m)
    assert asm.need_snapshot and asm.stats["gaps"] == 1 and asm.stats["missed"] == 1
    state = t.snapshot()
    assert state is not None
    asm.on_snapshot(wire([ms.snapshot_message(state, t.tile_cells)])[0])
    assert_same(asm, grid, (0.0, 0.0))
    # a duplicate is ignored
    paint(rng, grid)
    (m,) = publish(t, grid, (0.0, 0.0))
    asm.on_message(m)
    asm.on_message(m)
    assert asm.stats["stale"] == 1
    assert_same(asm, grid, (0.0, 0.0))


def test_publisher_restart_is_detected() -> None:
    clock = Clock()
    t = tiler(clock, period=1e9)
    asm = ms.MapAssembler()
    grid = np.zeros((8, 8), np.int8)
    for m in publish(t, grid, (0.0, 0.0)):
        asm.on_message(m)
    t2 = ms.MapTiler(stream=43, tile_cells=8, keyframe_period_s=1e9, max_message_bytes=1 << 20)
    grid2 = np.full((8, 8), 50, np.int8)
    msgs = t2.prepare(grid2, (0.0, 0.0), 0.05)
    t2.commit()
    grid2[0, 0] = 1
    delta = t2.prepare(grid2, (0.0, 0.0), 0.05)
    t2.commit()
    asm.on_message(wire(delta)[0])  # delta of an unknown stream: resync
    assert asm.need_snapshot and asm.stats["stream_changes"] == 1
    asm.on_message(wire(msgs)[0])  # its keyframe is authoritative
    asm.on_message(wire(delta)[0])
    assert_same(asm, grid2, (0.0, 0.0))


def test_large_changes_are_split_under_the_size_limit() -> None:
    clock = Clock()
    t = tiler(clock, tile=16, max_bytes=4096)
    asm = ms.MapAssembler()
    rng = np.random.default_rng(3)
    grid = rng.integers(-1, 101, (100, 90)).astype(np.int8)
    msgs = t.prepare(grid, (0.0, 0.0), 0.05)
    t.commit()
    assert len(msgs) >= 3 and msgs[0].key and not any(m.key for m in msgs[1:])
    assert [m.seq for m in msgs] == list(range(1, len(msgs) + 1))
    for m in msgs:
        frame = s.encode_pub(m, compression="none")
        assert len(frame) <= 4096
        asm.on_message(s.decode_pub(frame, max_bytes=4096))  # type: ignore[arg-type]
    assert_same(asm, grid, (0.0, 0.0))


def test_rollback_keeps_changes_for_the_next_delta() -> None:
    clock = Clock()
    t = tiler(clock, period=1e9)
    asm = ms.MapAssembler()
    grid = np.full((16, 16), -1, np.int8)
    for m in publish(t, grid, (0.0, 0.0)):
        asm.on_message(m)
    grid[1, 1] = 100
    t.prepare(grid, (0.0, 0.0), 0.05)
    t.rollback()  # not sent
    grid[15, 15] = 0
    (m,) = publish(t, grid, (0.0, 0.0))
    assert m.seq == 2 and m.tile_rc.tolist() == [[0, 0], [1, 1]]
    asm.on_message(m)
    assert_same(asm, grid, (0.0, 0.0))


def test_bad_grids_are_refused_clearly() -> None:
    t = tiler(Clock())
    with pytest.raises(TransportError, match="int8"):
        t.prepare(np.zeros((4, 4), np.float32), (0.0, 0.0), 0.05)
    with pytest.raises(TransportError, match="2-D"):
        t.prepare(np.zeros(4, np.int8), (0.0, 0.0), 0.05)
    with pytest.raises(TransportError, match="finite"):
        t.prepare(np.zeros((4, 4), np.int8), (float("nan"), 0.0), 0.05)
    with pytest.raises(ConfigError, match="map_tile_cells"):
        tiler(Clock(), tile=64, max_bytes=2048)
