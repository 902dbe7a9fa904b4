"""Choosing the particle count from a CPU budget.

The filter measures its own cost: the thread CPU time (``time.thread_time()``) of every
``process()`` call, plus that of the kernel threads when it uses a pool.  :class:`ParticleBudget`
fits the cost of a processed scan as ``a + b N`` (fixed part + per particle, recursive least
squares with exponential forgetting; proportional ``b N`` while N has not varied), tracks the
cost of a skipped scan and the fraction ``r`` of scans processed, and picks the largest
``N`` in ``[particles_min, particles_max]`` with

    r (a + b N) + (1 - r) c_skip  <=  cpu_budget_cores / scan_rate_hz

i.e. an average CPU load within the budget at the scan rate.  The filter applies the choice at
resampling time (low-variance resampling may draw any number of particles).  A budget of 0
disables the adaptation (the count stays ``particles``).

The count may shrink at once but grows by at most ``max_growth`` (x2) per choice: the first
scans of a run (an almost empty map, few matched beams) are cheaper than the ones that follow,
and a model fitted to them alone would jump straight to ``particles_max`` and overrun the
budget (and the scan period) many times over before the cost of the larger set is measured.
"""

from __future__ import annotations

import math


class ParticleBudget:
    """Online cost model and particle-count choice."""

    def __init__(
        self,
        cores: float,
        scan_rate_hz: float,
        n_min: int,
        n_max: int,
        n_initial: int,
        forgetting: float = 0.98,
        max_growth: float = 2.0,
    ) -> None:
        self.cores = float(cores)
        self.scan_rate_hz = float(scan_rate_hz)
        self.n_min, self.n_max = int(n_min), int(n_max)
        self.n_initial = int(min(max(n_initial, n_min), n_max))
        self.forgetting = float(forgetting)
        self.max_growth = float(max_growth)
        self.last_n = self.n_initial  #: the count of the last recorded processed scan
        # exponentially weighted sums of 1, N, N^2, cpu, N * cpu over processed scans
        self._s = [0.0] * 5
        self.skip_cost_s = 0.0
        self.processed_fraction = 1.0
        self.scans = 0
        self.processed = 0

    @property
    def enabled(self) -> bool:
        return self.cores > 0.0

    @property
    def period_budget_s(self) -> float:
        """CPU seconds allowed per incoming scan."""
        return self.cores / self.scan_rate_hz

    def record(self, cpu_s: float, n_particles: int, processed: bool) -> None:
        """Account one ``process()`` call."""
        self.scans += 1
        a = 0.02  # smoothing of the processed fraction and the skip cost
        self.processed_fraction += a * ((1.0 if processed else 0.0) - self.processed_fraction)
        if not processed:
            self.skip_cost_s += a * (cpu_s - self.skip_cost_s)
            return
        self.processed += 1
        self.last_n = int(n_particles)
        f = self.forgetting
        n = float(n_particles)
        for i, v in enumerate((1.0, n, n * n, cpu_s, n * cpu_s)):
            self._s[i] = f * self._s[i] + v

    def cost_model(self) -> tuple[float, float]:
        """(fixed_s, per_particle_s) of a processed scan; (0, 0) before any measurement."""
        s0, sn, snn, sc, snc = self._s
        if s0 <= 0.0 or sn <= 0.0:
            return 0.0, 0.0
        mean_n, mean_c = sn / s0, sc / s0
        var_n = snn / s0 - mean_n * mean_n
        if var_n > 0.05 * mean_n * mean_n:
            b = (snc / s0 - mean_n * mean_c) / var_n
            a = mean_c - b * mean_n
            if b > 0.0 and a >= 0.0:
                return a, b
        return 0.0, mean_c / mean_n

    def choose(self) -> int:
        """The particle count for the next resampling."""
        if not self.enabled or self.processed < 3:
            return self.n_initial
        grown = self.max_growth * self.last_n
        ceiling = self.n_max if grown >= self.n_max else max(self.n_min, math.floor(grown))
        a, b = self.cost_model()
        if b <= 0.0:
            return ceiling
        r = max(self.processed_fraction, 1e-3)
        allowed = (self.period_budget_s - (1.0 - r) * self.skip_cost_s) / r
        n = math.floor((allowed - a) / b)
        return int(min(max(n, self.n_min), ceiling))

    def stats(self) -> dict[str, float]:
        a, b = self.cost_model()
        return {
            "budget_cores": self.cores,
            "budget_s_per_scan": self.period_budget_s,
            "cost_fixed_s": a,
            "cost_per_particle_s": b,
            "cost_skip_s": self.skip_cost_s,
            "processed_fraction": self.processed_fraction,
        }
