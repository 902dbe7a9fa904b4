"""The daemon's own counters (the receiver's are :class:`firmware_protocol.stats.ReceiveStats`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DaemonCounters:
    """The daemon's own counters (the receiver's are in ReceiveStats)."""

    frames_received: int = 0
    #: frames that queued in the socket while the daemon started, dropped unread (stale)
    frames_dropped_at_start: int = 0
    frames_sent: int = 0
    send_failures: int = 0
    receive_errors: int = 0
    bus_open_failures: int = 0
    notifier_restarts: int = 0
    scans_to_slam: int = 0
    scans_dropped_queue: int = 0  #: the SLAM queue was full: oldest scan dropped
    scans_processed: int = 0  #: SLAM updates with processed = True
    scans_degraded_skipped: int = 0
    slam_errors: int = 0
    saves: int = 0
    record_errors: int = 0
    save_errors: int = 0
    teleop_commands: int = 0
    firmware_deadman_trips: int = 0  #: the STM32 reported cmd_timeout while we drove
    estop_persist_errors: int = 0  #: the e-stop latch could not be written or removed
    #: STATUS frames stamped after the wall clock's now (it was stepped back): not used to
    #: confirm a rise of enable
    status_stamps_ahead: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)
