"""The generated codec: round trips, agreement with cantools, range checks, bad input."""

from __future__ import annotations

import dataclasses

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import codec
from firmware_protocol.e2e import e2e_crc
from firmware_protocol.errors import (
    E2EError,
    EncodeRangeError,
    MalformedFrameError,
    ProtocolError,
    UnknownFrameError,
)
from firmware_protocol.frames import (
    FRAME_CLASSES,
    AuxCmd,
    Buzzer,
    DriveCmd,
    FaultFlag,
    Frame,
    HostHeartbeat,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)


def _frames_strategy(cls: type[Frame], strict: bool = True) -> st.SearchStrategy[Frame]:
    lay = codec.LAYOUTS[cls.FRAME_ID]
    kwargs = {
        s.name: st.integers(s.raw_min, s.raw_max) if strict else st.integers(s.bits_min, s.bits_max)
        for s in lay.signals
    }
    for name, enum_cls in cls.ENUMS.items():
        if not issubclass(enum_cls, FaultFlag):
            kwargs[name] = st.sampled_from([int(m) for m in enum_cls])
    return st.builds(cls, **kwargs)


ANY_FRAME = st.one_of(*[_frames_strategy(c) for c in FRAME_CLASSES])


@settings(deadline=None)  # the machine is shared: time is not the property
@given(ANY_FRAME, st.floats(0, 1e9))
def test_round_trip(frame: Frame, t: float) -> None:
    msg = codec.encode(frame, timestamp=t)
    assert msg.arbitration_id == frame.FRAME_ID
    assert not msg.is_extended_id
    assert msg.dlc == 8 and len(msg.data) == 8
    assert msg.timestamp == t
    back = codec.decode(msg, check_crc=True)
    assert type(back) is type(frame)
    assert back == frame
    if frame.E2E:
        assert msg.data[7] == e2e_crc(frame.FRAME_ID, msg.data)


@settings(deadline=None)  # the machine is shared: time is not the property
@given(ANY_FRAME)
def test_encode_agrees_with_cantools(frame: Frame) -> None:
    db = codec.database()
    data = codec.encode_data(frame)
    signals = dataclasses.asdict(frame)
    if frame.E2E:
        signals["crc"] = data[7]
    expected = db.get_message_by_frame_id(frame.FRAME_ID).encode(
        signals, scaling=False, strict=False
    )
    assert data == expected


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([c.FRAME_ID for c in FRAME_CLASSES]), st.binary(min_size=8, max_size=8))
def test_decode_agrees_with_cantools_on_random_bytes(frame_id: int, data: bytes) -> None:
    db = codec.database()
    raw = db.decode_message(frame_id, data, decode_choices=False, scaling=False)
    try:
        frame = codec.decode_data(frame_id, data)
    except MalformedFrameError as exc:
        # only enum values outside their tables may be refused
        cls = codec.LAYOUTS[frame_id].cls
        assert any(raw[n] not in {int(m) for m in e} for n, e in cls.ENUMS.items()), exc
        return
    got = dataclasses.asdict(frame)
    raw.pop("crc", None)
    assert got == raw


def test_decode_returns_enum_members() -> None:
    msg = codec.encode(Stm32Status(state=2, fault_flags=0b1001, battery_mv=7400, imu_temp=-3))
    frame = codec.decode(msg)
    assert isinstance(frame, Stm32Status)
    assert frame.state is Stm32State.DRIVING
    assert frame.faults == FaultFlag.IMU_FAULT | FaultFlag.CMD_TIMEOUT
    assert frame.imu_temp == -3 and frame.battery_v == pytest.approx(7.4)
    hb = codec.decode(codec.encode(HostHeartbeat(host_state=1, cpu_load=455, particles=30)))
    assert isinstance(hb, HostHeartbeat) and hb.cpu_load_pct == pytest.approx(45.5)
    aux = codec.decode(codec.encode(AuxCmd(buzzer=Buzzer.BEEP, hazard=1)))
    assert isinstance(aux, AuxCmd) and aux.buzzer is Buzzer.BEEP


def test_known_bytes() -> None:
    """Bit positions by hand: gyro_z -131 (= -1 deg/s), tick 2047, reverse, counter 9."""
    frame = Odometry(
        gyro_z=-131,
        wheel_speed=42,
        pulses_left=1,
        pulses_right=255,
        tick_ms=2047,
        reverse=1,
        counter=9,
    )
    data = codec.encode_data(frame)
    assert data[:7] == bytes([0x7D, 0xFF, 42, 1, 255, 0xFF, 0x9F])
    assert frame.gyro_z_dps == pytest.approx(-1.0)
    seg = codec.encode_data(
        LidarSegment(scan_id=7, segment=119, range_0=1, range_1=0x1234, range_2=65535)
    )
    assert seg == bytes([7, 119, 1, 0, 0x34, 0x12, 0xFF, 0xFF])


@pytest.mark.parametrize(
    ("frame", "field"),
    [
        (DriveCmd(throttle=101), "throttle"),
        (DriveCmd(steering=-101), "steering"),
        (Odometry(tick_ms=2048), "tick_ms"),
        (Odometry(gyro_z=40000), "gyro_z"),
        (Odometry(counter=16), "counter"),
        (Odometry(pulses_left=-1), "pulses_left"),
        (AuxCmd(buzzer=3), "buzzer"),
        (HostHeartbeat(host_state=4), "host_state"),
        (Stm32Status(state=5), "state"),
    ],
)
def test_encode_range_checked(frame: Frame, field: str) -> None:
    with pytest.raises(EncodeRangeError, match=rf"{frame.NAME}\.{field} = "):
        codec.encode(frame)


def test_loose_encode_allows_out_of_contract_but_not_out_of_bits() -> None:
    msg = codec.encode(DriveCmd(throttle=120, enable=1), strict=False)
    assert codec.decode(msg) == DriveCmd(throttle=120, enable=1)
    with pytest.raises(EncodeRangeError):
        codec.encode(DriveCmd(throttle=128), strict=False)


def test_encode_rejects_non_integers() -> None:
    with pytest.raises(EncodeRangeError, match="integer"):
        codec.encode(DriveCmd(throttle=1.5))  # type: ignore[arg-type]
    with pytest.raises(EncodeRangeError, match="not a protocol frame"):
        codec.encode("hello")  # type: ignore[arg-type]


def test_encode_accepts_numpy_integers() -> None:
    np = pytest.importorskip("numpy")
    seg = LidarSegment(scan_id=np.uint8(3), segment=np.int64(2), range_0=np.uint16(500))
    assert codec.decode(codec.encode(seg)) == LidarSegment(scan_id=3, segment=2, range_0=500)


def test_decode_errors() -> None:
    with pytest.raises(UnknownFrameError, match="0x123"):
        codec.decode(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
    with pytest.raises(UnknownFrameError, match="extended"):
        codec.decode(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True))
    with pytest.raises(MalformedFrameError, match="DLC 5"):
        codec.decode(can.Message(arbitration_id=0x100, data=bytes(5), is_extended_id=False))
    with pytest.raises(MalformedFrameError, match="error frame"):
        codec.decode(can.Message(is_error_frame=True, arbitration_id=0x20000080, data=bytes(8)))
    with pytest.raises(MalformedFrameError, match="remote"):
        codec.decode(
            can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False)
        )
    bad_state = bytearray(codec.encode_data(Stm32Status()))
    bad_state[0] = 9
    with pytest.raises(MalformedFrameError, match="STM32_STATUS"):
        codec.decode_data(0x0A0, bytes(bad_state))
    bad_crc = bytearray(codec.encode_data(Odometry(counter=1)))
    bad_crc[7] ^= 0xFF
    assert codec.decode_data(0x100, bytes(bad_crc)) == Odometry(counter=1)
    with pytest.raises(E2EError, match="CRC"):
        codec.decode_data(0x100, bytes(bad_crc), check_crc=True)


@settings(deadline=None)  # the machine is shared: time is not the property
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_random_frames_decode_or_raise_protocol_error(frame_id: int, data: bytes) -> None:
    msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
    try:
        frame = codec.decode(msg, check_crc=True)
    except ProtocolError:
        return
    assert frame_id == frame.FRAME_ID and len(data) == 8


def test_layout_lookup() -> None:
    assert codec.layout(0x100).name == "ODOMETRY"
    assert codec.layout(0x100).counter_shift == 52
    assert codec.layout(0x201).counter_shift is None
    with pytest.raises(UnknownFrameError):
        codec.layout(0x7FF)


def test_no_module_of_the_package_imports_carslam_even_lazily() -> None:
    """Every module of firmware_protocol, every import statement in it (also the ones inside
    functions, which an import-time check cannot see): none names carslam.  The run-time
    check in a fresh interpreter is tests/recording/test_layering.py."""
    import ast
    from pathlib import Path

    import firmware_protocol

    root = Path(firmware_protocol.__file__).parent
    files = sorted(root.rglob("*.py"))
    assert {"codec.py", "receiver.py", "bus.py", "stm32.py", "faults.py"} <= {f.name for f in files}
    bad = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text("utf-8"), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            bad += [f"{path.name}:{node.lineno} {n}" for n in names if n.split(".")[0] == "carslam"]
    assert bad == []
