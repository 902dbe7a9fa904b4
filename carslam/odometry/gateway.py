"""The receive path, CAN messages -> (scan, odometry pose) pairs: shared by daemon and offline.

:class:`Gateway` chains the pieces of the data path in their order::

    can.Message -> FrameReceiver (decode, E2E, reassembly, ReceiveStats)
                -> CanSource (tick clock, pulse unwrap, STM32 state, LaserScan)
                -> OdometryFusion (100 Hz pose)  +  OrderedMultiQueue (scan waits for odometry)
                -> (LaserScan, OdometryPose at the scan's time)

It is synchronous and reads no clock: the caller passes ``now_s`` (the daemon's clock, or the
newest frame time when decoding a recording), so the daemon running live, ``carslam replay``
and ``carslam map`` on a recorded drive all turn the same frames into the same pairs.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from carslam.odometry.config import OdometryConfig
from carslam.odometry.fusion import OdometryFusion
from carslam.sensor.can_source import CanSource, Stm32Info
from carslam.sensor.collate import OrderedMultiQueue, Released
from carslam.sensor.config import CanConfig
from carslam.sensor.types import LaserScan, OdometryPose
from firmware_protocol.frames import AuxCmd, DriveCmd, HostHeartbeat, Odometry, Stm32Status
from firmware_protocol.receiver import FrameEvent, FrameReceiver
from firmware_protocol.scan import ReassembledScan

#: SocketCAN error-frame classes (linux/can/error.h), by bit of the arbitration id
ERROR_CLASSES: dict[int, str] = {
    0x001: "tx_timeout",
    0x002: "lost_arbitration",
    0x004: "controller",
    0x008: "protocol_violation",
    0x010: "transceiver",
    0x020: "no_ack",
    0x040: "bus_off",
    0x080: "bus_error",
    0x100: "restarted",
}

Pair = tuple[LaserScan, OdometryPose]


@dataclass
class GatewayCounters:
    messages: int = 0
    host_frames_seen: int = 0  #: DRIVE_CMD/AUX_CMD/HEARTBEAT on the bus (a recording's host)
    receiver_failures: int = 0  #: the receiver raised (never expected; counted, not fatal)
    scans_released: int = 0
    scans_forced: int = 0  #: released by the odometry-stall timeout
    error_classes: Counter[str] = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: v for k, v in self.__dict__.items() if k != "error_classes"}
        d["error_classes"] = dict(self.error_classes)
        d["bus_off"] = self.error_classes.get("bus_off", 0)
        return d


class Gateway:
    """CAN messages in, odometry poses and (scan, pose) pairs out (see the module docstring)."""

    def __init__(
        self,
        can_config: CanConfig,
        odometry_config: OdometryConfig,
        *,
        scan_queue_size: int = 8,
        odometry_timeout_s: float = 0.3,
    ) -> None:
        self.receiver = FrameReceiver(min_scan_fraction=can_config.min_scan_fraction)
        self.source = CanSource(can_config)
        self.fusion = OdometryFusion(odometry_config)
        self.collator = OrderedMultiQueue(timeout_s=odometry_timeout_s)
        self.collator.add_stream("odometry")
        self.collator.add_stream("scan", waits_for=("odometry",), capacity=scan_queue_size)
        self.counters = GatewayCounters()
        #: ``now_s`` of the last ODOMETRY / scan / STATUS (None: never)
        self.last_odometry_s: float | None = None
        self.last_scan_s: float | None = None
        self.last_status_s: float | None = None
        self.newest_frame_s = -math.inf
        #: called with (car time, frame) for every decoded, E2E-valid frame handled (not the
        #: lidar frames): ODOMETRY at its fused pose's time (the STM32 tick mapped to the
        #: clock of the messages) when the tick clock took it, other frames at their receive
        #: time.  The daemon's ``can`` topic and the Foxglove ``/can/<FRAME>`` topics use it.
        self.frame_sink: Callable[[float, Any], None] | None = None

    # ------------------------------------------------------------------ input
    def feed(self, msg: can.Message, now_s: float) -> tuple[list[OdometryPose], list[Pair]]:
        """One message; returns the new odometry poses and the scans ready for SLAM."""
        c = self.counters
        c.messages += 1
        if msg.timestamp > self.newest_frame_s:
            self.newest_frame_s = float(msg.timestamp)
        if msg.is_error_frame:
            self._count_error_frame(msg)
        poses: list[OdometryPose] = []
        pairs: list[Pair] = []
        try:
            events = self.receiver.feed(msg)
        except Exception:  # the receiver never raises for bus input; be safe anyway
            c.receiver_failures += 1
            return poses, pairs
        for ev in events:
            if isinstance(ev, ReassembledScan):
                self._on_scan(ev, now_s, pairs)
            elif isinstance(ev, FrameEvent):
                n_poses = len(poses)
                self._on_frame(ev, now_s, poses, pairs)
                sink = self.frame_sink
                if sink is not None:
                    sink(poses[-1].t_s if len(poses) > n_poses else ev.timestamp, ev.frame)
        self._pairs(self.collator.pop_ready(now_s), pairs)
        return poses, pairs

    def poll(self, now_s: float) -> list[Pair]:
        """Scans whose odometry stalled (call periodically when no frames arrive)."""
        pairs: list[Pair] = []
        self._pairs(self.collator.pop_ready(now_s), pairs)
        return pairs

    def finish(self) -> list[Pair]:
        """End of input: the open scan and everything still queued."""
        pairs: list[Pair] = []
        for ev in self.receiver.flush():
            if isinstance(ev, ReassembledScan):
                self._on_scan(ev, self.newest_frame_s, pairs)
        self._pairs(self.collator.flush(), pairs)
        return pairs

    def scans_waiting(self) -> int:
        return self.collator.depth("scan")

    def stm32_state(self) -> Stm32Info:
        """The STM32 as last heard: state, faults, restarts seen (``resets``)."""
        return self.source.stm32

    def status_frames(self) -> int:
        """STATUS frames received so far."""
        return self.source.counters.status_frames

    def latest_pose(self) -> OdometryPose | None:
        """The newest fused odometry pose (None before the first ODOMETRY frame)."""
        return self.fusion.latest

    # ------------------------------------------------------------------ internals
    def _count_error_frame(self, msg: can.Message) -> None:
        cls = msg.arbitration_id & 0x1FFFFFFF
        named = False
        for bit, name in ERROR_CLASSES.items():
            if cls & bit:
                self.counters.error_classes[name] += 1
                named = True
        if not named:
            self.counters.error_classes["unspecified"] += 1

    def _on_frame(
        self, ev: FrameEvent, now_s: float, poses: list[OdometryPose], pairs: list[Pair]
    ) -> None:
        frame = ev.frame
        if isinstance(frame, Odometry):
            self.last_odometry_s = now_s
            sample = self.source.odometry(
                tick_ms=frame.tick_ms,
                gyro_z_lsb=frame.gyro_z,
                wheel_speed_cm_s=frame.wheel_speed,
                pulses_left=frame.pulses_left,
                pulses_right=frame.pulses_right,
                reverse=bool(frame.reverse),
                host_rx_s=ev.timestamp,
            )
            if sample is None:
                return
            pose = self.fusion.update(sample)
            poses.append(pose)
            self._pairs(self.collator.push("odometry", pose.t_s, pose, now_s), pairs)
        elif isinstance(frame, Stm32Status):
            self.last_status_s = now_s
            self.source.status(
                state=int(frame.state),
                fault_flags=int(frame.fault_flags),
                battery_mv=frame.battery_mv,
                imu_temp_degc=frame.imu_temp,
                protocol_version=frame.protocol_version,
                host_rx_s=ev.timestamp,
            )
        elif isinstance(frame, DriveCmd | AuxCmd | HostHeartbeat):
            self.counters.host_frames_seen += 1

    def _on_scan(self, rs: ReassembledScan, now_s: float, pairs: list[Pair]) -> None:
        self.last_scan_s = now_s
        scan = self.source.scan(
            scan_id=rs.scan_id,
            tick_ms=rs.tick_ms,
            period_s=rs.period_s,
            ranges_mm=rs.ranges_mm,
            missing=rs.missing,
            complete=rs.complete,
            host_rx_s=rs.timestamp,  # the header's receive time
        )
        self._pairs(self.collator.push("scan", scan.t_s, scan, now_s), pairs)

    def _pairs(self, released: list[Released], out: list[Pair]) -> None:
        for r in released:
            if r.stream != "scan":
                continue
            self.counters.scans_released += 1
            self.counters.scans_forced += int(r.forced)
            out.append((r.item, self.fusion.pose_at(r.t_s)))

    def stats(self) -> dict[str, Any]:
        """Receiver, source, tick clock, odometry and collation counters (JSON-ready)."""
        clock = self.source.clock
        return {
            "can": self.receiver.stats.as_dict(),
            "gateway": self.counters.as_dict(),
            "stm32": self.source.stm32.as_dict(),
            "source": self.source.counters.as_dict(),
            "tick_clock": {
                "offset_s": clock.offset_s,
                "resyncs": clock.resyncs,
                "resets": clock.resets,
                "late_frames": clock.late_frames,
                "epoch": clock.epoch,
            },
            "odometry": {
                **self.fusion.counters.as_dict(),
                "gyro_bias_dps": math.degrees(self.fusion.bias_rad_s),
                "standstill": self.fusion.standstill,
            },
            "collate": self.collator.stats(),
        }


def decode_pairs(
    messages: Any,
    can_config: CanConfig,
    odometry_config: OdometryConfig,
    *,
    scan_queue_size: int = 8,
    odometry_timeout_s: float = 0.3,
) -> tuple[list[Pair], Gateway]:
    """Decode an iterable of messages (a recording) offline: all pairs, and the gateway."""
    gw = Gateway(
        can_config,
        odometry_config,
        scan_queue_size=scan_queue_size,
        odometry_timeout_s=odometry_timeout_s,
    )
    pairs: list[Pair] = []
    for msg in messages:
        now_s = max(gw.newest_frame_s, float(msg.timestamp or 0.0))
        _, ready = gw.feed(msg, now_s)
        pairs.extend(ready)
    pairs.extend(gw.finish())
    return pairs, gw
