"""The ``can`` topic (schema 1.1): the daemon's decoded CAN frames, batched, only when watched.

:class:`CanBatcher` sits on the daemon's receive path
(:attr:`carslam.odometry.gateway.Gateway.frame_sink`): every decoded, E2E-valid frame the
gateway handles (STM32_STATUS, ODOMETRY, and the host's DRIVE_CMD / AUX_CMD / HOST_HEARTBEAT
when they are on the bus, as in a recording; not the lidar frames: ``scan`` carries those)
with its car time -- ODOMETRY: its STM32 tick mapped to the daemon clock, the others their
receive time.

- **No load when nobody watches**: :meth:`flush` (the daemon calls it from its housekeeping
  loop, about every 50 ms; it acts every :data:`BATCH_PERIOD_S`) asks the publisher whether a
  subscriber is subscribed to ``can`` (the XPUB socket reports subscriptions); while none is,
  :meth:`add` returns at once -- nothing is kept, converted or serialised.
- **Batched**: frames are kept raw (the frame objects) and turned into one ``can`` message per
  :data:`BATCH_PERIOD_S`, by column (signals in DBC units, ``raw * scale + offset``).
- **Bounded**: a batch holds at most ``max_frames`` frames; further frames until the next
  flush are dropped and counted (``can_overflow`` in the publisher's counters, ``dropped`` in
  the next message).

The counters go into the publisher's (``diag`` -> ``transport.pub``): ``can_frames`` (frames
batched), ``can_batches``, ``can_overflow``, and the publisher's own ``sent_can`` /
``dropped_can``.  Loop thread only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, Protocol

from carslam.transport import schema

#: a batch is sent at most this often (the flush calls come about every 50 ms)
BATCH_PERIOD_S = 0.1
#: frames in one batch at most (the bus carries about 170 non-lidar frames a second)
MAX_BATCH_FRAMES = 512

_Signals = list[tuple[str, float, float]]


def signal_table(cls: type) -> _Signals:
    """(name, scale, offset) of the DBC signals of frame class ``cls``, in DBC order."""
    from firmware_protocol.codec import LAYOUTS

    lay = LAYOUTS[cls.FRAME_ID]  # type: ignore[attr-defined]
    return [(s.name, float(s.scale), float(s.offset)) for s in lay.signals]


class _Publisher(Protocol):
    stats: Any

    def subscribed(self, topic: str) -> bool: ...

    def publish_can(
        self, t_s: float, frames: dict[str, schema.CanSeries], dropped: int = 0
    ) -> bool: ...


class CanBatcher:
    """``add(t_s, frame)`` per decoded frame, ``flush()`` periodically (module docstring)."""

    def __init__(
        self,
        publisher: _Publisher,
        *,
        period_s: float = BATCH_PERIOD_S,
        max_frames: int = MAX_BATCH_FRAMES,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.publisher = publisher
        self.period_s = period_s
        self.max_frames = max_frames
        self.clock = clock
        self.stats = publisher.stats
        #: a subscriber is subscribed to ``can`` (as of the last flush)
        self.active = False
        self._rows: dict[type, tuple[list[float], list[Any]]] = {}
        self._n = 0
        self._overflow = 0
        self._next_s = -math.inf
        self._tables: dict[type, tuple[str, _Signals]] = {}

    def add(self, t_s: float, frame: Any) -> None:
        """One decoded frame at car time ``t_s`` (the gateway's frame sink)."""
        if not self.active:
            return
        if self._n >= self.max_frames:
            self._overflow += 1
            self.stats["can_overflow"] += 1
            return
        rows = self._rows.get(type(frame))
        if rows is None:
            rows = self._rows[type(frame)] = ([], [])
        rows[0].append(t_s)
        rows[1].append(frame)
        self._n += 1

    def flush(self, now_s: float | None = None) -> bool:
        """Send the batch when :data:`BATCH_PERIOD_S` has passed; refresh :attr:`active`.
        Returns whether a message was sent."""
        now = self.clock() if now_s is None else now_s
        if now < self._next_s:
            return False
        self._next_s = max(self._next_s + self.period_s, now)
        active = self.publisher.subscribed("can")
        if not active:
            self.active = False
            self._clear()
            return False
        self.active = True
        if not self._n:
            return False
        frames = {}
        t_max = -math.inf
        for cls, (times, objs) in self._rows.items():
            name, table = self._table(cls)
            signals: dict[str, list[float | int]] = {}
            for sig, scale, offset in table:
                raw = [getattr(f, sig) for f in objs]
                if scale == 1.0 and offset == 0.0:
                    signals[sig] = [int(v) for v in raw]
                else:
                    signals[sig] = [int(v) * scale + offset for v in raw]
            frames[name] = schema.CanSeries(times, signals)
            t_max = max(t_max, max(times))
        dropped = self._overflow
        self._clear()
        self.stats["can_batches"] += 1
        self.stats["can_frames"] += sum(len(s.t_s) for s in frames.values())
        return self.publisher.publish_can(t_max, frames, dropped)

    def _table(self, cls: type) -> tuple[str, _Signals]:
        got = self._tables.get(cls)
        if got is None:
            got = self._tables[cls] = (cls.NAME, signal_table(cls))  # type: ignore[attr-defined]
        return got

    def _clear(self) -> None:
        self._rows = {}
        self._n = 0
        self._overflow = 0
