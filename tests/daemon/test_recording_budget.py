"""The bus recording: a size/age budget with pruning, counted failures, and room for the saves.

The disk-full case runs on a simulated disk (a capacity and the bytes the folder holds; the
recorder's ``disk_free`` sees it): the recording must stop eating the space before a map save
needs it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import can
import numpy as np
import pytest

from carslam.daemon import RotatingCandumpRecorder, Snapshot, persist, save_snapshot


def _msg(i: int) -> can.Message:
    return can.Message(
        arbitration_id=0x100, data=bytes([i % 256] * 8), is_extended_id=False, timestamp=i * 1e-3
    )


def _du(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file() and not p.is_symlink())


def test_rotated_recordings_are_pruned_to_the_budget(tmp_path: Path) -> None:
    old = tmp_path / "bus_2020-01-01T000000_#001.log"  # an earlier run's, 10 days old
    old.write_text("(0.0) can0 100#00\n")
    ten_days = time.time() - 10 * 86400
    os.utime(old, (ten_days, ten_days))
    rec = RotatingCandumpRecorder(
        tmp_path / "bus.log", max_bytes=2000, budget_bytes=6000, max_age_s=7 * 86400
    )
    for i in range(2000):
        rec.on_message_received(_msg(i))
    rec.stop()
    rotated = rec.rotated_files()
    assert rec.rollovers > 10 and rec.pruned >= rec.rollovers - 3
    assert not old.exists()
    assert sum(p.stat().st_size for p in rotated) <= 6000
    assert rec.stats()["pruned"] == rec.pruned


def test_a_failed_rename_is_counted_and_later_frames_are_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    errors: list[Exception] = []
    rec = RotatingCandumpRecorder(tmp_path / "bus.log", max_bytes=500, on_error=errors.append)
    real = os.replace
    fail = {"n": 1}

    def flaky(a: object, b: object) -> None:
        if fail["n"]:
            fail["n"] -= 1
            raise OSError(30, "Read-only file system")
        real(a, b)  # type: ignore[arg-type]

    monkeypatch.setattr(persist.os, "replace", flaky)
    for i in range(100):
        rec.on_message_received(_msg(i))
    rec.stop()
    lines = sum(len(p.read_text().splitlines()) for p in rec.files())
    assert rec.rollover_failures == 1 and len(errors) == 1
    assert rec.frames == 100 and lines == 100  # nothing dropped after the failure


def test_disk_nearly_full_the_map_save_wins(tmp_path: Path) -> None:
    capacity = 1_000_000

    def disk_free(_folder: Path) -> int:
        return capacity - _du(tmp_path)

    rec = RotatingCandumpRecorder(
        tmp_path / "rec" / "bus.log",
        max_bytes=50_000,
        reserve_bytes=300_000,
        disk_free=disk_free,
    )
    for i in range(40_000):  # ~1.3 MB of candump lines: more than the disk holds
        rec.on_message_received(_msg(i))
    assert rec.pruned > 0 or rec.dropped_disk_low > 0
    rng = np.random.default_rng(0)
    occ = rng.choice(np.array([-1, 0, 100], np.int8), size=(300, 300))
    t = np.arange(500, dtype=np.float64)
    snap = Snapshot(occ, 0.05, (0.0, 0.0), t, np.zeros((500, 3)), np.zeros((500, 3)))
    save_snapshot(tmp_path / "state", snap)
    assert _du(tmp_path) <= capacity, "the save would not have fit"
    rec.stop()
