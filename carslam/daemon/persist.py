"""Saving the daemon's state: atomic files, the map/trajectory snapshot, the bus recording.

- :func:`atomic_write`: temp file in the same folder, fsync, rename, fsync the folder -- a crash
  or SIGTERM at any moment leaves the old file or the new one, never half of one;
  :func:`remove_stale_temporaries` deletes what a crash mid-save left behind.
- :class:`Snapshot` / :func:`save_snapshot`: map.pgm/map.yaml/map.png, trajectory.csv and
  online.csv (taken on the SLAM thread, written on an I/O thread); :func:`write_stats`:
  stats.json.
- :class:`RotatingCandumpRecorder`: the ``[can] record_path`` recording, candump ``-l`` lines
  rotated by size.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from carslam.sensor.config import CanConfig

log = logging.getLogger(__name__)


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename inside it is durable (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """Create ``path`` atomically: ``write(tmp)`` in the same folder, fsync, rename, fsync dir.

    A crash or SIGTERM at any moment leaves either the old file or the new one, never half.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def remove_stale_temporaries(state_dir: Path) -> list[Path]:
    """Delete what a crash mid-save left behind (temp files of :func:`atomic_write`)."""
    removed = []
    for p in list(state_dir.glob(".*.tmp")) + list(state_dir.glob(".map-*")):
        try:
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except OSError as exc:
            log.warning("cannot remove %s: %s", p, exc)
    return removed


@dataclass
class Snapshot:
    """What a save writes (taken on the SLAM thread, written on an I/O thread)."""

    occupancy: npt.NDArray[np.int8] | None
    resolution_m: float
    origin_xy_m: tuple[float, float]
    t_s: npt.NDArray[np.float64]
    trajectory: npt.NDArray[np.float64]  #: (n, 3)
    online: npt.NDArray[np.float64]  #: (n, 3)
    filter_stats: dict[str, Any] = field(default_factory=dict)


def save_snapshot(state_dir: Path, snap: Snapshot) -> list[Path]:
    """Write map.pgm/map.yaml/map.png, trajectory.csv and online.csv atomically."""
    from carslam.io.mapfiles import write_map, write_map_png
    from carslam.io.trajectory import write_trajectory_csv

    written: list[Path] = []

    def put(name: str, writer: Callable[[Path], Any]) -> None:
        atomic_write(state_dir / name, writer)
        written.append(state_dir / name)

    put("trajectory.csv", lambda p: write_trajectory_csv(p, snap.t_s, snap.trajectory))
    put("online.csv", lambda p: write_trajectory_csv(p, snap.t_s, snap.online))
    if snap.occupancy is not None:
        occ, res, origin = snap.occupancy, snap.resolution_m, snap.origin_xy_m
        with tempfile.TemporaryDirectory(dir=state_dir, prefix=".map-") as tmp:
            files = write_map(Path(tmp), occ, res, origin)
            del files
            # the image first, then the yaml that names it: a reader never sees a yaml
            # pointing at a missing or older image of another size
            for name in ("map.pgm", "map.yaml"):
                data = (Path(tmp) / name).read_bytes()
                put(name, functools.partial(_write_bytes, data=data))
        path_xy = snap.trajectory[:, :2] if len(snap.trajectory) else None
        put("map.png", lambda p: write_map_png(p, occ, res, origin, path_xy))
    return written


def _write_bytes(path: Path, *, data: bytes) -> None:
    path.write_bytes(data)


def write_stats(path: Path, stats: Mapping[str, Any]) -> None:
    """``stats.json``: every counter of a run, JSON with two-space indents (atomic)."""
    text = json.dumps(stats, indent=2, default=str) + "\n"
    atomic_write(path, lambda p: p.write_text(text, "utf-8"))


class RotatingCandumpRecorder(can.Listener):
    """The daemon's bus recording: candump ``-l`` lines, one channel, rotated by size.

    Each line is :func:`firmware_protocol.recording.format_candump_line` with the recorder's
    own ``channel`` (``keep_msg_channel=False``): one file is one bus, as docs/protocol.md
    ("Recorded data sets") and ``candump -l`` have it -- no `` R``/`` T`` direction suffix,
    error frames as ``CAN_ERR_FLAG | class`` with their 8 data bytes.  (python-can's
    ``SizedRotatingLogger`` writes each message's own channel, a direction suffix, and error
    frames without class or data.)  Lines stay in time order: a message stamped earlier than
    the previous line (a frame sent while a received one was being handled) is written with
    the previous timestamp and counted in ``timestamps_adjusted``.

    When a line would take the file past ``max_bytes`` the file is closed and renamed the way
    python-can names a rollover (``bus_2026-01-31T120000_#001.log`` for ``bus.log``), and a
    fresh ``path`` is started.  A write that fails (disk full) is counted in ``errors``,
    reported to ``on_error`` and never raised into the notifier.  Thread safe.
    """

    def __init__(
        self,
        path: Path,
        *,
        max_bytes: int,
        channel: str = "can0",
        on_error: Callable[[Exception], None] | None = None,
    ) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.path = Path(path)
        self.max_bytes = int(max_bytes)
        self.channel = channel
        self.frames = 0
        self.rollovers = 0
        self.errors = 0
        self.timestamps_adjusted = 0
        self.rotated: list[Path] = []
        self._on_error = on_error
        self._lock = threading.Lock()
        self._last_ts = 0.0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: Any = self.path.open("w", encoding="ascii", newline="\n")
        self._size = 0

    def on_message_received(self, msg: can.Message) -> None:
        from firmware_protocol.recording import format_candump_line, with_timestamp

        with self._lock:
            if self._fh is None:
                return
            ts = float(msg.timestamp or 0.0)
            if ts < self._last_ts:
                self.timestamps_adjusted += 1
                ts = self._last_ts
            try:
                line = format_candump_line(
                    with_timestamp(msg, ts), self.channel, keep_msg_channel=False
                )
                data = line + "\n"
                if self._size and self._size + len(data) > self.max_bytes:
                    self._rollover()
                self._fh.write(data)
            except (OSError, ValueError) as exc:
                self._failed(exc)
                return
            self._last_ts = ts
            self._size += len(data)
            self.frames += 1

    def _failed(self, exc: Exception) -> None:
        self.errors += 1
        if self.errors & (self.errors - 1) == 0:
            log.warning("%s: recording failed (%d so far): %s", self.path, self.errors, exc)
        if self._on_error is not None:
            self._on_error(exc)

    def rollover_name(self) -> Path:
        """python-can's rollover name: ``<stem>_<local time>_#<count>.<suffixes>``."""
        stamp = time.strftime("%Y-%m-%dT%H%M%S")
        suffixes = "".join(self.path.suffixes[-2:])
        stem = self.path.name.split(".")[0]
        return self.path.parent / f"{stem}_{stamp}_#{self.rollovers + 1:03}{suffixes}"

    def _rollover(self) -> None:
        self._fh.close()
        self._fh = None
        dest = self.rollover_name()
        os.replace(self.path, dest)
        self.rollovers += 1
        self.rotated.append(dest)
        self._fh = self.path.open("w", encoding="ascii", newline="\n")
        self._size = 0

    def files(self) -> list[Path]:
        """Every file written, oldest first (the rotated ones, then the current)."""
        return [*self.rotated, self.path]

    def stats(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "channel": self.channel,
            "frames": self.frames,
            "rollovers": self.rollovers,
            "errors": self.errors,
            "timestamps_adjusted": self.timestamps_adjusted,
        }

    def stop(self) -> None:
        with self._lock:
            fh, self._fh = self._fh, None
            if fh is not None:
                fh.flush()
                os.fsync(fh.fileno())
                fh.close()


def recording_channel(can_cfg: CanConfig) -> str:
    """The interface name a bus recording writes: ``can.channel`` on SocketCAN, else can0."""
    return str(can_cfg.channel) if can_cfg.interface == "socketcan" else "can0"
