"""Decoded CAN frames for ``/can/<FRAME>``: the daemon's receive path and its frame sink.

:class:`CanFrames` runs messages through :class:`carslam.odometry.gateway.Gateway` (decode,
E2E, scan reassembly, tick clock, odometry fusion, collation: what the daemon does) and writes
every decoded, E2E-valid frame it handles (the gateway's ``frame_sink``, the same tap the
daemon's ``can`` topic uses) to a :class:`~carslam.foxglove.convert.TopicWriter`.  An ODOMETRY
frame is stamped with its odometry pose's time (the STM32 tick mapped to the clock of the
messages) when the tick clock accepted it, other frames with their receive time.  The export
runs a recording through it; the bridge (``--can``) a bus the laptop sees.
"""

from __future__ import annotations

from typing import Any

from carslam.foxglove.convert import TopicWriter
from carslam.odometry.gateway import Gateway, Pair
from carslam.sensor.types import OdometryPose


class CanFrames:
    """``feed(msg)`` -> the gateway's (poses, pairs); the decoded frames go to ``topics``."""

    def __init__(
        self,
        topics: TopicWriter,
        can_config: Any,
        odometry_config: Any,
        *,
        scan_queue_size: int = 8,
        odometry_timeout_s: float = 0.3,
    ) -> None:
        self.topics = topics
        self.gateway = Gateway(
            can_config,
            odometry_config,
            scan_queue_size=scan_queue_size,
            odometry_timeout_s=odometry_timeout_s,
        )
        self.gateway.frame_sink = topics.can_frame

    def feed(self, msg: Any) -> tuple[list[OdometryPose], list[Pair]]:
        gw = self.gateway
        now_s = max(gw.newest_frame_s, float(msg.timestamp or 0.0))
        return gw.feed(msg, now_s)

    def finish(self) -> list[Pair]:
        return self.gateway.finish()
