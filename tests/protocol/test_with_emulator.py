"""The receiver against the fake STM32 and its fault injector: counts equal injections."""

from __future__ import annotations

import can
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.frames import DriveCmd
from firmware_protocol.receiver import FrameReceiver, Stm32ResetEvent
from firmware_protocol.scan import ReassembledScan

stm32 = pytest.importorskip("firmware_protocol.stm32")
faults = pytest.importorskip("firmware_protocol.faults")
source = pytest.importorskip("firmware_protocol.source")


def _run(seconds: float, spec: str | None, seed: int = 3) -> tuple[list[can.Message], object]:
    injector = faults.FaultInjector(spec, seed=seed) if spec else None
    emu = stm32.Stm32Emulator(source.CircleSource(), faults=injector)
    msgs: list[can.Message] = []
    for k in range(int(seconds * 50)):
        t = k * 0.02
        cmd = codec.encode(DriveCmd(throttle=20, enable=1 if k > 5 else 0, counter=k & 0xF), t)
        emu.handle(cmd, t)
        msgs.extend(emu.advance(t + 0.02))
    msgs.extend(emu.flush())
    return msgs, injector


def test_clean_emulator_stream() -> None:
    msgs, _ = _run(3.0, None)
    rx = FrameReceiver()
    events = rx.feed_many(msgs)
    scans = [e for e in events if isinstance(e, ReassembledScan)]
    # the drive ends inside a revolution: the last one may be cut short
    assert len(scans) >= 15 and all(s.complete for s in scans[:-1])
    stats = rx.stats.as_dict()
    for key in (
        "crc_errors",
        "dlc_errors",
        "duplicates",
        "counter_values_missing",
        "unknown_ids",
        "lost_frames",
        "stm32_resets",
        "checksum_mismatches",
        "orphan_segments",
    ):
        assert stats[key] == 0, key


def test_counts_equal_injected() -> None:
    spec = (
        "drop=0.02,crc=0.01,dup=0.01,reorder=0.02,dlc=0.01,unknown=0.01,reset@5.0,silence=1.0@9.0"
    )
    msgs, injector = _run(12.0, spec)
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many(msgs)
    got = rx.stats.as_dict()
    expected = injector.report()["expected"]  # type: ignore[attr-defined]
    compared = {k: (got[k], v) for k, v in expected.items() if k in got}
    assert {"crc_errors", "lost_frames", "counter_values_missing", "stm32_resets"} <= set(compared)
    assert all(a == b for a, b in compared.values()), compared
    assert sum(isinstance(e, Stm32ResetEvent) for e in events) == 1


def test_watchdog_reset_event() -> None:
    msgs, _ = _run(2.5, "wdreset@1.0")
    rx = FrameReceiver(reset_events=True)
    events = rx.feed_many(msgs)
    resets = [e for e in events if isinstance(e, Stm32ResetEvent)]
    assert len(resets) == 1 and resets[0].watchdog
    assert resets[0].timestamp == pytest.approx(1.0, abs=0.11)
    s = rx.stats
    assert (s.stm32_resets, s.lost_frames, s.counter_values_missing, s.duplicates) == (1, 0, 0, 0)


def _drive(spec: str, seconds: float, seed: int) -> tuple[list[can.Message], dict]:
    """Like the daemon: the host holds enable = 0 until the STM32 is IDLE after a (re)boot."""
    injector = faults.FaultInjector(spec, seed=seed)
    emu = stm32.Stm32Emulator(source.CircleSource(seed=seed), faults=injector)
    msgs: list[can.Message] = []
    for k in range(1, round(seconds / 0.02) + 1):
        t = k * 0.02
        msgs.extend(emu.advance(t))
        ready = emu.state in (1, 2)  # IDLE, DRIVING
        cmd = DriveCmd(throttle=15, steering=30, enable=int(t > 0.2 and ready), counter=k & 0xF)
        emu.handle(codec.encode(cmd, t), t)
    msgs.extend(emu.flush())
    return msgs, injector.report()


GAP_KEYS = ("duplicates", "counter_values_missing", "lost_frames")


@pytest.mark.parametrize(
    ("spec", "indistinct", "resets_seen"),
    [
        ("reset@1.65", 0, 1),  # the STATUS at 1.6 s had counter 0 too: payloads differ
        ("reset@0.05", 0, 1),  # only BOOT seen before; the battery reading differs
        ("drop@0.0/status,reset@0.05", 1, 0),  # the BOOT status is the first STATUS seen
        ("reset@0.7,wdreset@1.3", 0, 2),
    ],
)
def test_resets_are_counted_unless_indistinct(spec: str, indistinct: int, resets_seen: int) -> None:
    msgs, rep = _drive(spec, 2.0, seed=2)
    assert rep["indistinct_resets"] == indistinct and rep["boot_status_lost"] == 0
    rx = FrameReceiver()
    rx.feed_many(msgs)
    got = rx.stats.as_dict()
    assert got["stm32_resets"] == resets_seen
    if indistinct == 0:
        assert got["stm32_resets"] == rep["expected"]["stm32_resets"]
        for key in GAP_KEYS:
            assert got[key] == rep["expected"][key], key


# no shrinking: each example simulates 2 s of bus traffic
@settings(max_examples=15, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(
    drop=st.floats(0, 0.15),
    crc=st.floats(0, 0.08),
    dlc=st.floats(0, 0.08),
    dup=st.floats(0, 0.08),
    reorder=st.floats(0, 0.1),
    unknown=st.floats(0, 0.03),
    resets=st.lists(st.tuples(st.floats(0.02, 1.9), st.booleans()), min_size=1, max_size=3),
    seed=st.integers(0, 2**16),
)
def test_any_faults_with_resets_are_counted_exactly(
    drop: float,
    crc: float,
    dlc: float,
    dup: float,
    reorder: float,
    unknown: float,
    resets: list[tuple[float, bool]],
    seed: int,
) -> None:
    spec = f"drop={drop},crc={crc},dlc={dlc},dup={dup},reorder={reorder},unknown={unknown}"
    spec += "".join(f",{'wdreset' if wd else 'reset'}@{t_s}" for t_s, wd in resets)
    msgs, rep = _drive(spec, 2.0, seed=seed)
    rx = FrameReceiver()
    rx.feed_many(msgs)
    got, exp = rx.stats.as_dict(), rep["expected"]
    for key in ("crc_errors", "dlc_errors", "dlc_errors_segment", "unknown_ids"):
        assert got[key] == exp[key], key
    if rep["indistinct_resets"] or rep["boot_status_lost"]:
        assert got["stm32_resets"] <= exp["stm32_resets"]
        return
    assert got["stm32_resets"] == exp["stm32_resets"]
    if rep["ambiguous_gaps"] == 0:
        for key in GAP_KEYS:
            assert got[key] == exp[key], (key, spec, seed)
