"""The daemon's health: RUNNING / DEGRADED, the watchdog, the share of the CPU budget.

- **DEGRADED** when the lidar, the odometry or the STM32's STATUS stalled (``daemon.*_stall_s``),
  the CAN notifier died, the bus went off within 2 s or sends failed within 1 s; the reasons go
  to the STM32 in HOST_HEARTBEAT (its state) and to clients in ``diag``.
- **Watchdog**: ``WATCHDOG=1`` every ``daemon.watchdog_period_s`` (0: half of systemd's
  ``WATCHDOG_USEC``, :func:`carslam.sdnotify.watchdog_interval_s`), only while the loop runs
  *and* the SLAM worker is not stuck on a scan.
- **Budget share**: with ``daemon.budget_covers_daemon`` the filter gets what the event loop
  (CAN decoding, odometry, collation, ZeroMQ, teleop) and the map exports leave of
  ``[slam] cpu_budget_cores`` (:meth:`carslam.mapping.api.FilterLike.set_cpu_budget`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from firmware_protocol.frames import HostState

if TYPE_CHECKING:
    from carslam.config import CarslamConfig
    from carslam.mapping.api import FilterLike
    from carslam.odometry.gateway import Gateway

log = logging.getLogger(__name__)


def watchdog_period_s(configured_s: float) -> float:
    """The ``WATCHDOG=1`` period: ``configured_s`` if > 0, else half of systemd's interval
    (at least 50 ms), else 0 (no watchdog)."""
    if configured_s > 0:
        return configured_s
    try:
        from carslam import sdnotify
    except ImportError:  # pragma: no cover - the platform module is optional
        return 0.0
    interval_s = sdnotify.watchdog_interval_s()
    return 0.0 if interval_s is None else max(0.05, interval_s / 2)


class Health:
    """The host state and why it is DEGRADED; see the module docstring."""

    def __init__(self, config: CarslamConfig, notify: Callable[..., Any]) -> None:
        self.config = config
        self.dcfg = config.daemon
        self._notify = notify
        self.host_state = HostState.STARTING
        self.degraded_reasons: tuple[str, ...] = ()
        self.started_s = 0.0
        self.cpu_pct = 0.0  #: the process's CPU use, percent of one core
        #: CPU of the event loop thread and of the map exports on the SLAM thread, cores (EMA)
        self.loop_cores: float | None = None
        self._counter_marks: dict[str, tuple[int, float]] = {}

    def update(
        self,
        now: float,
        mono: float,
        gateway: Gateway,
        *,
        notifier_dead: bool,
        send_failures: int,
        status_line: Callable[[], str],
    ) -> None:
        """Re-evaluate RUNNING / DEGRADED (not while STARTING or STOPPING)."""
        if self.host_state in (HostState.STARTING, HostState.STOPPING):
            return
        since = now - self.started_s
        reasons = []
        d = self.dcfg

        def stale(last: float | None, limit: float) -> bool:
            return (now - last > limit) if last is not None else since > limit

        gw = gateway
        if stale(gw.last_scan_s, d.lidar_stall_s):
            reasons.append("lidar_stalled")
        if stale(gw.last_odometry_s, d.odometry_stall_s):
            reasons.append("odometry_stalled")
        if stale(gw.last_status_s, d.status_stall_s):
            reasons.append("stm32_silent")
        if notifier_dead:
            reasons.append("can_receive_failed")
        if self._recent("bus_off", gw.counters.error_classes.get("bus_off", 0), mono, 2.0):
            reasons.append("can_bus_off")
        if self._recent("send_failures", send_failures, mono, 1.0):
            reasons.append("can_send_failing")
        self.degraded_reasons = tuple(reasons)
        new = HostState.DEGRADED if reasons else HostState.RUNNING
        if new != self.host_state:
            log.warning("host state %s -> %s %s", self.host_state.name, new.name, reasons or "")
            self.host_state = new
            self._notify(STATUS=status_line())

    def _recent(self, name: str, count: int, mono: float, window_s: float) -> bool:
        """``count`` (a counter) increased within the last ``window_s`` seconds."""
        last_count, last_change = self._counter_marks.get(name, (0, -math.inf))
        if count != last_count:
            self._counter_marks[name] = (count, mono)
            return True
        return mono - last_change < window_s

    def share_budget(self, loop_cores: float, slam: FilterLike | None) -> None:
        """Give the filter what the event loop leaves of ``[slam] cpu_budget_cores``.

        The loop (CAN decoding, odometry, collation, ZeroMQ, teleop) and the map exports for
        the ``map`` stream (on the SLAM thread, outside the filter's own measure) cost about a
        tenth of a core at the car's 840 frames/s; with ``daemon.budget_covers_daemon`` the
        whole daemon, not just the filter, stays within the budget.  Smoothed; the filter
        keeps >= 1/4.
        """
        self.loop_cores = (
            loop_cores if self.loop_cores is None else (0.7 * self.loop_cores + 0.3 * loop_cores)
        )
        total = float(self.config.slam.cpu_budget_cores)
        if not self.dcfg.budget_covers_daemon or total <= 0 or slam is None:
            return
        slam.set_cpu_budget(max(0.25 * total, total - self.loop_cores))
