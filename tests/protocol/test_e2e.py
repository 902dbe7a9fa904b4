"""CRC check values and the receiver-side E2E checker."""

from __future__ import annotations

import crccheck.crc
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.e2e import (
    E2EChecker,
    E2EVerdict,
    crc8_sae_j1850,
    crc16_ccitt_false,
    e2e_crc,
)
from firmware_protocol.frames import DriveCmd, Odometry


def test_check_values() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc8_sae_j1850(b"") == 0x00  # init 0xFF xor 0xFF
    assert crc16_ccitt_false(b"") == 0xFFFF


@settings(deadline=None)  # the machine is shared: time is not the property
@given(st.binary(max_size=800))
def test_crcs_match_crccheck(data: bytes) -> None:
    assert crc8_sae_j1850(data) == crccheck.crc.Crc8SaeJ1850.calc(data)
    assert crc16_ccitt_false(data) == crccheck.crc.Crc16CcittFalse.calc(data)


@settings(deadline=None)  # the machine is shared: time is not the property
@given(st.integers(0, 0x7FF), st.binary(min_size=7, max_size=8))
def test_e2e_crc_covers_id_then_data(frame_id: int, data: bytes) -> None:
    expected = crc8_sae_j1850(bytes((frame_id & 0xFF, frame_id >> 8)) + data[:7])
    assert e2e_crc(frame_id, data) == expected


def test_e2e_crc_rejects_extended_id() -> None:
    with pytest.raises(ValueError, match="11-bit"):
        e2e_crc(0x800, bytes(7))


def _checker() -> E2EChecker:
    shifts = {k: v.counter_shift for k, v in codec.LAYOUTS.items() if v.counter_shift}
    cycles = {k: v.cycle_s for k, v in codec.LAYOUTS.items() if v.cycle_s}
    return E2EChecker(shifts, cycles)


def _odo(counter: int) -> bytes:
    return codec.encode_data(Odometry(tick_ms=counter * 10, counter=counter % 16))


def test_in_sequence_frames_pass() -> None:
    chk = _checker()
    for i in range(40):
        assert chk.check(0x100, _odo(i), i * 0.01) is E2EVerdict.OK
    assert chk.stats.as_dict()["lost_frames"] == 0
    assert chk.stats.counter_values_missing == 0


def test_bad_crc_and_dlc_are_dropped_and_explain_the_gap() -> None:
    chk = _checker()
    assert chk.check(0x100, _odo(0), 0.00) is E2EVerdict.OK
    bad = bytearray(_odo(1))
    bad[7] ^= 0x01
    assert chk.check(0x100, bytes(bad), 0.01) is E2EVerdict.BAD_CRC
    assert chk.check(0x100, _odo(2)[:5], 0.02) is E2EVerdict.BAD_DLC
    # counter 3 follows 0: two values skipped, both explained by the dropped frames
    assert chk.check(0x100, _odo(3), 0.03) is E2EVerdict.OK
    s = chk.stats
    assert (s.crc_errors, s.dlc_errors, s.counter_values_missing, s.lost_frames) == (1, 1, 2, 0)
    # then a real loss: 4 and 5 never arrive
    assert chk.check(0x100, _odo(6), 0.06) is E2EVerdict.OK
    assert (s.counter_values_missing, s.lost_frames) == (4, 2)


def test_explanation_is_per_identifier() -> None:
    chk = _checker()
    drive = [codec.encode_data(DriveCmd(counter=i)) for i in range(4)]
    chk.check(0x100, _odo(0), 0.0)
    chk.check(0x080, drive[0], 0.0)
    bad = bytearray(drive[1])
    bad[0] ^= 0xFF
    assert chk.check(0x080, bytes(bad), 0.02) is E2EVerdict.BAD_CRC
    # an odometry gap is not explained by a DRIVE_CMD CRC error
    chk.check(0x100, _odo(2), 0.02)
    assert chk.stats.lost_frames == 1
    chk.check(0x080, drive[2], 0.04)
    assert chk.stats.lost_frames == 1
    assert chk.stats.counter_values_missing == 2


def test_repeated_counter_is_duplicate() -> None:
    chk = _checker()
    chk.check(0x100, _odo(0), 0.0)
    assert chk.check(0x100, _odo(0), 0.0001) is E2EVerdict.DUPLICATE
    assert chk.check(0x100, _odo(1), 0.01) is E2EVerdict.OK
    assert chk.stats.duplicates == 1
    assert chk.stats.counter_values_missing == 0


def test_counter_jumping_back_is_a_skip() -> None:
    """After a reset the counters restart: a jump back must pass (the BOOT status)."""
    chk = _checker()
    for i in range(5):
        chk.check(0x100, _odo(i), i * 0.01)
    assert chk.check(0x100, _odo(0), 0.045) is E2EVerdict.OK
    assert chk.stats.counter_values_missing == 11
    assert chk.stats.duplicates == 0


@pytest.mark.parametrize("n_lost", [1, 7, 14, 15, 17, 31, 40, 199, 200])
def test_long_silence_resolves_counter_wrap(n_lost: int) -> None:
    chk = _checker()
    chk.check(0x100, _odo(0), 0.0)
    i = n_lost + 1
    assert chk.check(0x100, _odo(i), i * 0.01 + 0.002) is E2EVerdict.OK
    assert chk.stats.lost_frames == n_lost
    assert chk.stats.counter_values_missing == n_lost


def test_multiple_of_16_lost_looks_like_a_pause() -> None:
    """Documented limit: counter +1 after a silence is a paused sender, never loss."""
    chk = _checker()
    chk.check(0x100, _odo(0), 0.0)
    assert chk.check(0x100, _odo(17), 0.17) is E2EVerdict.OK
    assert chk.stats.lost_frames == 0


def test_paused_sender_is_not_loss() -> None:
    chk = _checker()
    chk.check(0x080, codec.encode_data(DriveCmd(counter=0)), 0.0)
    # the host stalled for a second but sent the next counter: nothing lost
    assert chk.check(0x080, codec.encode_data(DriveCmd(counter=1)), 1.0) is E2EVerdict.OK
    assert chk.stats.lost_frames == 0


def test_without_cycle_time_counter_only() -> None:
    chk = E2EChecker({0x100: 52})
    chk.check(0x100, _odo(0), 0.0)
    chk.check(0x100, _odo(20), 0.2)  # 19 lost, but the counter can only show 3
    assert chk.stats.lost_frames == 3


def test_retract_and_resync() -> None:
    chk = _checker()
    chk.check(0x100, _odo(5), 0.0)
    chk.check(0x100, _odo(0), 0.01)  # counter restarted: 10 values "missing"
    assert chk.stats.counter_values_missing == 10
    assert chk.retract_last_gap(0x100, since=0.005, counter=3) is None
    gap = chk.retract_last_gap(0x100, since=0.005, counter=0)
    assert gap is not None and gap.values_missing == 10
    assert chk.stats.counter_values_missing == 0 and chk.stats.lost_frames == 0
    assert chk.retract_last_gap(0x100, since=0.0) is None
    chk.resync()
    assert chk.check(0x100, _odo(9), 0.02) is E2EVerdict.OK
    assert chk.stats.counter_values_missing == 0


def test_unknown_identifier_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="0x201 is not an E2E identifier"):
        _checker().check(0x201, bytes(8), 0.0)


def test_bad_counter_position_rejected() -> None:
    with pytest.raises(ValueError, match="bit 48 or 52"):
        E2EChecker({0x100: 40})


@settings(deadline=None)  # the machine is shared: time is not the property
@given(st.lists(st.sampled_from(["ok", "drop", "crc", "dlc"]), min_size=1, max_size=60))
def test_lost_frames_equal_silent_drops(plan: list[str]) -> None:
    """Over any pattern of silent drops / CRC / DLC errors, lost_frames == silent drops.

    Except a run of exactly 16 k bad frames: the counter then advances by 1 after a long gap,
    which the checker reads as a sender that paused (test_pause_is_not_loss).
    """
    runs = "".join("x" if what != "ok" else " " for what in plan).split()
    assume(not any(len(run) % 16 == 0 for run in runs))
    chk = _checker()
    chk.check(0x100, _odo(0), 0.0)
    silent = 0
    for i, what in enumerate(plan, start=1):
        t = i * 0.01
        if what == "drop":
            silent += 1
        elif what == "crc":
            bad = bytearray(_odo(i))
            bad[3] ^= 0x40
            chk.check(0x100, bytes(bad), t)
        elif what == "dlc":
            chk.check(0x100, _odo(i)[:7], t)
        else:
            chk.check(0x100, _odo(i), t)
    n = len(plan) + 1
    chk.check(0x100, _odo(n), n * 0.01)  # a final good frame closes any open gap
    assert chk.stats.lost_frames == silent
    assert chk.stats.crc_errors == plan.count("crc")
    assert chk.stats.dlc_errors == plan.count("dlc")
    assert chk.stats.counter_values_missing == len(plan) - plan.count("ok")


def test_accept_repeat_retract_and_last_counter() -> None:
    chk = _checker()
    assert chk.last_counter(0x100) is None
    with pytest.raises(ValueError, match="no frame to accept"):
        chk.accept_repeat(0x100, 0.0)
    chk.check(0x100, _odo(16), 0.0)  # counter 0
    assert chk.check(0x100, _odo(0), 0.01) is E2EVerdict.DUPLICATE  # counter 0, other payload
    chk.accept_repeat(0x100, 0.01)
    assert chk.stats.duplicates == 0 and chk.last_counter(0x100) == 0
    assert chk.check(0x100, _odo(1), 0.02) is E2EVerdict.OK  # continues from the accepted one
    assert chk.check(0x100, _odo(4), 0.05) is E2EVerdict.OK  # 2 lost
    gap = chk.last_gap[0x100]
    assert (chk.stats.counter_values_missing, chk.stats.lost_frames) == (2, 2)
    chk.retract(0x100, gap)
    assert (chk.stats.counter_values_missing, chk.stats.lost_frames) == (0, 0)
    assert 0x100 not in chk.last_gap


@pytest.mark.parametrize("n_missing", [16, 32])
def test_pause_is_not_loss(n_missing: int) -> None:
    """Counter +1 after a long gap: a sender that paused (16 k lost frames look the same)."""
    chk = _checker()
    chk.check(0x100, _odo(0), 0.0)
    t = (n_missing + 1) * 0.01
    assert chk.check(0x100, _odo(n_missing + 1), t) is E2EVerdict.OK
    assert (chk.stats.counter_values_missing, chk.stats.lost_frames) == (0, 0)
