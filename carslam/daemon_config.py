"""``[daemon]``: the daemon's own settings (queues, rates, stall detection, persistence).

The state directory (map and trajectory saves, the optional bus recording) comes from
``state_dir``, else from systemd's ``STATE_DIRECTORY`` (``StateDirectory=carslam`` in the unit),
else ``./carslam-state``.  See docs/daemon.md.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from carslam.config import setting


@dataclass(frozen=True)
class DaemonConfig:
    """Queues, rates, stall timeouts and persistence of ``carslam run``."""

    state_dir: str = setting(
        "",
        doc="where maps/trajectories are saved (relative = to the config file);"
        " empty = $STATE_DIRECTORY or ./carslam-state",
        path=True,
    )
    save_period_s: float = setting(
        30.0, min=0.0, max=86_400.0, doc="save map + trajectory this often (0 = only at exit)"
    )
    record_history_scans: int = setting(
        100_000,
        min=100,
        max=10_000_000,
        doc="per-scan records kept for trajectory.csv / online.csv (~90 bytes each; beyond it"
        " the oldest tenth is dropped, counted in records_dropped)",
    )
    record_budget_bytes: int = setting(
        2 << 30,
        min=0,
        max=1 << 50,
        doc="bus recordings (can.record_path's rotated files) kept up to this many bytes;"
        " the oldest are deleted (0 = no limit)",
    )
    record_max_age_s: float = setting(
        7 * 86_400.0,
        min=0.0,
        max=1e9,
        doc="rotated bus recordings older than this are deleted (0 = no limit)",
    )
    record_reserve_bytes: int = setting(
        64 << 20,
        min=0,
        max=1 << 40,
        doc="free space kept for saves: below it old recordings are pruned, then the"
        " recording pauses (counted)",
    )
    slam_queue_size: int = setting(
        2,
        min=1,
        max=1000,
        doc="scans waiting for the SLAM worker; when full the oldest is dropped (counted)",
    )
    scan_queue_size: int = setting(
        8, min=1, max=1000, doc="scans waiting for odometry to catch up (collation queue)"
    )
    odometry_timeout_s: float = setting(
        0.3,
        min=0.02,
        max=10.0,
        doc="a scan waits at most this long for odometry up to its time (stall timeout)",
    )
    lidar_stall_s: float = setting(
        1.0, min=0.2, max=60.0, doc="no scan for this long -> DEGRADED (SLAM pauses)"
    )
    odometry_stall_s: float = setting(
        0.5, min=0.02, max=60.0, doc="no ODOMETRY for this long -> DEGRADED"
    )
    status_stall_s: float = setting(
        0.5, min=0.1, max=60.0, doc="no STM32_STATUS for this long -> DEGRADED"
    )
    diag_period_s: float = setting(1.0, min=0.05, max=60.0, doc="diag message period")
    map_publish_period_s: float = setting(
        1.0, min=0.05, max=600.0, doc="publish the map (dirty tiles) at most this often"
    )
    watchdog_period_s: float = setting(
        0.0,
        min=0.0,
        max=600.0,
        doc="sd_notify WATCHDOG=1 period; 0 = half of $WATCHDOG_USEC (off without it)",
    )
    slam_stuck_s: float = setting(
        10.0,
        min=0.5,
        max=600.0,
        doc="a scan in the SLAM worker longer than this = stuck: the watchdog stops beating",
    )
    seed: int = setting(0, min=0, max=2**32 - 1, doc="seed of the particle filter")
    budget_covers_daemon: bool = setting(
        True,
        doc="[slam] cpu_budget_cores is the whole daemon's: the filter gets what the event "
        "loop (CAN, odometry, ZeroMQ; ~0.1 core) leaves of it",
    )
    slam_nice: int = setting(
        5,
        min=0,
        max=19,
        doc="the SLAM threads run this much nicer than the daemon's loop (Linux: per thread), "
        "so the loop's DRIVE_CMD ticks win the CPU",
    )
    warm_up_kernels: bool = setting(
        True, doc="run one scan through the filter before READY=1 (compiles/loads kernels)"
    )
    shutdown_timeout_s: float = setting(
        10.0, min=0.5, max=300.0, doc="longest the final save and cleanup may take"
    )

    def resolve_state_dir(self) -> Path:
        if self.state_dir:
            return Path(self.state_dir)
        env = os.environ.get("STATE_DIRECTORY")
        if env:
            # systemd may pass several, colon-separated: the first is ours
            return Path(env.split(":")[0])
        return Path("carslam-state")
