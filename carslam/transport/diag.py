"""Process figures for the ``diag`` topic: the daemon's CPU and memory, via psutil.

``ProcessStats().sample()`` returns ``{"cpu_pct": ..., "cpu_cores": ..., "rss_mb": ...,
"threads": ...}``: CPU of this process since the previous call (100 % = one core fully busy,
so on the quad-core i.MX6 up to 400 %), ``cpu_cores`` the same as a fraction of cores (what
the SLAM CPU budget is expressed in), resident memory and the thread count.  Only the psutil
5.9 API is used (``Process.cpu_times``, ``memory_info``, ``num_threads``).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import psutil


class ProcessStats:
    """CPU (between calls) and memory of one process, for the 1 Hz ``diag`` message."""

    def __init__(self, pid: int | None = None, *, clock: Callable[[], float] = time.monotonic):
        self.process = psutil.Process(pid)
        self.clock = clock
        self._last = self._cpu_s(), clock()

    def _cpu_s(self) -> float:
        times = self.process.cpu_times()
        return float(times.user + times.system)

    def sample(self) -> dict[str, float | int]:
        cpu_s, now = self._cpu_s(), self.clock()
        last_cpu_s, last_t = self._last
        self._last = cpu_s, now
        dt_s = now - last_t
        cores = (cpu_s - last_cpu_s) / dt_s if dt_s > 0 else 0.0
        return {
            "cpu_pct": round(100.0 * cores, 1),
            "cpu_cores": round(cores, 3),
            "rss_mb": round(self.process.memory_info().rss / 1e6, 1),
            "threads": int(self.process.num_threads()),
        }
