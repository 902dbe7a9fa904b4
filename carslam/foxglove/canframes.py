"""Decoded CAN frames for ``/can/<FRAME>``: the daemon's receive path with a tap on its frames.

:class:`CanFrames` runs messages through :class:`carslam.odometry.gateway.Gateway` (decode,
E2E, scan reassembly, tick clock, odometry fusion, collation: what the daemon does) and writes
every decoded, E2E-valid frame it saw to a :class:`~carslam.foxglove.convert.TopicWriter`.  An
ODOMETRY frame is stamped with its odometry pose's time (the STM32 tick mapped to the clock of
the messages) when the tick clock accepted it, other frames with their receive time.  The
export runs a recording through it; the bridge (``--can``) a bus the laptop sees.
"""

from __future__ import annotations

from typing import Any

from carslam.foxglove.convert import TopicWriter
from carslam.odometry.gateway import Gateway, Pair
from carslam.sensor.types import OdometryPose
from firmware_protocol.frames import Odometry
from firmware_protocol.receiver import FrameEvent


class FrameTap:
    """Keeps every event a FrameReceiver emits (its ``feed`` / ``flush`` wrapped on the
    instance), so the frames the gateway consumes are seen as well."""

    def __init__(self, receiver: Any) -> None:
        self.events: list[Any] = []
        feed, flush = receiver.feed, receiver.flush
        keep = self.events.extend

        def tapped_feed(msg: Any) -> list[Any]:
            events: list[Any] = feed(msg)
            if events:
                keep(events)
            return events

        def tapped_flush(timestamp: float | None = None) -> list[Any]:
            events: list[Any] = flush(timestamp)
            keep(events)
            return events

        setattr(receiver, "feed", tapped_feed)  # noqa: B010
        setattr(receiver, "flush", tapped_flush)  # noqa: B010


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
        self.tap = FrameTap(self.gateway.receiver)

    def feed(self, msg: Any) -> tuple[list[OdometryPose], list[Pair]]:
        gw = self.gateway
        now_s = max(gw.newest_frame_s, float(msg.timestamp or 0.0))
        poses, pairs = gw.feed(msg, now_s)
        if self.tap.events:
            self._publish(poses)
        return poses, pairs

    def finish(self) -> list[Pair]:
        pairs = self.gateway.finish()
        self.tap.events.clear()
        return pairs

    def _publish(self, poses: list[OdometryPose]) -> None:
        events = [e for e in self.tap.events if isinstance(e, FrameEvent)]
        self.tap.events.clear()
        n_odo = sum(isinstance(e.frame, Odometry) for e in events)
        odo = iter(poses) if n_odo == len(poses) else None
        for ev in events:
            t_s = ev.timestamp
            if odo is not None and isinstance(ev.frame, Odometry):
                t_s = next(odo).t_s
            self.topics.can_frame(t_s, ev.frame)
