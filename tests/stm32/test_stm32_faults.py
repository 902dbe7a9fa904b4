"""The fault injector: SPEC parsing, determinism, and an exact account of what it injected."""

from __future__ import annotations

import itertools
from collections import Counter, defaultdict

import can
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from stm32_helpers import run

from firmware_protocol.codec import decode, layout
from firmware_protocol.e2e import E2EChecker, E2EVerdict, crc16_ccitt_false
from firmware_protocol.faults import FaultInjector, FaultSpec, FaultSpecError
from firmware_protocol.frames import (
    FRAME_CLASS_BY_ID,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.receiver import FrameReceiver
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import Stm32Emulator

STM32_E2E = [fid for fid, cls in FRAME_CLASS_BY_ID.items() if cls.E2E and fid >= 0x0A0]
EXAMPLE = (
    "drop=0.05,crc=0.01,dup=0.01,reorder=0.02,dlc=0.01,unknown=0.01,silence=2.0@10.0,reset@20.0"
)


def drive(
    spec: str, until_s: float, seed: int = 1
) -> tuple[list[can.Message], dict, Stm32Emulator]:
    emu = Stm32Emulator(CircleSource(seed=seed), faults=FaultInjector(spec, seed=seed))

    def host(t: float) -> dict[str, int]:
        # like the daemon: enable = 0 until the STM32 is IDLE again (after boot or a reset)
        ready = emu.state in (Stm32State.IDLE, Stm32State.DRIVING)
        return {"throttle": 15, "steering": 32, "enable": int(t > 0.2 and ready)}

    msgs = run(emu, until_s, host)
    msgs += emu.flush()
    assert emu.faults is not None
    return msgs, emu.faults.report(), emu


class MiniReceiver:
    """The E2E part of a receiver (the protocol's E2EChecker) plus a resync on STATUS BOOT."""

    def __init__(self) -> None:
        self.checker = E2EChecker(
            {fid: layout(fid).counter_shift for fid in STM32_E2E},  # type: ignore[misc]
            {fid: c for fid in STM32_E2E if (c := layout(fid).cycle_s)},
        )
        self.unknown = 0
        self.segment_dlc = 0
        self.booted = 0
        self._state: int | None = None

    def feed(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        if cid not in FRAME_CLASS_BY_ID:
            self.unknown += 1
            return
        if cid == LidarSegment.FRAME_ID:
            self.segment_dlc += len(msg.data) != 8
            return
        if cid == Stm32Status.FRAME_ID and len(msg.data) == 8 and msg.data[0] & 0xF == 0:
            # a BOOT status after running: the board reset, its counters restart
            if self._state not in (None, Stm32State.BOOT):
                self.booted += 1
                self.checker.resync()
            self._state = Stm32State.BOOT
        verdict = self.checker.check(cid, bytes(msg.data), msg.timestamp)
        if verdict is E2EVerdict.OK and cid == Stm32Status.FRAME_ID:
            self._state = msg.data[0] & 0xF


def test_example_spec_parses_and_prints_back() -> None:
    spec = FaultSpec.parse(EXAMPLE)
    assert str(spec) == EXAMPLE
    assert {k for k, _p, _t in spec.rates} == {"drop", "crc", "dup", "reorder", "dlc", "unknown"}
    assert spec.silences[0][:2] == (10.0, 2.0) and spec.resets == ((20.0, False),)
    assert FaultSpec.parse("").empty and FaultSpec.parse(None).empty
    s = FaultSpec.parse(" drop@1.5/odometry , wdreset@3, silence=0.5@2/0x200 ")
    assert s.exact[0][:2] == ("drop", 1.5) and s.exact[0][2].ids == {0x100}
    assert s.resets == ((3.0, True),) and s.silences[0][2].ids == {0x200}


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("drop=2", "probability must be <= 1"),
        ("drop=0.6,crc=0.6", "add up to 1.2 > 1"),
        ("melt=0.1", "unknown kind 'melt'"),
        ("drop=0.1/wheels", "unknown target 'wheels'"),
        ("silence=2.0", "silence=DURATION@TIME"),
        ("drop", "KIND=PROBABILITY"),
        ("drop=x", "probability 'x' is not a number"),
        ("reset@-1", "must be a finite number >= 0"),
        ("drop=0.1,drop=0.2", "given twice"),
        ("drop=0.1/0x900", "not an 11-bit id"),
    ],
)
def test_bad_specs_name_the_item(spec: str, message: str) -> None:
    with pytest.raises(FaultSpecError, match=message):
        FaultSpec.parse(spec)


def test_same_seed_same_faults_other_seed_other_faults() -> None:
    a, ra, _ = drive("drop=0.05,crc=0.02,dup=0.02,reorder=0.05,unknown=0.01", 3.0, seed=4)
    b, rb, _ = drive("drop=0.05,crc=0.02,dup=0.02,reorder=0.05,unknown=0.01", 3.0, seed=4)
    _c, rc, _ = drive("drop=0.05,crc=0.02,dup=0.02,reorder=0.05,unknown=0.01", 3.0, seed=5)
    key = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in a]
    assert key == [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in b]
    assert ra == rb and ra["injected"] != rc["injected"]


def test_receiver_counts_equal_injected_counts() -> None:
    msgs, rep, emu = drive("drop=0.04,crc=0.02,dlc=0.02,dup=0.02,reorder=0.03,unknown=0.01", 30.0)
    rx = MiniReceiver()
    for m in msgs:
        rx.feed(m)
    st = rx.checker.stats
    exp = rep["expected"]
    assert exp["crc_errors"] > 5 and exp["lost_frames"] > 5  # the test exercises something
    assert st.crc_errors == exp["crc_errors"]
    assert st.dlc_errors == exp["dlc_errors"]
    assert rx.segment_dlc == exp["dlc_errors_segment"]
    assert st.duplicates == exp["duplicates"]
    assert st.counter_values_missing == exp["counter_values_missing"]
    assert st.lost_frames == exp["lost_frames"]
    assert rx.unknown == exp["unknown_ids"]
    assert rep["ambiguous_gaps"] == 0
    # the frame account balances: in = out + removed - added
    n_in, n_out = sum(rep["frames_in"].values()), sum(rep["frames_out"].values())
    t = rep["totals"]
    assert n_out == len(msgs) == sum(emu.frames_sent.values())
    assert n_out == n_in - t.get("drop", 0) + t.get("dup", 0) + t.get("unknown", 0)


def test_dropped_segments_and_e2e_frames_are_counted_apart() -> None:
    msgs, rep, _ = drive("drop=0.05", 10.0)
    per_id = rep["injected"]["drop"]
    assert rep["dropped_segments"] == per_id["LIDAR_SEGMENT"] > 0
    assert rep["dropped_e2e"] == sum(n for k, n in per_id.items() if k != "LIDAR_SEGMENT")
    got = Counter(m.arbitration_id for m in msgs)
    assert got[LidarSegment.FRAME_ID] == rep["frames_in"]["LIDAR_SEGMENT"] - per_id["LIDAR_SEGMENT"]
    # per revolution: segments that arrived + segments_lost = 120 for every closed revolution
    seen: dict[int, int] = defaultdict(int)
    for m in msgs:
        if m.arbitration_id == LidarSegment.FRAME_ID:
            seen[m.data[0]] += 1
    assert rep["scans"]["segments_lost"] == per_id["LIDAR_SEGMENT"]


def test_exact_schedule_hits_the_first_eligible_frame() -> None:
    msgs, rep, _ = drive("drop@1.0/odometry,dup@2.0/status,crc@3.0/trailer,unknown@4.0", 5.0)
    odo_t = [round(m.timestamp, 6) for m in msgs if m.arbitration_id == Odometry.FRAME_ID]
    assert 1.0 not in odo_t and 0.99 in odo_t and 1.01 in odo_t
    status_t = [round(m.timestamp, 6) for m in msgs if m.arbitration_id == Stm32Status.FRAME_ID]
    assert status_t.count(2.0) == 2 and status_t.count(1.9) == 1
    assert rep["totals"] == {"crc": 1, "drop": 1, "dup": 1, "unknown": 1}
    assert rep["injected"]["crc"] == {"LIDAR_SCAN_TRAILER": 1}
    assert rep["expected"]["counter_values_missing"] == 2  # the odometry drop and the bad CRC
    assert rep["expected"]["lost_frames"] == 1


def test_silence_of_a_target_and_of_the_whole_board() -> None:
    msgs, rep, _ = drive("silence=0.5@1.0/lidar,silence=0.3@3.0", 4.0)
    lidar_ids = (LidarScanHeader.FRAME_ID, LidarSegment.FRAME_ID, LidarScanTrailer.FRAME_ID)
    in_lidar_gap = [m for m in msgs if 1.0 <= m.timestamp < 1.5 and m.arbitration_id in lidar_ids]
    assert not in_lidar_gap
    assert any(1.0 <= m.timestamp < 1.5 and m.arbitration_id == Odometry.FRAME_ID for m in msgs)
    assert not [m for m in msgs if 3.0 <= m.timestamp < 3.3]
    sil = rep["injected"]["silence"]
    assert sil["ODOMETRY"] == 30 and sil["STM32_STATUS"] == 3
    # 30 odometry frames silenced: a gap >= 16 is ambiguous for a 4-bit counter
    assert rep["ambiguous_gaps"] >= 1
    assert rep["counter_gaps"]["ODOMETRY"]["lost"] == 30


def test_reset_from_the_spec_is_performed_and_hides_open_gaps() -> None:
    msgs, rep, emu = drive("reset@2.0,wdreset@3.0,drop@1.985/odometry,drop@3.0/status", 4.0)
    assert emu.resets == 2 and emu.watchdog_resets == 1
    assert rep["resets"] == 2 and rep["watchdog_resets"] == 1
    boots = [
        m.timestamp
        for m in msgs
        if m.arbitration_id == Stm32Status.FRAME_ID and decode(m).state == Stm32State.BOOT
    ]
    # the BOOT status at 3.0 s was dropped; the host made the STM32 IDLE again by 3.1 s
    assert boots == pytest.approx([0.0, 2.0])
    # the odometry frame dropped at 1.99 s is the last before the reset: its gap is never seen;
    # the BOOT status at 3.0 s is the first after a reset: nothing to compare its counter with
    assert rep["gaps_hidden_by_reset"] == 1 and rep["unseen_losses"] == 1
    assert rep["expected"]["counter_values_missing"] == 0


def test_reorder_sends_a_segment_after_its_successor() -> None:
    msgs, rep, _ = drive("reorder=0.1", 3.0)
    n = rep["injected"]["reorder"]["LIDAR_SEGMENT"]
    assert n > 10
    order = [(m.data[0], m.data[1]) for m in msgs if m.arbitration_id == LidarSegment.FRAME_ID]
    swaps = sum(1 for a, b in itertools.pairwise(order) if a[0] == b[0] and b[1] < a[1])
    assert swaps == n
    assert len(order) == len(set(order))  # nothing lost or doubled


def test_corrupt_segment_breaks_the_trailer_checksum() -> None:
    msgs, rep, _ = drive("corrupt@1.0", 2.0)
    assert rep["scans"]["corrupted_intact"] == 1
    scans: dict[int, dict[int, bytes]] = defaultdict(dict)
    bad = 0
    for m in msgs:
        if m.arbitration_id == LidarScanHeader.FRAME_ID:
            scans[m.data[0]] = {}
        elif m.arbitration_id == LidarSegment.FRAME_ID:
            scans[m.data[0]][m.data[1]] = bytes(m.data[2:8])
        elif m.arbitration_id == LidarScanTrailer.FRAME_ID:
            f = decode(m)
            got = b"".join(scans[f.scan_id][i] for i in range(120))
            bad += crc16_ccitt_false(got) != f.checksum
    assert bad == 1


@pytest.mark.parametrize("seed", [1, 2])
def test_frame_receiver_counts_equal_injected_counts(seed: int) -> None:
    spec = "drop=0.03,crc=0.01,dlc=0.01,dup=0.01,reorder=0.02,unknown=0.01,reset@7.0,wdreset@12.0"
    msgs, rep, _ = drive(spec, 15.0, seed=seed)
    rx = FrameReceiver()
    for m in msgs:
        rx.feed(m)
    rx.flush()
    got = rx.stats.as_dict()
    exp = rep["expected"]
    assert rep["ambiguous_gaps"] == 0
    for key in (
        "crc_errors",
        "dlc_errors",
        "dlc_errors_segment",
        "duplicates",
        "unknown_ids",
        "stm32_resets",
        "counter_values_missing",
        "lost_frames",
    ):
        assert got[key] == exp[key], key


def test_corrupted_intact_scan_is_a_checksum_mismatch_for_the_receiver() -> None:
    msgs, rep, _ = drive("corrupt@1.0,corrupt@2.5", 4.0)
    rx = FrameReceiver()
    for m in msgs:
        rx.feed(m)
    rx.flush()
    assert rep["scans"]["corrupted_intact"] == 2
    assert rx.stats.as_dict()["checksum_mismatches"] == 2


# no shrinking: each example simulates 2 s of bus traffic
@settings(max_examples=12, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(
    drop=st.floats(0, 0.2),
    crc=st.floats(0, 0.1),
    dlc=st.floats(0, 0.1),
    dup=st.floats(0, 0.1),
    reorder=st.floats(0, 0.2),
    unknown=st.floats(0, 0.05),
    reset_at=st.one_of(st.none(), st.floats(0.05, 1.9)),
    seed=st.integers(0, 2**16),
)
def test_any_spec_balances_and_matches_the_receiver(
    drop: float,
    crc: float,
    dlc: float,
    dup: float,
    reorder: float,
    unknown: float,
    reset_at: float | None,
    seed: int,
) -> None:
    spec = f"drop={drop},crc={crc},dlc={dlc},dup={dup},reorder={reorder},unknown={unknown}"
    if reset_at is not None:
        spec += f",reset@{reset_at}"
    msgs, rep, _ = drive(spec, 2.0, seed=seed)
    t = rep["totals"]
    n_in, n_out = sum(rep["frames_in"].values()), sum(rep["frames_out"].values())
    assert n_out == len(msgs) == n_in - t.get("drop", 0) + t.get("dup", 0) + t.get("unknown", 0)
    rx = FrameReceiver()
    for m in msgs:
        rx.feed(m)
    rx.flush()
    got = rx.stats.as_dict()
    for key in ("crc_errors", "dlc_errors", "unknown_ids"):
        assert got[key] == rep["expected"][key], key
    exact = rep["indistinct_resets"] == 0 and rep["boot_status_lost"] == 0
    if exact:
        assert got["stm32_resets"] == rep["expected"]["stm32_resets"]
    # gap counters with a reset: see test_reset_after_a_skip_to_counter_0 (receiver heuristic)
    if exact and rep["ambiguous_gaps"] == 0 and reset_at is None:
        for key in ("duplicates", "counter_values_missing", "lost_frames"):
            assert got[key] == rep["expected"][key], key


def test_resets_a_receiver_cannot_see_exactly_are_reported() -> None:
    # the first STATUS after the reset at 0.5 s is destroyed: nothing on the bus says BOOT
    _msgs, rep, _ = drive("reset@0.5,crc@0.5/status", 1.0)
    assert rep["indistinct_resets"] == 0 and rep["boot_status_lost"] == 1
    _msgs, rep, _ = drive("reset@0.5,drop@0.6/status", 1.0)
    assert rep["indistinct_resets"] == 0 and rep["boot_status_lost"] == 0


@pytest.mark.parametrize("reset_at", [0.05, 1.65])
def test_boot_status_with_a_repeated_counter_is_still_a_reset(reset_at: float) -> None:
    # at 0.05 s the receiver has seen only the BOOT status of 0.0 s, and the STATUS at 1.6 s
    # has counter 0 (the 17th): in both cases the new BOOT status (counter 0 again) repeats the
    # last counter, but its payload differs, so the receiver counts the reset
    msgs, rep, _ = drive(f"reset@{reset_at}", 2.0)
    assert rep["indistinct_resets"] == 0 and rep["boot_status_lost"] == 0
    rx = FrameReceiver()
    for m in msgs:
        rx.feed(m)
    rx.flush()
    assert rx.stats.as_dict()["stm32_resets"] == rep["expected"]["stm32_resets"] == 1


def test_reset_between_two_statuses_is_not_counted_as_loss() -> None:
    # the STATUS at 0.2 s has counter 2; the reset at 0.255 s sends BOOT (counter 0) 55 ms later
    msgs, rep, _ = drive("reset@0.255", 1.0)
    rx = FrameReceiver()
    for m in msgs:
        rx.feed(m)
    got = rx.stats.as_dict()
    assert rep["indistinct_resets"] == rep["boot_status_lost"] == 0
    assert got["stm32_resets"] == 1
    assert (got["duplicates"], got["counter_values_missing"], got["lost_frames"]) == (0, 0, 0)


def test_reset_after_a_skip_to_counter_0() -> None:
    # ODOMETRY at 0.31 s is dropped, so the one at 0.32 s (counter 0) ends a skip of 1; the
    # reset at 0.325 s restarts the counters (BOOT status first, then ODOMETRY counter 0)
    msgs, rep, _ = drive("drop@0.305/odometry,reset@0.325", 1.0)
    rx = FrameReceiver()
    for m in msgs:
        rx.feed(m)
    got = rx.stats.as_dict()
    assert rep["indistinct_resets"] == rep["boot_status_lost"] == rep["ambiguous_gaps"] == 0
    assert got["stm32_resets"] == 1
    assert (got["duplicates"], got["counter_values_missing"], got["lost_frames"]) == (0, 1, 1)
