"""Saving the daemon's state: atomic files, the map/trajectory snapshot, the bus recording.

- :func:`atomic_write`: temp file in the same folder, fsync, rename, fsync the folder -- a crash
  or SIGTERM at any moment leaves the old file or the new one, never half of one;
  :func:`remove_stale_temporaries` deletes what a crash mid-save left behind.
- :class:`Snapshot` / :func:`save_snapshot`: map.pgm/map.yaml/map.png, trajectory.csv and
  online.csv (taken on the SLAM thread, written on an I/O thread) as one *generation*: a new
  directory switched to with one rename, so a save is all new or all old; :func:`write_stats`:
  stats.json.
- :class:`RotatingCandumpRecorder`: the ``[can] record_path`` recording, candump ``-l`` lines
  rotated by size.
"""

from __future__ import annotations

import contextlib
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
    stale = [*state_dir.glob(".*.tmp"), *state_dir.glob(".map-*"), *state_dir.glob("saves/.*.tmp")]
    for p in stale:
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


#: the files of one save, all in one generation directory
SAVE_FILES = ("trajectory.csv", "online.csv", "map.pgm", "map.yaml", "map.png")
#: generations kept (the current one and the one before it)
KEEP_GENERATIONS = 2


def _generations(saves: Path) -> list[int]:
    out = []
    for p in saves.iterdir() if saves.is_dir() else []:
        if p.is_dir() and p.name.isdigit():
            out.append(int(p.name))
    return sorted(out)


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


def save_snapshot(state_dir: Path, snap: Snapshot) -> list[Path]:
    """Write one save *generation* and switch to it with one rename.

    The set (map.pgm/map.yaml/map.png, trajectory.csv, online.csv) is written into
    ``saves/.NNNNNN.tmp``, each file fsynced, the folder renamed to ``saves/NNNNNN`` and the
    symlink ``current`` replaced (``os.replace``) to point at it; ``map.yaml`` etc. in the state
    directory are symlinks into ``current``.  A reader therefore sees the previous complete set
    or the new one, never a mix (new trajectory, old map) -- whatever fails or is killed
    mid-save.  The newest :data:`KEEP_GENERATIONS` generations are kept.
    """
    from carslam.io.mapfiles import write_map, write_map_png
    from carslam.io.trajectory import write_trajectory_csv

    saves = state_dir / "saves"
    saves.mkdir(parents=True, exist_ok=True)
    gens = _generations(saves)
    gen = (gens[-1] + 1) if gens else 1
    name = f"{gen:06d}"
    tmp = saves / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        write_trajectory_csv(tmp / "trajectory.csv", snap.t_s, snap.trajectory)
        write_trajectory_csv(tmp / "online.csv", snap.t_s, snap.online)
        if snap.occupancy is not None:
            occ, res, origin = snap.occupancy, snap.resolution_m, snap.origin_xy_m
            write_map(tmp, occ, res, origin)
            path_xy = snap.trajectory[:, :2] if len(snap.trajectory) else None
            write_map_png(tmp / "map.png", occ, res, origin, path_xy)
        for p in tmp.iterdir():
            _fsync_file(p)
        fsync_dir(tmp)
        os.replace(tmp, saves / name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(saves)
    _switch_symlink(state_dir / "current", Path("saves") / name)
    written = []
    for f in SAVE_FILES:
        if (saves / name / f).exists():
            _ensure_symlink(state_dir / f, Path("current") / f)
            written.append(state_dir / f)
    fsync_dir(state_dir)
    for old in _generations(saves)[:-KEEP_GENERATIONS]:
        shutil.rmtree(saves / f"{old:06d}", ignore_errors=True)
    return written


def current_generation(state_dir: Path) -> int | None:
    """The generation ``current`` points at (None before the first save)."""
    try:
        return int(os.readlink(state_dir / "current").rsplit("/", 1)[-1])
    except (OSError, ValueError):
        return None


def _switch_symlink(link: Path, target: Path) -> None:
    tmp = link.with_name(f".{link.name}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _ensure_symlink(link: Path, target: Path) -> None:
    """``link`` -> ``target`` (a regular file there from an older layout is replaced)."""
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return
    _switch_symlink(link, target)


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
    fresh ``path`` is started.  **Budget**: after each rollover the oldest rotated files (this
    run's and earlier runs') are deleted while they total more than ``budget_bytes`` or are
    older than ``max_age_s`` (0 = no limit; counted in ``pruned``).  **The saves win**: every
    :data:`DISK_CHECK_EVERY` frames the free space of the folder is checked (``disk_free``);
    below ``reserve_bytes`` the oldest rotated files are pruned, and if that is not enough the
    recording pauses (frames counted in ``dropped_disk_low``) until there is room again, so a
    map save still finds its space.  A write that fails (disk full) is counted in ``errors``
    and ``frames_lost``, reported to ``on_error`` and never raised into the notifier; a
    rename that fails is counted in ``rollover_failures`` and the current file is kept open
    (later frames are not lost).  Thread safe.
    """

    def __init__(
        self,
        path: Path,
        *,
        max_bytes: int,
        channel: str = "can0",
        on_error: Callable[[Exception], None] | None = None,
        budget_bytes: int = 0,
        max_age_s: float = 0.0,
        reserve_bytes: int = 0,
        disk_free: Callable[[Path], int] | None = None,
    ) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.path = Path(path)
        self.max_bytes = int(max_bytes)
        self.channel = channel
        self.budget_bytes = int(budget_bytes)
        self.max_age_s = float(max_age_s)
        self.reserve_bytes = int(reserve_bytes)
        self._disk_free = disk_free or _disk_free
        self.frames = 0
        self.rollovers = 0
        self.errors = 0
        self.frames_lost = 0
        self.rollover_failures = 0
        self.pruned = 0
        self.dropped_disk_low = 0
        self.paused = False
        self._since_check = 0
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
            self._since_check += 1
            if self.reserve_bytes and self._since_check >= DISK_CHECK_EVERY:
                self._since_check = 0
                self._check_disk()
            if self.paused:
                self.dropped_disk_low += 1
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
                self.frames_lost += 1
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
        try:
            os.replace(self.path, dest)
        except OSError as exc:  # keep recording into the current file (counted, logged)
            self.rollover_failures += 1
            self._fh = self.path.open("a", encoding="ascii", newline="\n")
            self._failed(exc)
            return
        self.rollovers += 1
        self.rotated.append(dest)
        self._fh = self.path.open("w", encoding="ascii", newline="\n")
        self._size = 0
        self._prune(need_free=False)

    def rotated_files(self) -> list[Path]:
        """Rotated files of this recording on disk (earlier runs' too), oldest first."""
        stem = self.path.name.split(".")[0]
        suffixes = "".join(self.path.suffixes[-2:])
        found = [p for p in self.path.parent.glob(f"{stem}_*_#*{suffixes}") if p.is_file()]
        return sorted(found, key=lambda p: (p.stat().st_mtime, p.name))

    def _prune(self, *, need_free: bool) -> None:
        """Delete the oldest rotated files over the budget / age (or while space is short)."""
        files = self.rotated_files()
        sizes = {p: p.stat().st_size for p in files}
        total = sum(sizes.values())
        now = time.time()
        for p in files:
            over = self.budget_bytes > 0 and total > self.budget_bytes
            old = self.max_age_s > 0 and now - p.stat().st_mtime > self.max_age_s
            short = need_free and self._disk_free(self.path.parent) < self.reserve_bytes
            if not (over or old or short):
                break
            try:
                p.unlink()
            except OSError as exc:
                self._failed(exc)
                continue
            total -= sizes[p]
            self.pruned += 1
            with contextlib.suppress(ValueError):
                self.rotated.remove(p)
            log.info("%s: pruned %s (recording budget)", self.path, p.name)

    def _check_disk(self) -> None:
        try:
            free = self._disk_free(self.path.parent)
        except OSError:
            return
        if free >= self.reserve_bytes:
            if self.paused:
                log.warning(
                    "%s: recording resumed (%d frames dropped)", self.path, self.dropped_disk_low
                )
            self.paused = False
            return
        self._prune(need_free=True)
        if self._disk_free(self.path.parent) < self.reserve_bytes and not self.paused:
            self.paused = True
            log.warning(
                "%s: less than %d bytes free: recording paused so saves find room",
                self.path,
                self.reserve_bytes,
            )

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
            "frames_lost": self.frames_lost,
            "rollover_failures": self.rollover_failures,
            "pruned": self.pruned,
            "dropped_disk_low": self.dropped_disk_low,
            "paused": self.paused,
            "timestamps_adjusted": self.timestamps_adjusted,
        }

    def stop(self) -> None:
        with self._lock:
            fh, self._fh = self._fh, None
            if fh is not None:
                fh.flush()
                os.fsync(fh.fileno())
                fh.close()


#: the recorder checks the free disk space every this many frames
DISK_CHECK_EVERY = 256


def _disk_free(folder: Path) -> int:
    return int(shutil.disk_usage(folder).free)


def recording_channel(can_cfg: CanConfig) -> str:
    """The interface name a bus recording writes: ``can.channel`` on SocketCAN, else can0."""
    return str(can_cfg.channel) if can_cfg.interface == "socketcan" else "can0"
