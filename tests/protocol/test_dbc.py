"""The DBC against the contract's tables (docs/protocol.md), transcribed here by hand."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cantools
import pytest

from firmware_protocol import codec
from firmware_protocol.frames import FRAME_CLASSES

REPO = Path(__file__).resolve().parents[2]

# (message, id, sender) and per signal: (name, start, length, signed, scale, unit)
Row = tuple[str, int, int, bool, float, str]
CONTRACT: dict[tuple[str, int, str], list[Row]] = {
    ("STM32_STATUS", 0x0A0, "STM32"): [
        ("state", 0, 4, False, 1, ""),
        ("fault_flags", 8, 16, False, 1, ""),
        ("battery_mv", 24, 16, False, 1, "mV"),
        ("imu_temp", 40, 8, True, 1, "degC"),
        ("counter", 48, 4, False, 1, ""),
        ("protocol_version", 52, 4, False, 1, ""),
        ("crc", 56, 8, False, 1, ""),
    ],
    ("ODOMETRY", 0x100, "STM32"): [
        ("gyro_z", 0, 16, True, 1 / 131, "deg/s"),
        ("wheel_speed", 16, 8, False, 1, "cm/s"),
        ("pulses_left", 24, 8, False, 1, ""),
        ("pulses_right", 32, 8, False, 1, ""),
        ("tick_ms", 40, 11, False, 1, "ms"),
        ("reverse", 51, 1, False, 1, ""),
        ("counter", 52, 4, False, 1, ""),
        ("crc", 56, 8, False, 1, ""),
    ],
    ("LIDAR_SCAN_HEADER", 0x200, "STM32"): [
        ("scan_id", 0, 8, False, 1, ""),
        ("n_bins", 8, 16, False, 1, ""),
        ("period", 24, 16, False, 10, "us"),
        ("tick_ms", 40, 11, False, 1, "ms"),
        ("counter", 52, 4, False, 1, ""),
        ("crc", 56, 8, False, 1, ""),
    ],
    ("LIDAR_SEGMENT", 0x201, "STM32"): [
        ("scan_id", 0, 8, False, 1, ""),
        ("segment", 8, 8, False, 1, ""),
        ("range_0", 16, 16, False, 1, "mm"),
        ("range_1", 32, 16, False, 1, "mm"),
        ("range_2", 48, 16, False, 1, "mm"),
    ],
    ("LIDAR_SCAN_TRAILER", 0x202, "STM32"): [
        ("scan_id", 0, 8, False, 1, ""),
        ("segments_sent", 8, 8, False, 1, ""),
        ("checksum", 16, 16, False, 1, ""),
        ("invalid_samples", 32, 16, False, 1, ""),
        ("counter", 48, 4, False, 1, ""),
        ("crc", 56, 8, False, 1, ""),
    ],
    ("DRIVE_CMD", 0x080, "HOST"): [
        ("throttle", 0, 8, True, 1, "%"),
        ("steering", 8, 8, True, 1, "%"),
        ("enable", 16, 1, False, 1, ""),
        ("estop", 17, 1, False, 1, ""),
        ("counter", 48, 4, False, 1, ""),
        ("crc", 56, 8, False, 1, ""),
    ],
    ("AUX_CMD", 0x081, "HOST"): [
        ("headlights", 0, 1, False, 1, ""),
        ("brake_light", 1, 1, False, 1, ""),
        ("indicator_left", 2, 1, False, 1, ""),
        ("indicator_right", 3, 1, False, 1, ""),
        ("hazard", 4, 1, False, 1, ""),
        ("buzzer", 8, 2, False, 1, ""),
        ("counter", 48, 4, False, 1, ""),
        ("crc", 56, 8, False, 1, ""),
    ],
    ("HOST_HEARTBEAT", 0x090, "HOST"): [
        ("host_state", 0, 4, False, 1, ""),
        ("cpu_load", 8, 16, False, 0.1, "%"),
        ("particles", 24, 8, False, 1, ""),
        ("counter", 48, 4, False, 1, ""),
        ("crc", 56, 8, False, 1, ""),
    ],
}

CHOICES = {
    ("STM32_STATUS", "state"): {0: "BOOT", 1: "IDLE", 2: "DRIVING", 3: "FAILSAFE", 4: "FAULT"},
    ("HOST_HEARTBEAT", "host_state"): {0: "STARTING", 1: "RUNNING", 2: "DEGRADED", 3: "STOPPING"},
    ("AUX_CMD", "buzzer"): {0: "off", 1: "on", 2: "beep"},
}


@pytest.fixture(scope="module")
def db() -> cantools.database.Database:
    loaded = cantools.database.load_file(str(REPO / "dbc" / "carslam.dbc"), strict=True)
    assert isinstance(loaded, cantools.database.Database)
    return loaded


def test_package_dbc_is_the_repo_dbc() -> None:
    link = REPO / "firmware_protocol" / "carslam.dbc"
    assert link.is_symlink(), "firmware_protocol/carslam.dbc must be a symlink"
    assert not Path(link.readlink()).is_absolute()
    assert link.resolve() == (REPO / "dbc" / "carslam.dbc").resolve()
    assert codec.DBC_PATH.resolve() == link.resolve()


def test_exactly_the_contract_messages(db: cantools.database.Database) -> None:
    assert sorted(m.frame_id for m in db.messages) == sorted(k[1] for k in CONTRACT)
    assert sorted(n.name for n in db.nodes) == ["HOST", "STM32"]


@pytest.mark.parametrize("key", list(CONTRACT), ids=[k[0] for k in CONTRACT])
def test_signals_match_contract(db: cantools.database.Database, key: tuple[str, int, str]) -> None:
    name, frame_id, sender = key
    msg = db.get_message_by_frame_id(frame_id)
    assert msg.name == name
    assert msg.length == 8
    assert not msg.is_extended_frame
    assert msg.senders == [sender]
    expected = CONTRACT[key]
    assert [s.name for s in msg.signals] == [e[0] for e in expected]
    receiver = "HOST" if sender == "STM32" else "STM32"
    for sig, (sname, start, length, signed, scale, unit) in zip(msg.signals, expected):
        where = f"{name}.{sname}"
        assert sig.start == start, where
        assert sig.length == length, where
        assert sig.byte_order == "little_endian", where
        assert sig.is_signed == signed, where
        assert sig.scale == pytest.approx(scale, rel=1e-12), where
        assert sig.offset == 0, where
        assert (sig.unit or "") == unit, where
        assert sig.receivers == [receiver], where
        assert sig.comment, f"{where} has no comment"
    assert msg.comment


def test_signals_do_not_overlap(db: cantools.database.Database) -> None:
    for msg in db.messages:
        used = 0
        for sig in msg.signals:
            bits = ((1 << sig.length) - 1) << sig.start
            assert used & bits == 0, f"{msg.name}.{sig.name} overlaps"
            used |= bits


def test_value_tables(db: cantools.database.Database) -> None:
    for (mname, sname), table in CHOICES.items():
        sig = db.get_message_by_name(mname).get_signal_by_name(sname)
        assert sig.choices is not None
        assert {int(k): str(v) for k, v in sig.choices.items()} == table
    flags = db.get_message_by_name("STM32_STATUS").get_signal_by_name("fault_flags").choices
    assert flags is not None
    assert {int(k): str(v) for k, v in flags.items() if k} == {
        1: "imu_fault",
        2: "lidar_fault",
        4: "encoder_fault",
        8: "cmd_timeout",
        16: "low_voltage",
        32: "can_error_passive",
        64: "watchdog_reset",
    }


def test_cycle_times(db: cantools.database.Database) -> None:
    cycles = {m.name: m.cycle_time for m in db.messages}
    assert cycles["ODOMETRY"] == 10
    assert cycles["STM32_STATUS"] == 100
    assert cycles["DRIVE_CMD"] == 20
    assert cycles["HOST_HEARTBEAT"] == 100


def test_frame_classes_match_dbc(db: cantools.database.Database) -> None:
    for cls in FRAME_CLASSES:
        msg = db.get_message_by_frame_id(cls.FRAME_ID)
        assert msg.name == cls.NAME
        names = {s.name for s in msg.signals}
        assert ("crc" in names) == cls.E2E
        assert ("counter" in names) == cls.E2E
        assert {f.name for f in dataclasses.fields(cls)} == names - {"crc"}


def test_unit_properties_use_dbc_scales(db: cantools.database.Database) -> None:
    from firmware_protocol.frames import HostHeartbeat, LidarScanHeader, Odometry

    gyro = db.get_message_by_name("ODOMETRY").get_signal_by_name("gyro_z")
    assert Odometry(gyro_z=1000).gyro_z_dps == pytest.approx(1000 * gyro.scale)
    period = db.get_message_by_name("LIDAR_SCAN_HEADER").get_signal_by_name("period")
    assert LidarScanHeader(period=18182).period_s == pytest.approx(18182 * period.scale * 1e-6)
    cpu = db.get_message_by_name("HOST_HEARTBEAT").get_signal_by_name("cpu_load")
    assert HostHeartbeat(cpu_load=123).cpu_load_pct == pytest.approx(123 * cpu.scale)
