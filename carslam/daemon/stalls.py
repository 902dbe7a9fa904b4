"""Who held the event loop up: every thread's stack, logged while the loop is late.

A diagnostic, off by default: ``CARSLAM_STALL_TRACE_MS=80 carslam run ...`` starts a watcher
thread that the loop beats every quarter of the threshold (at least :data:`MIN_BEAT_S`: each
beat is a turn of the loop, which costs system calls); when the next beat is late by the
threshold, the watcher logs (``carslam.daemon.stalls``, WARNING) how late the loop is and the
innermost frames of every thread -- the loop's own (blocked in a callback) or another holding
the GIL.  At most one report per hold-up and :data:`MAX_REPORTS` in all.  The watcher needs
the GIL itself, so a thread that holds it without a break delays the report: the stacks are
then those just after.
"""

from __future__ import annotations

import asyncio
import logging
import os
import sys
import threading
import time
import traceback

log = logging.getLogger(__name__)

#: the environment variable that turns the tracer on (milliseconds of lateness)
ENV = "CARSLAM_STALL_TRACE_MS"
#: the shortest beat period (the beat is a quarter of the threshold)
MIN_BEAT_S = 0.01
MAX_REPORTS = 50
#: innermost frames shown per thread
DEPTH = 6


class StallTracer:
    def __init__(self, loop: asyncio.AbstractEventLoop, threshold_s: float) -> None:
        self.loop = loop
        self.threshold_s = threshold_s
        self.beat_s = max(threshold_s / 4, MIN_BEAT_S)
        self.reports = 0
        self._beat_s = time.monotonic()
        self._reported_beat = -1.0
        self._stop = threading.Event()
        self._loop_thread = threading.get_ident()
        self._thread = threading.Thread(target=self._watch, name="carslam-stalls", daemon=True)

    @classmethod
    def from_environment(cls, loop: asyncio.AbstractEventLoop) -> StallTracer | None:
        value = os.environ.get(ENV, "").strip()
        if not value:
            return None
        try:
            ms = float(value)
        except ValueError:
            log.warning("%s=%r is not a number of milliseconds: no stall tracing", ENV, value)
            return None
        return cls(loop, ms / 1000.0) if ms > 0 else None

    def start(self) -> None:
        self._beat()
        self._thread.start()
        log.warning("tracing loop hold-ups over %.0f ms (%s)", 1000 * self.threshold_s, ENV)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

    def _beat(self) -> None:
        self._beat_s = time.monotonic()
        if not self._stop.is_set():
            self.loop.call_later(self.beat_s, self._beat)

    def _watch(self) -> None:
        while not self._stop.wait(self.beat_s):
            beat = self._beat_s
            late_s = time.monotonic() - beat - self.beat_s  # how late the next beat is
            if late_s < self.threshold_s or beat == self._reported_beat:
                continue
            self._reported_beat = beat
            self.reports += 1
            log.warning("the event loop is %.0f ms late:\n%s", 1000 * late_s, self._stacks())
            if self.reports >= MAX_REPORTS:
                return

    def _stacks(self) -> str:
        names = {t.ident: t.name for t in threading.enumerate()}
        out = []
        for ident, frame in sys._current_frames().items():
            if ident == threading.get_ident():
                continue
            label = names.get(ident, str(ident))
            if ident == self._loop_thread:
                label += " (event loop)"
            lines = traceback.format_stack(frame)
            # our own frames (where in carslam), then the innermost ones (what it is doing)
            ours = [ln for ln in lines[:-DEPTH] if f"{os.sep}carslam{os.sep}" in ln]
            lines = ours + lines[-DEPTH:]
            out.append(f"  thread {label}:\n" + "".join("    " + ln for ln in lines))
        return "".join(out)
