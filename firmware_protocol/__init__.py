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
  ``ReassembledScan`` (/ ``Stm32ResetEvent``);
* the fake STM32 (:mod:`.stm32`, :mod:`.source`, :mod:`.faults`): ``Stm32Emulator``,
  ``run_on_bus``, ``SensorSource``, ``CircleSource``, ``FaultInjector``, ``FaultSpec``;
* recorded drives (:mod:`.recording`): ``Recording``, ``RecordingWriter``, ``replay``,
  ``iter_messages``; ``emulate_drive`` / ``EmulatedDrive`` (:mod:`.stm32`);
* buses (:mod:`.bus`): ``open_bus``, ``CanBusError``.

The fake-STM32 and recording names are imported on first use (PEP 562 module
``__getattr__``): a receiver-only user does not pay for them (they add 10-20 % to this
package's import time, measured with ``python -X importtime``).
"""

from typing import TYPE_CHECKING, Any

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

if TYPE_CHECKING:
    from firmware_protocol.bus import CanBusError, open_bus
    from firmware_protocol.faults import FaultInjector, FaultSpec
    from firmware_protocol.recording import Recording, RecordingWriter, iter_messages, replay
    from firmware_protocol.source import CircleSource, SensorSource
    from firmware_protocol.stm32 import EmulatedDrive, Stm32Emulator, emulate_drive, run_on_bus

#: name -> module, imported by :func:`__getattr__` on first use
_LAZY = {
    "Stm32Emulator": "firmware_protocol.stm32",
    "run_on_bus": "firmware_protocol.stm32",
    "emulate_drive": "firmware_protocol.stm32",
    "EmulatedDrive": "firmware_protocol.stm32",
    "open_bus": "firmware_protocol.bus",
    "CanBusError": "firmware_protocol.bus",
    "CircleSource": "firmware_protocol.source",
    "SensorSource": "firmware_protocol.source",
    "FaultInjector": "firmware_protocol.faults",
    "FaultSpec": "firmware_protocol.faults",
    "Recording": "firmware_protocol.recording",
    "RecordingWriter": "firmware_protocol.recording",
    "replay": "firmware_protocol.recording",
    "iter_messages": "firmware_protocol.recording",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access does not come here
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "DBC_PATH",
    "FRAME_CLASSES",
    "PROTOCOL_VERSION",
    "AuxCmd",
    "Buzzer",
    "CanBusError",
    "CircleSource",
    "DbcError",
    "DriveCmd",
    "E2EChecker",
    "E2EError",
    "E2EVerdict",
    "EmulatedDrive",
    "EncodeRangeError",
    "Event",
    "FaultFlag",
    "FaultInjector",
    "FaultSpec",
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
    "Recording",
    "RecordingWriter",
    "ScanReassembler",
    "ScanSegmenter",
    "SegmentedScan",
    "SensorSource",
    "Stm32Emulator",
    "Stm32ResetEvent",
    "Stm32State",
    "Stm32Status",
    "UnknownFrameError",
    "crc8_sae_j1850",
    "crc16_ccitt_false",
    "decode",
    "decode_data",
    "e2e_crc",
    "emulate_drive",
    "encode",
    "encode_data",
    "iter_messages",
    "open_bus",
    "replay",
    "run_on_bus",
    "scan_checksum",
]
