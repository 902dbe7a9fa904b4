"""Recorded drives: folder round trip, candump lines, other log formats, bad files, replay."""

from __future__ import annotations

import itertools
import json
import os
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_protocol.recording import (
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_LOG,
    ReadErrors,
    Recording,
    RecordingError,
    RecordingWriter,
    format_candump_line,
    is_host_frame,
    iter_messages,
    parse_candump_line,
    replay,
    write_messages,
)
from firmware_protocol.source import CircleSource
from firmware_protocol.stm32 import Stm32Emulator

_unique = itertools.count()


def key(m: can.Message) -> tuple:
    return (
        round(m.timestamp, 6),
        m.arbitration_id,
        m.is_extended_id,
        m.is_error_frame,
        m.is_remote_frame,
        bytes(m.data),
    )


def pc_key(m: can.Message) -> tuple:
    """What python-can's candump reader keeps: error frames lose their class and data."""
    if m.is_error_frame:
        return (round(m.timestamp, 6), True)
    return key(m)


def sample_messages(t0: float = 1_700_000_000.0) -> list[can.Message]:
    emu = Stm32Emulator(CircleSource(seed=2), t0=t0)
    msgs = emu.advance(0.5)
    msgs.append(
        can.Message(
            timestamp=t0 + 0.5,
            arbitration_id=0x080,
            data=bytes(8),
            is_rx=False,
            is_extended_id=False,
        )
    )
    # a bus error (class 0x80) with its details: protocol violation in the data field
    msgs.append(
        can.Message(
            timestamp=t0 + 0.5,
            is_error_frame=True,
            arbitration_id=CAN_ERR_BUSERROR,
            data=bytes([0, 0, 0x08, 0x0A, 0, 0, 0, 0]),
        )
    )
    msgs.append(
        can.Message(
            timestamp=t0 + 0.6, arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02"
        )
    )
    msgs.append(
        can.Message(
            timestamp=t0 + 0.7,
            arbitration_id=0x123,
            is_remote_frame=True,
            dlc=4,
            is_extended_id=False,
        )
    )
    return msgs


def test_folder_round_trip(tmp_path: Path) -> None:
    msgs = sample_messages()
    world = CircleSource().world()
    with RecordingWriter(tmp_path / "drive", world=world, meta={"wheelbase_m": 0.26}) as rec:
        for m in msgs:
            rec.on_message_received(m)
        for k in range(5):
            rec.write_truth(k * 0.01, 1.0 + k, 2.0, 0.1 * k)
        rec.meta["notes"] = "written after the start"
    r = Recording.open(tmp_path / "drive")
    assert [key(m) for m in r.messages()] == [key(m) for m in msgs]
    assert r.world == json.loads(json.dumps(world))
    assert r.meta == {
        "wheelbase_m": 0.26,
        "notes": "written after the start",
        "can_log": {
            "frames": len(msgs),
            "channel": "can0",
            "timestamps_adjusted": 0,
            "timestamps_adjusted_max_s": 0.0,
        },
    }
    assert r.truth is not None and r.truth.dtype.names == ("t", "x", "y", "yaw")
    assert np.allclose(r.truth["x"], [1, 2, 3, 4, 5]) and r.errors.count == 0


def test_can_log_is_exactly_candump_l(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path) as rec:
        for m in sample_messages():
            rec(m)
    lines = (tmp_path / CAN_LOG).read_text().splitlines()
    assert lines[0].startswith("(1700000000.000000) can0 0A0#")
    assert "(1700000000.500000) can0 080#0000000000000000" in lines
    assert "(1700000000.500000) can0 20000080#0000080A00000000" in lines
    assert "(1700000000.600000) can0 1ABCDEF0#0102" in lines
    assert lines[-1] == "(1700000000.700000) can0 123#R4"
    assert not any(line.endswith((" R", " T")) for line in lines)


def test_python_can_reads_our_log_and_we_read_its_log(tmp_path: Path) -> None:
    msgs = [m for m in sample_messages() if not m.is_remote_frame]
    write_messages(tmp_path / "ours.log", msgs)
    with can.CanutilsLogReader(str(tmp_path / "ours.log")) as reader:
        theirs = list(reader)
    assert [pc_key(m) for m in theirs] == [pc_key(m) for m in msgs]
    # python-can's own writer (which may add " R"/" T")
    with can.CanutilsLogWriter(str(tmp_path / "pc.log"), channel="can0") as writer:
        for m in msgs:
            writer.on_message_received(m)
    ours = list(iter_messages(tmp_path / "pc.log"))
    assert [key(m) for m in ours] == [key(m) for m in msgs]  # it writes 20000080#<data>


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv"])
def test_other_python_can_formats_round_trip(tmp_path: Path, suffix: str) -> None:
    msgs = [m for m in sample_messages() if not (m.is_error_frame or m.is_remote_frame)]
    path = tmp_path / f"drive{suffix}"
    assert write_messages(path, msgs) == len(msgs)
    got = list(iter_messages(path))
    assert len(got) == len(msgs)
    for a, b in zip(got, msgs, strict=True):
        assert (a.arbitration_id, bytes(a.data), a.is_extended_id) == (
            b.arbitration_id,
            bytes(b.data),
            b.is_extended_id,
        )
    # relative timing survives (.asc stores times relative to its start)
    dt_got = np.diff([m.timestamp for m in got])
    assert np.allclose(dt_got, np.diff([m.timestamp for m in msgs]), atol=1e-5)


def test_recording_folder_with_only_an_asc_log(tmp_path: Path) -> None:
    msgs = [m for m in sample_messages() if not (m.is_error_frame or m.is_remote_frame)]
    write_messages(tmp_path / "bus.asc", msgs)
    r = Recording.open(tmp_path)
    assert r.log_path.name == "bus.asc" and len(list(r)) == len(msgs)


BAD_LINES = [
    ("(1700000000.1) can0 100#0102", None),
    ("garbage", r"expected '\(TIMESTAMP\) CHANNEL ID#DATA'"),
    ("(abc) can0 100#01", "is not a number"),
    ("1700000000.1 can0 100#01", "not in parentheses"),
    ("(1.0) can0 100-01", "has no '#'"),
    ("(1.0) can0 1000#01", "3 or 8 hex digits"),
    ("(1.0) can0 ZZZ#01", "not hexadecimal"),
    ("(1.0) can0 800#01", "does not fit 11 bits"),
    ("(1.0) can0 100#012", "odd number"),
    ("(1.0) can0 100#0G", "not hexadecimal"),
    ("(1.0) can0 100#010203040506070809", "too long"),
    ("(nan) can0 100#01", "not finite"),
]


@pytest.mark.parametrize(("line", "reason"), BAD_LINES)
def test_candump_line_parser(line: str, reason: str | None) -> None:
    if reason is None:
        m = parse_candump_line(line)
        assert m is not None and m.arbitration_id == 0x100 and bytes(m.data) == b"\x01\x02"
    else:
        with pytest.raises(ValueError, match=reason):
            parse_candump_line(line)


def test_malformed_log_names_file_and_line(tmp_path: Path) -> None:
    log = tmp_path / CAN_LOG
    log.write_text(
        "(1.000000) can0 100#0102030405060708\n"
        "\n"
        "(1.010000) can0 100#01020304050607\n"
        "(1.020000) can0 10#\x00\xff\n"
        "(1.030000) can0 100#0102030405060708 X Y\n"
        "(1.040000) can0 0A0#0000000000000000\n",
        encoding="latin-1",
    )
    with pytest.raises(RecordingError, match=r"can\.log:4: identifier '10' must have 3 or 8"):
        list(Recording.open(tmp_path, strict=True).messages())
    r = Recording.open(tmp_path)
    got = list(r.messages())
    assert [m.timestamp for m in got] == [1.0, 1.01, 1.04]
    assert r.errors.count == 2
    assert r.errors.first[0].endswith(f"{log}:4: identifier '10' must have 3 or 8 hex digits")
    assert f"{log}:5:" in r.errors.first[1]


def test_broken_blf_and_asc_are_recording_errors(tmp_path: Path) -> None:
    blf = tmp_path / "drive.blf"
    blf.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(RecordingError, match=r"drive\.blf: cannot read as a CAN log"):
        list(iter_messages(blf))
    asc = tmp_path / "drive.asc"
    asc.write_text(
        "date Sat Dec 12 03:33:05.000 pm 2026\nbase hex  timestamps absolute\n"
        "   0.000 1  100             Rx   d 8 01 02 03 04 05 06 07 08\n"
        "   0.010 1  1zz             Rx   d 8 01 02 03 04 05 06 07 08\n"
    )
    with pytest.raises(RecordingError, match=r"drive\.asc: bad record after message \d+"):
        list(iter_messages(asc))
    errors = ReadErrors()
    assert len(list(iter_messages(asc, strict=False, errors=errors))) <= 1
    assert errors.count == 1


def test_asc_lines_python_can_does_not_recognise_are_skipped_uncounted(tmp_path: Path) -> None:
    """A known limit (docs/fake-stm32.md): python-can's ASCReader drops lines that do not look
    like a message without telling anyone, so iter_messages cannot count them."""
    asc = tmp_path / "drive.asc"
    asc.write_text(
        "date Sat Dec 12 03:33:05.000 pm 2026\nbase hex  timestamps absolute\n"
        "internal events logged\nBegin Triggerblock Sat Dec 12 03:33:05.000 pm 2026\n"
        "   0.000 1  100             Rx   d 8 01 02 03 04 05 06 07 08\n"
        "this line is garbage\n"
        "   0.005 1  102             Rx   d 8 01 02\n"  # truncated: DLC 8, two bytes
        "   0.010 1  101             Rx   d 8 01 02 03 04 05 06 07 08\n"
        "End TriggerBlock\n"
    )
    errors = ReadErrors()
    got = list(iter_messages(asc, strict=False, errors=errors))
    assert [m.arbitration_id for m in got] == [0x100, 0x102, 0x101]  # the garbage line: gone
    assert errors.count == 0  # invisible to us: nothing to count
    truncated = got[1]
    assert len(truncated.data) == 2  # passed on as it is, not refused


@pytest.mark.parametrize(
    ("name", "content", "reason"),
    [
        ("world.json", "{not json", r"world\.json:1: not valid JSON"),
        ("world.json", "[1, 2]", "expected a JSON object"),
        ("world.json", '{"walls": [[0, 0, 1]]}', r"walls\[0\] must be \[x1, y1, x2, y2\]"),
        ("world.json", '{"walls": [], "start_pose": [0, "a", 0]}', "'start_pose' must be"),
        ("meta.json", '{"a": }', r"meta\.json:1: not valid JSON"),
        ("truth.csv", "t,x,y\n", r"truth\.csv:1: header must be t,x,y,yaw"),
        ("truth.csv", "t,x,y,yaw\n0,1,2,3\n0.01,1,2\n", r"truth\.csv:3: expected 4 values"),
        ("truth.csv", "t,x,y,yaw\n0,1,2,3\n0.01,1,two,3\n", r"truth\.csv:3: not a number"),
        ("truth.csv", "t,x,y,yaw\n1,1,2,3\n0.5,1,2,3\n", r"truth\.csv:3: time 0.5 goes back"),
    ],
)
def test_malformed_side_files_name_file_and_line(
    tmp_path: Path, name: str, content: str, reason: str
) -> None:
    (tmp_path / CAN_LOG).write_text("")
    (tmp_path / name).write_text(content)
    with pytest.raises(RecordingError, match=reason):
        Recording.open(tmp_path)


def test_missing_recording_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such recording folder"):
        Recording.open(tmp_path / "nope")
    with pytest.raises(RecordingError, match=r"a recording needs can\.log"):
        Recording.open(tmp_path)


def test_writer_keeps_time_order_counts_and_reports_it(tmp_path: Path, caplog) -> None:
    rec = RecordingWriter(tmp_path, meta={"seed": 1})
    rec(can.Message(timestamp=2.0, arbitration_id=0x100, data=b"\x01"))
    rec(can.Message(timestamp=1.5, arbitration_id=0x101, data=b"\x02"))
    rec(can.Message(timestamp=2.5, arbitration_id=0x100, data=b"\x03"))
    rec(can.Message(timestamp=2.25, arbitration_id=0x102, data=b"\x04"))
    rec.stop()
    assert [m.timestamp for m in Recording.open(tmp_path)] == [2.0, 2.0, 2.5, 2.5]
    assert rec.timestamps_adjusted == 2 and rec.timestamps_adjusted_max_s == 0.5
    meta = Recording.open(tmp_path).meta
    assert meta["seed"] == 1
    assert meta["can_log"] == {
        "frames": 4,
        "channel": "can0",
        "timestamps_adjusted": 2,
        "timestamps_adjusted_max_s": 0.5,
    }
    assert "message 2 (id 0x101) is 0.500000 s older" in caplog.text
    assert caplog.text.count("older than the one before") == 1  # warned once, counted always


def test_writer_refuses_after_close(tmp_path: Path) -> None:
    rec = RecordingWriter(tmp_path)
    rec.stop()
    with pytest.raises(ValueError, match="closed"):
        rec(can.Message(timestamp=3.0, arbitration_id=0x100))


@pytest.mark.parametrize(
    ("err_class", "data", "line"),
    [
        (CAN_ERR_BUSOFF, bytes(8), "20000040#0000000000000000"),
        # controller problem (0x04), data[1] = 0x10 rx error-passive; with error counters
        (0x04, bytes([0, 0x10, 0, 0, 0, 0, 0x80, 0x7F]), "20000004#001000000000807F"),
        (CAN_ERR_BUSERROR | CAN_ERR_BUSOFF, bytes([0, 0, 0x02]), "200000C0#000002"),
    ],
)
def test_error_frames_keep_class_and_data(
    tmp_path: Path, err_class: int, data: bytes, line: str
) -> None:
    msg = can.Message(
        timestamp=10.25, is_error_frame=True, arbitration_id=err_class, data=data, channel="vcan0"
    )
    assert format_candump_line(msg) == f"(0000000010.250000) vcan0 {line}"
    with RecordingWriter(tmp_path) as rec:
        rec(msg)
    (back,) = Recording.open(tmp_path, strict=True).messages()
    assert back.is_error_frame and back.arbitration_id == err_class
    assert bytes(back.data) == data and back.dlc == len(data)
    assert back.timestamp == 10.25 and back.channel == "can0"
    assert not is_host_frame(back)


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("(1.0) can0 20000040#000", "error frame data '000' has an odd number"),
        ("(1.0) can0 20000040#00ZZ", "error frame data '00ZZ' is not hexadecimal"),
        ("(1.0) can0 20000040#000000000000000000", "9 data bytes, at most 8"),
    ],
)
def test_bad_error_frame_lines(line: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        parse_candump_line(line)


def test_writer_names_its_own_channel_on_every_line(tmp_path: Path) -> None:
    msgs = [
        can.Message(timestamp=1.0, arbitration_id=0x100, data=b"\x01", channel="vcan3"),
        can.Message(timestamp=1.1, arbitration_id=0x080, data=bytes(8)),  # sent: no channel
        can.Message(timestamp=1.2, arbitration_id=0x100, data=b"\x02", channel=2),
    ]
    with RecordingWriter(tmp_path, channel="can1") as rec:
        for m in msgs:
            rec(m)
    lines = (tmp_path / CAN_LOG).read_text().splitlines()
    assert [line.split()[1] for line in lines] == ["can1"] * 3
    assert {m.channel for m in Recording.open(tmp_path)} == {"can1"}
    # converting a log on its own keeps each message's bus
    write_messages(tmp_path / "conv.log", msgs)
    names = [line.split()[1] for line in (tmp_path / "conv.log").read_text().splitlines()]
    assert names == ["vcan3", "can0", "can2"]


def test_is_host_frame() -> None:
    def std(cid: int) -> can.Message:
        return can.Message(arbitration_id=cid, is_extended_id=False)

    assert is_host_frame(std(0x080)) and is_host_frame(std(0x090))
    assert not is_host_frame(std(0x0A0)) and not is_host_frame(std(0x100))
    assert not is_host_frame(can.Message(arbitration_id=0x080, is_extended_id=True))


# -- replay -----------------------------------------------------------------------------------


def _bus_pair() -> tuple[can.BusABC, can.BusABC]:
    channel = f"t-rec-{os.getpid()}-{next(_unique)}"
    return (
        can.Bus(interface="virtual", channel=channel, ignore_config=True),
        can.Bus(interface="virtual", channel=channel, ignore_config=True),
    )


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_replay_keeps_scaled_timing(tmp_path: Path, speed: float) -> None:
    msgs = [
        can.Message(timestamp=100.0 + 0.1 * k, arbitration_id=0x100, data=bytes([k]))
        for k in range(8)
    ]
    tx, rx = _bus_pair()
    send_times: list[float] = []
    real_send = tx.send

    def timed_send(msg: can.Message, timeout: float | None = None) -> None:
        send_times.append(time.monotonic())
        real_send(msg, timeout)

    tx.send = timed_send  # type: ignore[method-assign]
    t0 = time.monotonic()
    try:
        sent = replay(msgs, tx, speed=speed)
        got = []
        while (m := rx.recv(timeout=0.1)) is not None:
            got.append(m)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert sent == 8 and [m.data[0] for m in got] == list(range(8))
    # scheduled against the monotonic clock from the first frame: no drift, only jitter
    offsets = np.array(send_times) - send_times[0]
    expected = 0.1 * np.arange(8) / speed
    late = offsets - expected
    assert np.all(late >= -0.002), offsets  # never early
    # never drifting: a late frame (a loaded machine oversleeps) does not delay the next ones
    assert np.median(late) < 0.015 and late.max() < 0.15, offsets
    assert send_times[0] - t0 < 0.05


def test_replay_fast_filter_and_stop(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path) as rec:
        for m in sample_messages():
            rec(m)
    tx, rx = _bus_pair()
    try:
        t0 = time.monotonic()
        sent = replay(Recording.open(tmp_path), tx, speed=None, only=lambda m: not is_host_frame(m))
        assert time.monotonic() - t0 < 2.0
        got = []
        while (m := rx.recv(timeout=0.1)) is not None:
            got.append(m)
        stop = threading.Event()
        stop.set()
        assert replay(Recording.open(tmp_path), tx, speed=1.0, stop=stop) == 0
    finally:
        tx.shutdown()
        rx.shutdown()
    expected = [m for m in sample_messages() if not m.is_error_frame and not is_host_frame(m)]
    assert sent == len(got) == len(expected)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in expected
    ]


def test_replay_rejects_bad_speed() -> None:
    tx, rx = _bus_pair()
    try:
        with pytest.raises(ValueError, match="speed must be a positive number"):
            replay([], tx, speed=0.0)
    finally:
        tx.shutdown()
        rx.shutdown()


def test_format_rejects_negative_timestamp() -> None:
    with pytest.raises(ValueError, match="cannot write timestamp"):
        format_candump_line(can.Message(timestamp=-1.0, arbitration_id=1))
