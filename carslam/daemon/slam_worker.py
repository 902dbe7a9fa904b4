"""The SLAM worker: one thread running the particle filter, fed by a drop-oldest queue.

SLAM never blocks the loop: (scan, odometry) pairs go through a bounded
:class:`~carslam.daemon.queues.DropOldestQueue` (a full queue drops the *oldest* scan, counted
in ``scans_dropped_queue``) to a single worker thread; the kernels are ``nogil``.  Each scan
goes out with its pose as soon as the filter knows it (``SlamFilter.process``'s ``on_pose``:
the lead particle's, matched first) -- the scan-to-pose latency of bench/daemon.py -- and the
pose stream is re-anchored on it; the full update replaces it.  The map for the ``map`` stream
is exported on the same thread (never concurrently with an update), every
``daemon.map_publish_period_s`` while no scan waits, at the latest after three periods.

The filter is anything :class:`carslam.mapping.api.FilterLike`; the worker closes it (its
kernel threads) after the SLAM thread has finished.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from carslam.daemon.counters import DaemonCounters
from carslam.daemon.persist import Snapshot
from carslam.daemon.queues import DropOldestQueue
from carslam.errors import CarslamError
from carslam.mapping.api import FilterFactory, FilterLike, UpdateLike, fill_trajectory
from carslam.sensor.types import LaserScan, OdometryPose
from carslam.transform import Pose

if TYPE_CHECKING:
    from carslam.config import CarslamConfig
    from carslam.transport.publisher import StreamPublisher

log = logging.getLogger(__name__)

Pair = tuple[LaserScan, OdometryPose]


def lower_thread_priority(nice: int) -> None:
    """Make the calling thread ``nice`` steps nicer (Linux: a thread's own nice value, which the
    threads it starts inherit -- the filter's particle threads).  The daemon's loop sends
    DRIVE_CMD every 20 ms: when the CPU is short, it should win over the SLAM work, which only
    falls behind (its queue drops the oldest scan, counted).  Elsewhere, or without the right,
    nothing changes."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
    except OSError as exc:
        log.debug("SLAM thread priority unchanged: %s", exc)


@dataclass
class ScanRecord:
    """One scan the SLAM filter saw (for trajectory.csv / online.csv / stats.json)."""

    index: int
    t_s: float
    odom: tuple[float, float, float]
    online: tuple[float, float, float]
    processed: bool
    n_particles: int = 0
    neff: float = 0.0
    resampled: bool = False
    cpu_s: float = 0.0


_RECORD_DTYPE = np.dtype(
    [
        ("index", "<i8"),
        ("t_s", "<f8"),
        ("odom", "<f8", (3,)),
        ("online", "<f8", (3,)),
        ("processed", "?"),
        ("n_particles", "<i4"),
        ("neff", "<f8"),
        ("resampled", "?"),
        ("cpu_s", "<f8"),
    ]
)


class RecordHistory:
    """The per-scan records, bounded: one numpy row (~90 bytes) per scan, at most ``max_rows``.

    A list of :class:`ScanRecord` objects once grew ~7.7 MiB an hour, forever.  Here the rows
    live in one structured array that doubles up to ``max_rows``; when it is full the oldest
    tenth is dropped (counted in :attr:`dropped`) -- the map is unaffected, trajectory.csv then
    starts later.  Reads like a sequence of :class:`ScanRecord` (``len``, index, iterate).
    """

    def __init__(self, max_rows: int) -> None:
        self.max_rows = int(max_rows)
        self._rows = np.zeros(min(1024, self.max_rows), dtype=_RECORD_DTYPE)
        self._n = 0
        self.dropped = 0

    def append(self, rec: ScanRecord) -> None:
        if self._n == len(self._rows):
            if len(self._rows) < self.max_rows:
                grown = np.zeros(min(2 * len(self._rows), self.max_rows), dtype=_RECORD_DTYPE)
                grown[: self._n] = self._rows[: self._n]
                self._rows = grown
            else:
                k = max(1, self.max_rows // 10)
                self._rows[: self._n - k] = self._rows[k : self._n]
                self._n -= k
                self.dropped += k
        self._rows[self._n] = (
            rec.index,
            rec.t_s,
            rec.odom,
            rec.online,
            rec.processed,
            rec.n_particles,
            rec.neff,
            rec.resampled,
            rec.cpu_s,
        )
        self._n += 1

    def rows(self) -> npt.NDArray[np.void]:
        """A copy of the rows kept (fields as :class:`ScanRecord`)."""
        return self._rows[: self._n].copy()

    def nbytes(self) -> int:
        return int(self._rows.nbytes)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> ScanRecord:
        if not -self._n <= i < self._n:
            raise IndexError(i)
        r = self._rows[i % self._n]
        return ScanRecord(
            int(r["index"]),
            float(r["t_s"]),
            (float(r["odom"][0]), float(r["odom"][1]), float(r["odom"][2])),
            (float(r["online"][0]), float(r["online"][1]), float(r["online"][2])),
            bool(r["processed"]),
            int(r["n_particles"]),
            float(r["neff"]),
            bool(r["resampled"]),
            float(r["cpu_s"]),
        )

    def __iter__(self) -> Iterator[ScanRecord]:
        return (self[i] for i in range(self._n))


class SlamWorker:
    """The filter, its queue and its thread (see the module docstring).

    ``on_early(scan, odom, pose)`` and ``on_update(scan, odom, pose, update, published)`` are
    called on the loop: the early pose of a scan, then its full update (``published``: the
    scan already went out with its early pose).
    """

    def __init__(
        self,
        config: CarslamConfig,
        counters: DaemonCounters,
        factory: FilterFactory,
        *,
        on_early: Callable[[LaserScan, OdometryPose, Pose], None],
        on_update: Callable[[LaserScan, OdometryPose, Pose, UpdateLike, bool], None],
    ) -> None:
        self.config = config
        self.dcfg = config.daemon
        self.counters = counters
        self._factory = factory
        self._on_early = on_early
        self._on_update = on_update
        self.queue: DropOldestQueue[Pair] | None = None
        self.filter: FilterLike | None = None
        self.executor: ThreadPoolExecutor | None = None
        #: set by the daemon when the ZeroMQ streams are open
        self.publisher: StreamPublisher | None = None
        self.busy_since: float | None = None  #: monotonic start of the update in progress
        self.done = 0  #: updates finished
        self.records = RecordHistory(self.dcfg.record_history_scans)
        self.last_update: UpdateLike | None = None
        self.map_cpu_s = 0.0  #: thread CPU of the map exports so far (not the filter's own)
        self._lock = threading.Lock()
        self._last_map_pub = -math.inf

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """The thread and the queue (on the loop, before :meth:`build_filter`)."""
        self.executor = ThreadPoolExecutor(
            1,
            thread_name_prefix="carslam-slam",
            initializer=lower_thread_priority,
            initargs=(self.dcfg.slam_nice,),
        )
        self.queue = DropOldestQueue(self.dcfg.slam_queue_size)

    async def build_filter(self) -> None:
        """Build the filter on the SLAM thread (loading the kernels takes a while)."""
        loop = asyncio.get_running_loop()
        self.filter = await loop.run_in_executor(self.executor, self._build_filter)

    def _build_filter(self) -> FilterLike:
        slam = self._factory(self.config.slam, self.dcfg.seed)
        if self.dcfg.warm_up_kernels:
            warm = self._factory(self.config.slam, self.dcfg.seed)
            try:
                n = 360
                scan = LaserScan(
                    t_s=0.0,
                    ranges_m=np.full(n, 3.0),
                    status=np.zeros(n, dtype=np.uint8),
                    angle_min_rad=0.0,
                    angle_increment_rad=2 * math.pi / n,
                    mount=self.config.can.lidar_mount,
                )
                warm.process(scan, OdometryPose(0.0, 0.0, 0.0, 0.0))
                warm.process(dataclasses.replace(scan, t_s=1.0), OdometryPose(1.0, 0.3, 0.0, 0.2))
                warm.best_map().to_occupancy_int8()
            finally:
                warm.close()
        return slam

    def shutdown_thread(self) -> None:
        """Wait for the update in progress and end the thread."""
        if self.executor is not None:
            self.executor.shutdown(wait=True)

    def close_filter(self) -> None:
        """Close the filter (its kernel threads); after :meth:`shutdown_thread`."""
        slam, self.filter = self.filter, None
        if slam is not None:
            slam.close()

    # ------------------------------------------------------------------ input

    def put(self, pairs: list[Pair]) -> None:
        """Queue (scan, odometry) pairs for the filter (a full queue drops the oldest)."""
        q = self.queue
        if q is None:
            return
        for pair in pairs:
            self.counters.scans_to_slam += 1
            if q.put_nowait(pair) is not None:
                self.counters.scans_dropped_queue += 1

    def pending(self) -> int:
        """Scans queued for or inside the worker."""
        q = self.queue.qsize() if self.queue is not None else 0
        return q + (1 if self.busy_since is not None else 0)

    def ok(self, mono: float, last_done: int) -> bool:
        """Not stuck: idle, busy for less than ``daemon.slam_stuck_s``, or done one since."""
        busy = self.busy_since
        if busy is None:
            return True
        return mono - busy < self.dcfg.slam_stuck_s or self.done != last_done

    # ------------------------------------------------------------------ the thread's work

    def _step(
        self, scan: LaserScan, odom: OdometryPose, on_pose: Callable[[Any], None] | None = None
    ) -> UpdateLike:
        """On the SLAM thread: one filter update (``on_pose``: the filter's early pose)."""
        assert self.filter is not None
        with self._lock:
            return self.filter.process(scan, odom, on_pose)

    def _map_step(self) -> tuple[npt.NDArray[np.int8], tuple[float, float], float]:
        """On the SLAM thread: the best particle's map as published (int8 occupancy).

        Its CPU is counted with the event loop's (the daemon's budget share): the filter's
        budget measures only its own updates."""
        cpu0 = time.thread_time()
        try:
            assert self.filter is not None
            with self._lock:
                g = self.filter.best_map()
                origin = (float(g.origin_xy_m[0]), float(g.origin_xy_m[1]))
                return g.to_occupancy_int8(), origin, float(g.resolution_m)
        finally:
            self.map_cpu_s += time.thread_time() - cpu0

    def _map_due(self) -> bool:
        """A map is due; it waits while scans are queued (their poses are more urgent),
        but not beyond three periods."""
        if self.publisher is None:
            return False
        age = time.monotonic() - self._last_map_pub
        period = self.dcfg.map_publish_period_s
        queued = self.queue is not None and self.queue.qsize() > 0
        return age >= period and (not queued or age >= 3 * period)

    async def run(self) -> None:
        """The worker task (runs until cancelled)."""
        loop = asyncio.get_running_loop()
        assert self.queue is not None
        while True:
            scan, odom = await self.queue.get()
            self.busy_since = time.monotonic()
            early: list[Pose] = []

            def on_pose(
                pose: Any,
                scan: LaserScan = scan,
                odom: OdometryPose = odom,
                early: list[Pose] = early,
            ) -> None:
                xyz = (float(pose[0]), float(pose[1]), float(pose[2]))
                early.append(xyz)
                loop.call_soon_threadsafe(self._on_early, scan, odom, xyz)

            try:
                upd = await loop.run_in_executor(self.executor, self._step, scan, odom, on_pose)
            except Exception:
                self.counters.slam_errors += 1
                log.exception("SLAM update failed on scan %d", scan.source_index)
                continue
            finally:
                self.busy_since = None
            self.done += 1
            self._updated(scan, odom, upd, published=bool(early))
            if self._map_due():
                self._last_map_pub = time.monotonic()
                try:
                    occ, origin, res = await loop.run_in_executor(self.executor, self._map_step)
                    assert self.publisher is not None
                    self.publisher.publish_map(occ, origin, res)
                except CarslamError as exc:
                    log.debug("map not published: %s", exc)
                except Exception:
                    self.counters.slam_errors += 1
                    log.exception("map export failed")

    def _updated(
        self, scan: LaserScan, odom: OdometryPose, upd: UpdateLike, *, published: bool
    ) -> None:
        p = tuple(float(v) for v in upd.pose)
        pose = (p[0], p[1], p[2])
        self.last_update = upd
        if upd.processed:
            self.counters.scans_processed += 1
        self.records.append(
            ScanRecord(
                scan.source_index,
                scan.t_s,
                (odom.x_m, odom.y_m, odom.yaw_rad),
                pose,
                bool(upd.processed),
                int(upd.n_particles),
                float(upd.neff),
                bool(upd.resampled),
                float(upd.cpu_s),
            )
        )
        self._on_update(scan, odom, pose, upd, published)

    # ------------------------------------------------------------------ snapshots

    def snapshot(self) -> Snapshot:
        """Map + trajectory as they stand (call on the SLAM thread or with it idle)."""
        slam = self.filter
        with self._lock:
            recs = self.records.rows()
            n = len(recs)
            best = list(slam.best_trajectory()) if slam is not None and n else []
            grid = slam.best_map() if slam is not None and n else None
            occ = grid.to_occupancy_int8() if grid is not None else None
            origin = tuple(float(v) for v in grid.origin_xy_m) if grid is not None else (0.0, 0.0)
            res = float(grid.resolution_m) if grid is not None else 0.05
            fstats = dict(slam.stats()) if slam is not None else {}
        t_s = np.asarray(recs["t_s"], dtype=np.float64)
        online = np.asarray(recs["online"], dtype=np.float64).reshape(n, 3)
        if n:
            index_of = {int(k): i for i, k in enumerate(recs["index"])}
            best_rows = [(index_of[int(k)], p) for k, p in best if int(k) in index_of]
            odom = np.asarray(recs["odom"], dtype=np.float64).reshape(n, 3)
            traj, _ = fill_trajectory(odom, best_rows, n)
        else:
            traj = np.zeros((0, 3))
        return Snapshot(occ, res, (float(origin[0]), float(origin[1])), t_s, traj, online, fstats)

    async def take_snapshot(self) -> Snapshot:
        """:meth:`snapshot` on the SLAM thread (never concurrently with an update)."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.executor, self.snapshot)

    def stats(self) -> dict[str, Any]:
        upd = self.last_update
        return {
            "particles": int(upd.n_particles) if upd is not None else 0,
            "neff": float(upd.neff) if upd is not None else 0.0,
            "scans": len(self.records),
            "records_dropped": self.records.dropped,
            "records_bytes": self.records.nbytes(),
            "processed": self.counters.scans_processed,
        }

    def particles(self) -> int:
        """The particle count of the last update (0 before any)."""
        upd = self.last_update
        return int(upd.n_particles) if upd is not None else 0
