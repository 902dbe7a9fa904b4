"""``carslam run`` as systemd runs it: sd_notify READY/WATCHDOG/STOPPING, SIGTERM mid-save."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from carslam.io.mapfiles import load_map
from carslam.io.trajectory import read_trajectory_csv

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


def _start(tmp: Path, save_period_s: float) -> tuple[subprocess.Popen[bytes], socket.socket]:
    sock_path = tmp / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.2)
    cfg = tmp / "c.toml"
    cfg.write_text(
        "[slam]\nparticles = 4\nparticles_min = 2\nparticles_max = 8\n"
        f"[daemon]\nsave_period_s = {save_period_s}\n",
        encoding="utf-8",
    )
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path), WATCHDOG_USEC="400000")
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen(
        [
            sys.executable,
            str(HERE / "run_with_stm32.py"),
            f"sig-{os.getpid()}-{tmp.name}",
            "--",
            "run",
            "--config",
            str(cfg),
            "--interface",
            "virtual",
            "--channel",
            f"sig-{os.getpid()}-{tmp.name}",
            "--state-dir",
            str(tmp / "state"),
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    return proc, sock


def _read(sock: socket.socket, until: str, timeout_s: float) -> list[str]:
    got: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got += sock.recv(4096).decode().splitlines()
        except TimeoutError:
            continue
        if any(line.startswith(until) for line in got):
            return got
    raise AssertionError(f"no {until} within {timeout_s} s; got {got}")


@pytest.mark.slow
def test_sigterm_during_saves_leaves_loadable_files(tmp_path: Path) -> None:
    proc, sock = _start(tmp_path, save_period_s=0.2)
    try:
        notes = _read(sock, "READY=1", 120)
        assert "STATUS=loading SLAM kernels" in notes
        notes += _read(sock, "WATCHDOG=1", 5)
        state = tmp_path / "state"
        deadline = time.monotonic() + 20
        while not (state / "map.yaml").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.47)  # somewhere inside the 0.2 s save cycle
        proc.send_signal(signal.SIGTERM)
        notes += _read(sock, "STOPPING=1", 10)
        _out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err.decode()
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    occ, meta = load_map(state / "map.yaml")
    assert occ.size > 0 and meta.resolution_m > 0
    t, poses = read_trajectory_csv(state / "trajectory.csv")
    assert len(t) >= 2 and poses.shape == (len(t), 3)
    assert not [p.name for p in state.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_sigkill_during_saves_never_leaves_half_files(tmp_path: Path) -> None:
    proc, sock = _start(tmp_path, save_period_s=0.1)
    try:
        _read(sock, "READY=1", 120)
        state = tmp_path / "state"
        deadline = time.monotonic() + 20
        while not (state / "map.png").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.33)
        proc.kill()  # no cleanup at all
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    occ, _ = load_map(state / "map.yaml")  # the last complete save
    assert occ.size > 0
    read_trajectory_csv(state / "trajectory.csv")


def test_stale_temporaries_are_removed(tmp_path: Path) -> None:
    from carslam.daemon import atomic_write, remove_stale_temporaries

    (tmp_path / ".map.pgm.abc.tmp").write_bytes(b"half")
    (tmp_path / ".map-xyz").mkdir()
    atomic_write(tmp_path / "keep.txt", lambda p: p.write_text("whole"))
    removed = remove_stale_temporaries(tmp_path)
    assert len(removed) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
    assert (tmp_path / "keep.txt").read_text() == "whole"
