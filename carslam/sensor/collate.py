"""Time-ordered release of sensor streams that depend on each other.

Modelled on Cartographer's ``OrderedMultiQueue`` (cartographer/sensor/internal/
ordered_multi_queue.cc): one queue per stream, items released in time order, a stream waits for
the streams it depends on.  Our one dependency is the important one: a **scan** may be handed to
SLAM only once **odometry** up to the scan's time has arrived, because its motion prior is the
odometry pose *at the scan's time*.  Odometry itself depends on nothing and is released at once
(the pose stream must not lag by a lidar revolution), so the output is not globally sorted:
the guarantee is per item, "everything this item waits for has been released up to its time".
Consumers look poses up at past times (:meth:`carslam.odometry.OdometryFusion.pose_at` keeps a
history, like a tf buffer).

Cartographer blocks forever on a silent stream; a car cannot.  An item is released *forced*
(counted) when a stream it waits for has sent nothing for ``timeout_s`` (the odometry stream
stalled) or when the item itself has waited ``timeout_s``.  Each queue is bounded: when full the
oldest item is dropped and counted.  An item older than the last one released from its own
stream is out of order: dropped and counted.

Time is injected (``now_s`` arguments): the daemon passes its clock, replays pass the recording's.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Released:
    """An item leaving the queue."""

    stream: str
    t_s: float
    item: Any
    forced: bool = False  #: released by the timeout, not because its dependencies caught up


@dataclass
class _Stream:
    name: str
    waits_for: tuple[str, ...]
    capacity: int
    heap: list[tuple[float, int, float, Any]] = field(default_factory=list)
    watermark_s: float = float("-inf")  #: latest item time pushed
    last_arrival_s: float | None = None  #: clock time of the latest push
    last_released_s: float = float("-inf")
    pushed: int = 0
    released: int = 0
    forced: int = 0
    dropped_full: int = 0
    dropped_late: int = 0


class OrderedMultiQueue:
    """Streams with dependencies, released in time order (see the module docstring)."""

    def __init__(self, *, timeout_s: float) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self._streams: dict[str, _Stream] = {}
        self._seq = itertools.count()

    def add_stream(self, name: str, *, waits_for: Iterable[str] = (), capacity: int = 64) -> None:
        if name in self._streams:
            raise ValueError(f"stream {name!r} already exists")
        if capacity < 1:
            raise ValueError(f"capacity of {name!r} must be >= 1")
        deps = tuple(waits_for)
        for d in deps:
            if d not in self._streams:
                raise ValueError(f"stream {name!r} waits for unknown stream {d!r}")
        self._streams[name] = _Stream(name, deps, int(capacity))

    def _stream(self, name: str) -> _Stream:
        try:
            return self._streams[name]
        except KeyError:
            raise KeyError(f"unknown stream {name!r}") from None

    def push(self, name: str, t_s: float, item: Any, now_s: float) -> list[Released]:
        """Queue ``item`` of time ``t_s``; return everything that became ready."""
        s = self._stream(name)
        s.pushed += 1
        s.last_arrival_s = now_s
        if t_s < s.last_released_s:
            s.dropped_late += 1
        else:
            s.watermark_s = max(s.watermark_s, t_s)
            heapq.heappush(s.heap, (t_s, next(self._seq), now_s, item))
            if len(s.heap) > s.capacity:
                # drop the oldest (smallest time); the heap head is it
                heapq.heappop(s.heap)
                s.dropped_full += 1
        return self.pop_ready(now_s)

    def _ready(self, s: _Stream, t_s: float, arrival_s: float, now_s: float) -> tuple[bool, bool]:
        """(ready, forced) for the head of ``s``."""
        unmet = [self._streams[d] for d in s.waits_for if self._streams[d].watermark_s < t_s]
        if not unmet:
            return True, False
        if all(
            d.last_arrival_s is not None and now_s - d.last_arrival_s >= self.timeout_s
            for d in unmet
        ):
            return True, True  # every stream it waits for has stalled
        if now_s - arrival_s >= self.timeout_s:
            return True, True  # waited long enough
        return False, False

    def pop_ready(self, now_s: float) -> list[Released]:
        """Release, in time order, every head whose dependencies are satisfied or timed out."""
        out: list[Released] = []
        while True:
            best: tuple[float, _Stream, bool] | None = None
            for s in self._streams.values():
                if not s.heap:
                    continue
                t_s, _, arrival_s, _item = s.heap[0]
                ready, forced = self._ready(s, t_s, arrival_s, now_s)
                if ready and (best is None or t_s < best[0]):
                    best = (t_s, s, forced)
            if best is None:
                return out
            t_s, s, forced = best
            _, _, _, item = heapq.heappop(s.heap)
            s.released += 1
            s.forced += int(forced)
            s.last_released_s = t_s
            out.append(Released(s.name, t_s, item, forced))

    def flush(self) -> list[Released]:
        """Release everything still queued, in time order (end of a recording)."""
        out: list[Released] = []
        while True:
            heads = [(s.heap[0][0], s) for s in self._streams.values() if s.heap]
            if not heads:
                return out
            t_s, s = min(heads, key=lambda h: h[0])
            _, _, _, item = heapq.heappop(s.heap)
            forced = any(self._streams[d].watermark_s < t_s for d in s.waits_for)
            s.released += 1
            s.forced += int(forced)
            s.last_released_s = t_s
            out.append(Released(s.name, t_s, item, forced))

    def depth(self, name: str) -> int:
        return len(self._stream(name).heap)

    def stats(self) -> dict[str, dict[str, int]]:
        """Per-stream counters: pushed, released, forced, dropped_full, dropped_late, queued."""
        return {
            s.name: {
                "pushed": s.pushed,
                "released": s.released,
                "forced": s.forced,
                "dropped_full": s.dropped_full,
                "dropped_late": s.dropped_late,
                "queued": len(s.heap),
            }
            for s in self._streams.values()
        }
