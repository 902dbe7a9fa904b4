"""Typed frames of the carslam CAN protocol, version 1 (docs/protocol.md, dbc/carslam.dbc).

One frozen dataclass per message.  Field names are the DBC signal names and values are the
*raw integers* as they travel on the wire (``gyro_z`` in LSB, ``period`` in 10 us, ranges in
mm), so a decode/encode round trip loses nothing.  Properties give physical units
(``Odometry.gyro_z_dps``, ``LidarScanHeader.period_s`` ...).

``counter`` (the 4-bit E2E alive counter) is a field of every E2E frame and defaults to 0; the
CRC is not a field: :func:`firmware_protocol.codec.encode` computes it and the receiver checks
it.  Every class carries ``FRAME_ID`` (11-bit identifier), ``NAME`` (DBC message name) and
``E2E`` (True when the frame has counter + CRC).

Enumerations: :class:`Stm32State`, :class:`HostState`, :class:`Buzzer` (``IntEnum``) and
:class:`FaultFlag` (``IntFlag``).  :func:`~firmware_protocol.codec.decode` returns enum
members in the enum fields (``state``, ``fault_flags``, ``host_state``, ``buzzer``); since they
are ``int`` subclasses, frames built by hand with plain integers compare equal.

Example::

    >>> from firmware_protocol import DriveCmd, encode, decode
    >>> msg = encode(DriveCmd(throttle=20, steering=-10, enable=1, counter=3))
    >>> decode(msg)
    DriveCmd(throttle=20, steering=-10, enable=1, estop=0, counter=3)
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import ClassVar

__all__ = [
    "FRAME_CLASSES",
    "FRAME_CLASS_BY_ID",
    "PROTOCOL_VERSION",
    "AuxCmd",
    "Buzzer",
    "DriveCmd",
    "FaultFlag",
    "Frame",
    "FrameBase",
    "HostHeartbeat",
    "HostState",
    "LidarScanHeader",
    "LidarScanTrailer",
    "LidarSegment",
    "Odometry",
    "Stm32State",
    "Stm32Status",
]

PROTOCOL_VERSION = 1

#: MPU-9250 at +-250 deg/s full scale: 131 LSB per deg/s.
GYRO_LSB_PER_DPS = 131.0
#: ``tick_ms`` is an 11-bit millisecond counter.
TICK_WRAP_MS = 2048
#: Bins carried by one LIDAR_SEGMENT.
BINS_PER_SEGMENT = 3


class Stm32State(enum.IntEnum):
    """STM32_STATUS.state."""

    BOOT = 0
    IDLE = 1
    DRIVING = 2
    FAILSAFE = 3
    FAULT = 4


class HostState(enum.IntEnum):
    """HOST_HEARTBEAT.host_state."""

    STARTING = 0
    RUNNING = 1
    DEGRADED = 2
    STOPPING = 3


class Buzzer(enum.IntEnum):
    """AUX_CMD.buzzer."""

    OFF = 0
    ON = 1
    BEEP = 2


class FaultFlag(enum.IntFlag):
    """STM32_STATUS.fault_flags bits."""

    NONE = 0
    IMU_FAULT = 1 << 0
    LIDAR_FAULT = 1 << 1
    ENCODER_FAULT = 1 << 2
    CMD_TIMEOUT = 1 << 3
    LOW_VOLTAGE = 1 << 4
    CAN_ERROR_PASSIVE = 1 << 5
    WATCHDOG_RESET = 1 << 6


class FrameBase:
    """Class attributes shared by every frame class."""

    FRAME_ID: ClassVar[int]
    NAME: ClassVar[str]
    E2E: ClassVar[bool] = True
    #: Enum type of the fields that carry one (decode converts the raw value).
    ENUMS: ClassVar[dict[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {}

    __slots__ = ()


@dataclass(frozen=True, slots=True)
class Stm32Status(FrameBase):
    """0x0A0 STM32_STATUS, 10 Hz: board state, faults, battery, IMU temperature."""

    FRAME_ID: ClassVar[int] = 0x0A0
    NAME: ClassVar[str] = "STM32_STATUS"
    ENUMS: ClassVar[dict[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {
        "state": Stm32State,
        "fault_flags": FaultFlag,
    }

    state: int = Stm32State.BOOT
    fault_flags: int = 0
    battery_mv: int = 0
    imu_temp: int = 0
    counter: int = 0
    protocol_version: int = PROTOCOL_VERSION

    @property
    def faults(self) -> FaultFlag:
        return FaultFlag(self.fault_flags)

    @property
    def battery_v(self) -> float:
        return self.battery_mv * 1e-3

    @property
    def imu_temp_degc(self) -> float:
        return float(self.imu_temp)


@dataclass(frozen=True, slots=True)
class Odometry(FrameBase):
    """0x100 ODOMETRY, 100 Hz: raw gyro z, Hall speed and pulse counters, STM32 tick."""

    FRAME_ID: ClassVar[int] = 0x100
    NAME: ClassVar[str] = "ODOMETRY"

    gyro_z: int = 0
    wheel_speed: int = 0
    pulses_left: int = 0
    pulses_right: int = 0
    tick_ms: int = 0
    reverse: int = 0
    counter: int = 0

    @property
    def gyro_z_dps(self) -> float:
        """Yaw rate in deg/s (bias not removed), counter-clockwise positive."""
        return self.gyro_z / GYRO_LSB_PER_DPS

    @property
    def gyro_z_rad_s(self) -> float:
        return math.radians(self.gyro_z / GYRO_LSB_PER_DPS)

    @property
    def wheel_speed_m_s(self) -> float:
        """Firmware speed estimate in m/s (no sign: see ``reverse``)."""
        return self.wheel_speed * 0.01

    @property
    def tick_s(self) -> float:
        """The 11-bit tick in seconds (wraps at 2.048 s)."""
        return self.tick_ms * 1e-3


@dataclass(frozen=True, slots=True)
class LidarScanHeader(FrameBase):
    """0x200 LIDAR_SCAN_HEADER: start of a revolution."""

    FRAME_ID: ClassVar[int] = 0x200
    NAME: ClassVar[str] = "LIDAR_SCAN_HEADER"

    scan_id: int = 0
    n_bins: int = 360
    period: int = 18182
    tick_ms: int = 0
    counter: int = 0

    @property
    def period_s(self) -> float:
        """Duration of the revolution in seconds (raw unit 10 us)."""
        return self.period * 1e-5

    @property
    def tick_s(self) -> float:
        return self.tick_ms * 1e-3

    @property
    def n_segments(self) -> int:
        """LIDAR_SEGMENT frames a full revolution takes: ceil(n_bins / 3)."""
        return -(-self.n_bins // BINS_PER_SEGMENT)


@dataclass(frozen=True, slots=True)
class LidarSegment(FrameBase):
    """0x201 LIDAR_SEGMENT: bins 3*segment .. 3*segment+2 in mm (0 = no return). No E2E."""

    FRAME_ID: ClassVar[int] = 0x201
    NAME: ClassVar[str] = "LIDAR_SEGMENT"
    E2E: ClassVar[bool] = False

    scan_id: int = 0
    segment: int = 0
    range_0: int = 0
    range_1: int = 0
    range_2: int = 0

    @property
    def ranges_mm(self) -> tuple[int, int, int]:
        return (self.range_0, self.range_1, self.range_2)

    @property
    def first_bin(self) -> int:
        return self.segment * BINS_PER_SEGMENT


@dataclass(frozen=True, slots=True)
class LidarScanTrailer(FrameBase):
    """0x202 LIDAR_SCAN_TRAILER: end of a revolution, CRC-16 over all ranges."""

    FRAME_ID: ClassVar[int] = 0x202
    NAME: ClassVar[str] = "LIDAR_SCAN_TRAILER"

    scan_id: int = 0
    segments_sent: int = 0
    checksum: int = 0
    invalid_samples: int = 0
    counter: int = 0


@dataclass(frozen=True, slots=True)
class DriveCmd(FrameBase):
    """0x080 DRIVE_CMD, 50 Hz host -> STM32: throttle and steering in percent."""

    FRAME_ID: ClassVar[int] = 0x080
    NAME: ClassVar[str] = "DRIVE_CMD"

    throttle: int = 0
    steering: int = 0
    enable: int = 0
    estop: int = 0
    counter: int = 0

    @property
    def throttle_pct(self) -> float:
        return float(self.throttle)

    @property
    def steering_pct(self) -> float:
        return float(self.steering)


@dataclass(frozen=True, slots=True)
class AuxCmd(FrameBase):
    """0x081 AUX_CMD host -> STM32: lights and buzzer."""

    FRAME_ID: ClassVar[int] = 0x081
    NAME: ClassVar[str] = "AUX_CMD"
    ENUMS: ClassVar[dict[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {"buzzer": Buzzer}

    headlights: int = 0
    brake_light: int = 0
    indicator_left: int = 0
    indicator_right: int = 0
    hazard: int = 0
    buzzer: int = Buzzer.OFF
    counter: int = 0


@dataclass(frozen=True, slots=True)
class HostHeartbeat(FrameBase):
    """0x090 HOST_HEARTBEAT, 10 Hz host -> STM32."""

    FRAME_ID: ClassVar[int] = 0x090
    NAME: ClassVar[str] = "HOST_HEARTBEAT"
    ENUMS: ClassVar[dict[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {"host_state": HostState}

    host_state: int = HostState.STARTING
    cpu_load: int = 0
    particles: int = 0
    counter: int = 0

    @property
    def cpu_load_pct(self) -> float:
        """The daemon's CPU use in percent of one core (raw unit 0.1 %)."""
        return self.cpu_load * 0.1


Frame = (
    Stm32Status
    | Odometry
    | LidarScanHeader
    | LidarSegment
    | LidarScanTrailer
    | DriveCmd
    | AuxCmd
    | HostHeartbeat
)

FRAME_CLASSES: tuple[type[Frame], ...] = (
    Stm32Status,
    Odometry,
    LidarScanHeader,
    LidarSegment,
    LidarScanTrailer,
    DriveCmd,
    AuxCmd,
    HostHeartbeat,
)
FRAME_CLASS_BY_ID: dict[int, type[Frame]] = {cls.FRAME_ID: cls for cls in FRAME_CLASSES}
