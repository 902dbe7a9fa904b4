"""The STM32 <-> host CAN protocol, version 1 (docs/protocol.md; dbc/carslam.dbc).

This package imports nothing from :mod:`carslam`: the firmware side and test tools can use it
alone.  Main names:

* frames (:mod:`.frames`): ``Stm32Status``, ``Odometry``, ``LidarScanHeader``,
  ``LidarSegment``, ``LidarScanTrailer``, ``DriveCmd``, ``AuxCmd``, ``HostHeartbeat``; enums
  ``Stm32State``, ``HostState``, ``FaultFlag``, ``Buzzer``;
* codec (:mod:`.codec`): ``encode(frame, timestamp=0.0)``, ``decode(msg)``;
* E2E (:mod:`.e2e`): ``crc8_sae_j1850``, ``crc16_ccitt_false``, ``e2e_crc``, ``E2EChecker``;
* errors (:mod:`.errors`): ``ProtocolError`` and its subclasses;
* scan transport (:mod:`.scan`): ``ScanSegmenter``, ``ScanReassembler``, ``ReassembledScan``;
* statistics (:mod:`.stats`): ``ReceiveStats``;
* the receive pipeline (:mod:`.receiver`): ``FrameReceiver`` -> ``FrameEvent`` /
  ``ReassembledScan`` (/ ``Stm32ResetEvent``).
"""

from firmware_protocol.codec import DBC_PATH, decode, decode_data, encode, encode_data
from firmware_protocol.e2e import E2EChecker, E2EVerdict, crc8_sae_j1850, crc16_ccitt_false, e2e_crc
from firmware_protocol.errors import (
    DbcError,
    E2EError,
    EncodeRangeError,
    MalformedFrameError,
    ProtocolError,
    UnknownFrameError,
)
from firmware_protocol.frames import (
    FRAME_CLASSES,
    PROTOCOL_VERSION,
    AuxCmd,
    Buzzer,
    DriveCmd,
    FaultFlag,
    Frame,
    HostHeartbeat,
    HostState,
    LidarScanHeader,
    LidarScanTrailer,
    LidarSegment,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.receiver import Event, FrameEvent, FrameReceiver, Stm32ResetEvent
from firmware_protocol.scan import (
    ReassembledScan,
    ScanReassembler,
    ScanSegmenter,
    SegmentedScan,
    scan_checksum,
)
from firmware_protocol.stats import ReceiveStats

__all__ = [
    "DBC_PATH",
    "FRAME_CLASSES",
    "PROTOCOL_VERSION",
    "AuxCmd",
    "Buzzer",
    "DbcError",
    "DriveCmd",
    "E2EChecker",
    "E2EError",
    "E2EVerdict",
    "EncodeRangeError",
    "Event",
    "FaultFlag",
    "Frame",
    "FrameEvent",
    "FrameReceiver",
    "HostHeartbeat",
    "HostState",
    "LidarScanHeader",
    "LidarScanTrailer",
    "LidarSegment",
    "MalformedFrameError",
    "Odometry",
    "ProtocolError",
    "ReassembledScan",
    "ReceiveStats",
    "ScanReassembler",
    "ScanSegmenter",
    "SegmentedScan",
    "Stm32ResetEvent",
    "Stm32State",
    "Stm32Status",
    "UnknownFrameError",
    "crc8_sae_j1850",
    "crc16_ccitt_false",
    "decode",
    "decode_data",
    "e2e_crc",
    "encode",
    "encode_data",
    "scan_checksum",
]
