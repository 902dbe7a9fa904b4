"""The carslam daemon: CAN in, SLAM on a worker thread, ZeroMQ out, teleop back to the car.

One asyncio event loop owns everything but the particle filter::

    bus --can.Notifier(loop)--> FrameReceiver --> CanSource --> OdometryFusion --+--> pose (PUB)
                                 (decode, E2E,     (tick clock,   (100 Hz)        |
                                  reassembly,       resets)                       v
                                  stats)                     OrderedMultiQueue: scan waits for
                                                             odometry up to its time
                                                                     |
                            SLAM worker thread <--DropOldestQueue----+
                            (SlamFilter.process, nogil kernels) --> pose/scan/map (PUB)

    ROUTER (teleop, snapshots) --> TeleopController --> DRIVE_CMD 50 Hz / AUX_CMD / HEARTBEAT

Design (python-can, aiohttp and Cartographer idioms, docs/daemon.md):

- **No reader thread on SocketCAN**: ``can.Notifier(bus, ..., loop=loop)`` uses
  ``loop.add_reader(bus.fileno())``; buses without a file descriptor (``virtual``) get
  python-can's thread, which hands each message to the loop.  A receive error that kills the
  notifier is counted and the notifier re-created.
- **Everything bad is counted, nothing crashes**: receive statistics are
  :class:`firmware_protocol.stats.ReceiveStats`; sends that fail (no ACK, buffer full, bus
  off) are counted in ``send_failures``; error frames by class (``bus_off`` ...).
- **SLAM never blocks the loop**: scans go through a bounded queue that drops the *oldest*
  scan when full (counted) to a single worker thread; kernels are ``nogil``.
- **DRIVE_CMD from the daemon's own loop** every 20 ms (never the kernel's periodic send: a
  stalled daemon must stop commanding the car).  The deadman and the estop latch live in
  :class:`carslam.teleop.TeleopController`.
- **Health**: RUNNING / DEGRADED (lidar, odometry or STATUS stalled, STM32 not heard, bus
  off) / STOPPING go to the STM32 in HOST_HEARTBEAT and to clients in ``diag``.  sd_notify
  ``READY=1`` after the kernels are loaded and the bus is open; ``WATCHDOG=1`` only while the
  loop runs *and* the SLAM worker is not stuck on a scan.
- **One graceful-exit path**: SIGTERM/SIGINT (when :meth:`Daemon.run` installs handlers) and
  :meth:`Daemon.request_stop` set the same event; the tasks of one ``TaskGroup`` end, the map
  and trajectory are saved (atomically: temp file, fsync, rename, fsync dir), and the
  resources are closed in reverse order of opening, collecting errors instead of losing them.

One module per job:

- :mod:`~carslam.daemon.core` -- :class:`Daemon`: the lifecycle (start, the task group, the
  graceful stop, cleanup in reverse order) and the wiring of the parts below;
- :mod:`~carslam.daemon.receive` -- opening the configured bus, the python-can notifier and its
  restarts (frames then go to :class:`carslam.odometry.gateway.Gateway`);
- :mod:`~carslam.daemon.poses` -- the pose stream re-anchored on the filter's poses;
- :mod:`~carslam.daemon.slam_worker` -- the filter on its thread, its queue, the map exports;
- :mod:`~carslam.daemon.transmit` -- DRIVE_CMD / AUX_CMD / HOST_HEARTBEAT and client commands;
- :mod:`~carslam.daemon.health` -- RUNNING / DEGRADED, the watchdog, the CPU budget share;
- :mod:`~carslam.daemon.persist` -- atomic saves, stats.json, the candump recorder;
- :mod:`~carslam.daemon.queues` -- :class:`DropOldestQueue`; :mod:`~carslam.daemon.counters`.

Time is injected: ``clock`` (default ``time.time``, the clock SocketCAN stamps frames with), or
``data_clock=True`` (replay): "now" is the newest received frame's timestamp, so a replay
gives the same result however fast it runs.
"""

from carslam.daemon.core import Daemon
from carslam.daemon.counters import DaemonCounters
from carslam.daemon.persist import (
    RotatingCandumpRecorder,
    Snapshot,
    atomic_write,
    fsync_dir,
    recording_channel,
    remove_stale_temporaries,
    save_snapshot,
    write_stats,
)
from carslam.daemon.queues import DropOldestQueue
from carslam.daemon.receive import open_bus
from carslam.daemon.slam_worker import ScanRecord
from carslam.errors import DaemonError

__all__ = [
    "Daemon",
    "DaemonCounters",
    "DaemonError",
    "DropOldestQueue",
    "RotatingCandumpRecorder",
    "ScanRecord",
    "Snapshot",
    "atomic_write",
    "fsync_dir",
    "open_bus",
    "recording_channel",
    "remove_stale_temporaries",
    "save_snapshot",
    "write_stats",
]
