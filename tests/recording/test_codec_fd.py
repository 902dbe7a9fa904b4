"""CAN FD frames are not frames of the contract (classic CAN 2.0A, docs/protocol.md).

A frame with a contract identifier and 8 bytes that arrives as CAN FD (e.g. read from a log of
an FD bus, or from a mis-configured adapter) must not decode as if it were the classic frame.
"""

from __future__ import annotations

from dataclasses import replace

import can
import pytest

from firmware_protocol.codec import decode, encode
from firmware_protocol.errors import ProtocolError, UnknownFrameError
from firmware_protocol.frames import Odometry
from firmware_protocol.receiver import FrameReceiver
from firmware_protocol.recording import format_candump_line, parse_candump_line


def _as_fd(msg: can.Message, *, brs: bool = False) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=False,
        is_fd=True,
        bitrate_switch=brs,
        data=bytes(msg.data),
    )


def test_classic_frame_decodes_fd_twin_is_refused() -> None:
    frame = Odometry(gyro_z=-120, wheel_speed=120, pulses_left=7, tick_ms=42, counter=3)
    classic = encode(frame, timestamp=1.0)
    assert decode(classic, check_crc=True) == frame
    for brs in (False, True):
        with pytest.raises(UnknownFrameError, match="CAN FD frame 0x100") as info:
            decode(_as_fd(classic, brs=brs))
        assert isinstance(info.value, ProtocolError)


def test_fd_frame_from_a_candump_log_is_refused() -> None:
    frame = replace(Odometry(), tick_ms=5, counter=1)
    line = format_candump_line(_as_fd(encode(frame, timestamp=2.0), brs=True))
    assert " 100##1" in line  # candump's FD notation: ID##<flags><data>
    msg = parse_candump_line(line)
    assert msg is not None and msg.is_fd and bytes(msg.data) == bytes(encode(frame).data)
    with pytest.raises(UnknownFrameError, match="CAN FD"):
        decode(msg)


def test_receiver_counts_fd_frames_as_unknown_like_decode_refuses_them() -> None:
    rx = FrameReceiver()
    rx.feed(_as_fd(encode(Odometry(counter=0), timestamp=1.0)))
    assert rx.stats.unknown_ids == 1
