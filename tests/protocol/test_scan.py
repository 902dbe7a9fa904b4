"""Scan segmenter and reassembler: every rule of the contract, plus property tests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.e2e import crc16_ccitt_false
from firmware_protocol.frames import LidarScanHeader, LidarScanTrailer, LidarSegment
from firmware_protocol.scan import (
    MAX_BINS,
    ReassembledScan,
    ScanReassembler,
    ScanSegmenter,
    scan_checksum,
)


def _ranges(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = rng.integers(150, 12000, n).astype(np.uint16)
    r[rng.random(n) < 0.05] = 0  # some genuine "no return" bins
    return r


def test_segmenter_frames() -> None:
    ranges = _ranges(360)
    seg = ScanSegmenter()
    header, segments, trailer = seg.frames(
        7, ranges, tick_ms=2050, period_10us=18182, invalid_samples=3
    )
    assert header == LidarScanHeader(scan_id=7, n_bins=360, period=18182, tick_ms=2, counter=0)
    assert len(segments) == 120
    assert segments[5] == LidarSegment(7, 5, *(int(x) for x in ranges[15:18]))
    assert trailer.segments_sent == 120 and trailer.invalid_samples == 3
    assert trailer.checksum == crc16_ccitt_false(ranges.astype("<u2").tobytes())
    assert trailer.checksum == scan_checksum(ranges)
    again = seg.frames(8, ranges, 0, 18182)
    assert (again.header.counter, again.trailer.counter) == (1, 1)
    seg.reset()
    assert seg.frames(9, ranges, 0, 18182).header.counter == 0
    # every frame encodes (ranges in range, counters in range)
    for frame in again.all_frames():
        codec.encode(frame)


def test_segmenter_pads_last_segment() -> None:
    header, segments, _ = ScanSegmenter().frames(0, [1, 2, 3, 4], 0, 100)
    assert header.n_bins == 4 and header.n_segments == 2
    assert segments[1] == LidarSegment(0, 1, 4, 0, 0)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(0, np.uint16),
        np.zeros(MAX_BINS + 1, np.uint16),
        np.array([1.5]),
        np.array([-1]),
        np.array([70000]),
        np.zeros((3, 3), np.uint16),
    ],
)
def test_segmenter_rejects_bad_ranges(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="ranges_mm"):
        ScanSegmenter().frames(0, bad, 0, 18182)


def _feed(
    rx: ScanReassembler, frames: list, t0: float = 0.0, dt: float = 0.0015
) -> list[ReassembledScan]:
    out = []
    for i, f in enumerate(frames):
        t = t0 + i * dt
        closed = rx.poll(t)
        if closed is not None:
            out.append(closed)
        if isinstance(f, LidarScanHeader):
            closed = rx.header(f, t)
        elif isinstance(f, LidarSegment):
            closed = rx.segment(f, t)
        else:
            closed = rx.trailer(f, t)
        if closed is not None:
            out.append(closed)
    return out


def test_complete_scan() -> None:
    ranges = _ranges(360)
    rx = ScanReassembler()
    (scan,) = _feed(rx, ScanSegmenter().frames(3, ranges, 100, 18182, 5).all_frames(), t0=10.0)
    assert scan.complete and scan.checksum_ok and scan.trailer_received
    assert np.array_equal(scan.ranges_mm, ranges) and scan.ranges_mm.dtype == np.uint16
    assert not scan.missing.any()
    assert (scan.scan_id, scan.tick_ms, scan.period_10us, scan.n_bins) == (3, 100, 18182, 360)
    assert scan.timestamp == 10.0 and scan.closed_timestamp > 10.0
    assert scan.invalid_samples == 5 and scan.fraction_received == 1.0
    assert scan.period_s == pytest.approx(0.18182)
    assert scan.angles_rad()[90] == pytest.approx(np.pi / 2)
    assert scan.bin_time_offsets_s()[180] == pytest.approx(0.09091)
    assert not scan.ranges_mm.flags.writeable
    assert rx.stats.scans_complete == 1 and rx.stats.scans_dropped == 0


def test_out_of_order_segments() -> None:
    ranges = _ranges(360, seed=2)
    header, segments, trailer = ScanSegmenter().frames(1, ranges, 0, 18182)
    order = np.random.default_rng(5).permutation(len(segments))
    (scan,) = _feed(ScanReassembler(), [header, *(segments[i] for i in order), trailer])
    assert scan.complete and np.array_equal(scan.ranges_mm, ranges)


def test_missing_segments_marked_missing_not_no_return() -> None:
    ranges = _ranges(360, seed=3)
    header, segments, trailer = ScanSegmenter().frames(1, ranges, 0, 18182)
    lost = {0, 17, 119}
    rx = ScanReassembler(trailer_grace_s=0.0)
    kept = [s for s in segments if s.segment not in lost]
    (scan,) = _feed(rx, [header, *kept, trailer])
    assert not scan.complete and scan.checksum_ok is None
    expected_missing = np.zeros(360, bool)
    for i in lost:
        expected_missing[3 * i : 3 * i + 3] = True
    assert np.array_equal(scan.missing, expected_missing)
    assert np.array_equal(scan.ranges_mm[~scan.missing], ranges[~expected_missing])
    assert scan.n_missing == 9 and scan.segments_received == 117
    assert rx.stats.scans_partial == 1 and rx.stats.segments_missing == 3


def test_too_few_bins_dropped() -> None:
    ranges = _ranges(360)
    header, segments, trailer = ScanSegmenter().frames(1, ranges, 0, 18182)
    rx = ScanReassembler(min_fraction=0.5, trailer_grace_s=0.0)
    assert _feed(rx, [header, *segments[:59], trailer]) == []  # 177 of 360 bins
    assert rx.stats.scans_sparse == 1 and rx.stats.scans_dropped == 1
    rx2 = ScanReassembler(min_fraction=0.5, trailer_grace_s=0.0)
    (scan,) = _feed(rx2, [header, *segments[:60], trailer])  # exactly half
    assert scan.n_missing == 180


def test_checksum_mismatch_dropped() -> None:
    ranges = _ranges(360)
    header, segments, trailer = ScanSegmenter().frames(1, ranges, 0, 18182)
    segs = list(segments)
    segs[40] = LidarSegment(1, 40, segs[40].range_0 ^ 1, segs[40].range_1, segs[40].range_2)
    rx = ScanReassembler()
    assert _feed(rx, [header, *segs, trailer]) == []
    assert rx.stats.checksum_mismatches == 1 and rx.stats.scans_dropped == 1
    assert rx.stats.scans_complete == 0


def test_new_header_closes_previous_without_trailer() -> None:
    seg = ScanSegmenter()
    a = seg.frames(1, _ranges(360, 1), 0, 18182)
    b = seg.frames(2, _ranges(360, 2), 182, 18182)
    rx = ScanReassembler()
    scans = _feed(rx, [a.header, *a.segments, *b.all_frames()])
    assert [s.scan_id for s in scans] == [1, 2]
    assert not scans[0].complete and not scans[0].trailer_received
    assert not scans[0].missing.any()  # all bins there, but unverified
    assert scans[1].complete
    assert rx.stats.trailers_missing == 1 and rx.stats.scans_partial == 1


def test_headerless_segments_dropped_once() -> None:
    seg = ScanSegmenter()
    a = seg.frames(1, _ranges(360, 1), 0, 18182)
    b = seg.frames(2, _ranges(360, 2), 182, 18182)
    c = seg.frames(3, _ranges(360, 3), 364, 18182)
    rx = ScanReassembler()
    scans = _feed(rx, [*a.all_frames(), *b.segments, b.trailer, *c.all_frames()])
    assert [s.scan_id for s in scans] == [1, 3]
    assert rx.stats.scans_headerless == 1 and rx.stats.scans_dropped == 1
    assert rx.stats.orphan_segments == 121


def test_header_behind_its_first_segments() -> None:
    ranges = _ranges(360, 4)
    header, segments, trailer = ScanSegmenter().frames(5, ranges, 0, 18182)
    rx = ScanReassembler()
    (scan,) = _feed(rx, [*segments[:2], header, *segments[2:], trailer])
    assert scan.complete and np.array_equal(scan.ranges_mm, ranges)
    s = rx.stats
    assert (s.scans_headerless, s.scans_dropped, s.orphan_segments) == (0, 0, 0)


def test_segment_of_next_scan_closes_open_one() -> None:
    seg = ScanSegmenter()
    a = seg.frames(1, _ranges(360, 1), 0, 18182)
    b = seg.frames(2, _ranges(360, 2), 182, 18182)
    rx = ScanReassembler()
    # a's trailer and b's header lost
    scans = _feed(rx, [a.header, *a.segments, *b.segments[:3]])
    assert len(scans) == 1 and scans[0].scan_id == 1 and not scans[0].missing.any()


def test_duplicate_and_bad_segments_counted() -> None:
    header, segments, trailer = ScanSegmenter().frames(1, _ranges(30), 0, 18182)
    rx = ScanReassembler()
    bogus = LidarSegment(1, 10, 1, 2, 3)  # 30 bins = segments 0..9
    copy = LidarSegment(1, 2, 9, 9, 9)  # a second, different copy of segment 2
    (scan,) = _feed(rx, [header, segments[2], copy, bogus, *segments, trailer])
    assert scan.complete  # the first copy of segment 2 won, the checksum agrees
    assert rx.stats.duplicate_segments == 2 and rx.stats.bad_segments == 1


def test_late_segment_within_grace_completes() -> None:
    ranges = _ranges(360)
    header, segments, trailer = ScanSegmenter().frames(1, ranges, 0, 18182)
    rx = ScanReassembler(trailer_grace_s=0.05)
    frames = [header, *segments[:-1], trailer, segments[-1]]
    (scan,) = _feed(rx, frames, dt=0.001)
    assert scan.complete


def test_grace_expires_to_partial() -> None:
    ranges = _ranges(360)
    header, segments, trailer = ScanSegmenter().frames(1, ranges, 0, 18182)
    rx = ScanReassembler(trailer_grace_s=0.05)
    assert _feed(rx, [header, *segments[:-1], trailer], dt=0.001) == []
    assert rx.deadline == pytest.approx(0.120 + 0.05)
    assert rx.poll(0.16) is None
    scan = rx.poll(0.2)
    assert scan is not None and scan.n_missing == 3 and scan.trailer_received
    # a segment arriving after that is an orphan of a closed revolution, nothing more
    assert rx.segment(segments[-1], 0.21) is None
    assert rx.stats.orphan_segments == 1 and rx.stats.scans_headerless == 0


def test_stale_scan_closed_by_poll_and_flush() -> None:
    header, segments, _ = ScanSegmenter().frames(1, _ranges(360), 0, 18182)
    rx = ScanReassembler()
    _feed(rx, [header, *segments], t0=1.0, dt=0.001)
    assert rx.poll(1.3) is None
    scan = rx.poll(1.0 + 2 * 0.18182 + 0.051)
    assert scan is not None and not scan.trailer_received
    assert rx.flush() is None
    _feed(rx, [header, *segments[:100]])
    flushed = rx.flush()
    assert flushed is not None and flushed.segments_received == 100


def test_malformed_header_ignored() -> None:
    rx = ScanReassembler()
    assert rx.header(LidarScanHeader(scan_id=1, n_bins=0)) is None
    assert rx.header(LidarScanHeader(scan_id=1, n_bins=MAX_BINS + 1)) is None
    assert rx.stats.malformed_frames == 2 and rx.deadline is None


def test_orphan_trailer() -> None:
    rx = ScanReassembler()
    assert rx.trailer(LidarScanTrailer(scan_id=4)) is None
    assert rx.stats.orphan_segments == 1


def test_min_fraction_validated() -> None:
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="min_fraction"):
            ScanReassembler(bad)


@settings(max_examples=60, deadline=None)
@given(
    n_bins=st.integers(1, 400),
    seed=st.integers(0, 2**32 - 1),
    loss=st.floats(0.0, 0.6),
    shuffle=st.booleans(),
    dup=st.floats(0.0, 0.2),
)
def test_random_loss_reorder(
    n_bins: int, seed: int, loss: float, shuffle: bool, dup: float
) -> None:
    rng = np.random.default_rng(seed)
    ranges = rng.integers(0, 65536, n_bins).astype(np.uint16)
    header, segments, trailer = ScanSegmenter().frames(9, ranges, 0, 18182)
    kept = [s for s in segments if rng.random() >= loss]
    kept += [s for s in kept if rng.random() < dup]
    if shuffle:
        kept = [kept[i] for i in rng.permutation(len(kept))]
    rx = ScanReassembler(min_fraction=0.5, trailer_grace_s=0.0)
    scans = _feed(rx, [header, *kept, trailer])
    got = {s.segment for s in kept}
    missing = np.ones(n_bins, bool)
    for i in got:
        missing[3 * i : 3 * i + 3] = False
    s = rx.stats
    assert s.scans_complete + s.scans_partial + s.scans_dropped == 1
    if len(got) == len(segments):
        assert len(scans) == 1 and scans[0].complete
        assert np.array_equal(scans[0].ranges_mm, ranges)
    elif n_bins - missing.sum() < 0.5 * n_bins:
        assert scans == [] and s.scans_sparse == 1
    else:
        (scan,) = scans
        assert not scan.complete
        assert np.array_equal(scan.missing, missing)
        assert np.array_equal(scan.ranges_mm[~missing], ranges[~missing])
        assert (scan.ranges_mm[missing] == 0).all()
    assert s.segments_missing == len(segments) - len(got)
    assert s.duplicate_segments == len(kept) - len(got)
