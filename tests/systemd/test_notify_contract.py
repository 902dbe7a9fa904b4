"""The daemon against the unit's Type=notify / WatchdogSec / NUMBA_CACHE_DIR contract.

``carslam run`` is started twice the way systemd starts it: with ``NOTIFY_SOCKET`` pointing at
a datagram socket of ours, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` set, and the same
``NUMBA_CACHE_DIR`` (the unit's ``CacheDirectory``).  Each run must send ``READY=1`` from its
main process (``NotifyAccess=main``: the kernel's SCM_CREDENTIALS say who sent it), ping
``WATCHDOG=1`` well within ``WATCHDOG_USEC``, and answer SIGTERM with ``STOPPING=1`` and exit 0
in time.  The second start must be READY sooner than the first: its kernels come from the
cache instead of being compiled again, which is what ``CacheDirectory=`` +
``NUMBA_CACHE_DIR`` in systemd/carslam.service are for.  That is the JIT path
(``CARSLAM_KERNELS=jit``); with the ahead-of-time kernels built (``python -m carslam.aot
build``) a start compiles nothing and writes nothing into the cache.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
WATCHDOG_USEC = 3_000_000
START_TIMEOUT_S = 240.0  # the unit's TimeoutStartSec is 300 s
STOP_TIMEOUT_S = 30.0  # the unit's TimeoutStopSec


@dataclass
class Run:
    pid: int
    ready_s: float = -1.0
    messages: list[tuple[float, int, str]] = field(default_factory=list)  # (t, sender pid, text)
    exit_code: int | None = None
    stop_s: float = -1.0

    def times(self, key: str) -> list[float]:
        return [t for t, _, m in self.messages if key in m.split("\n")]


@pytest.fixture
def notify_socket() -> Iterator[tuple[str, socket.socket]]:
    with tempfile.TemporaryDirectory(prefix="sdn.", dir="/tmp") as d:
        path = str(Path(d) / "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        sock.settimeout(0.5)
        yield path, sock
        sock.close()


def _recv(sock: socket.socket) -> tuple[int, str] | None:
    try:
        data, anc, _flags, _addr = sock.recvmsg(4096, socket.CMSG_SPACE(12))
    except TimeoutError:
        return None
    pid = -1
    for level, kind, value in anc:
        if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
            pid = struct.unpack("=iII", value[:12])[0]
    return pid, data.decode("utf-8", "replace")


def run_daemon(
    sock_path: str, sock: socket.socket, state: Path, cache: Path, kernels: str = "jit"
) -> Run:
    carslam = Path(sys.executable).with_name("carslam")
    env = dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC=str(WATCHDOG_USEC))
    env["NUMBA_CACHE_DIR"] = str(cache)
    env["CARSLAM_KERNELS"] = kernels
    # as systemd: WATCHDOG_PID is the main process's pid (exec keeps the shell's)
    argv = [str(carslam), "run", "--interface", "virtual", "--channel", f"notify-{os.getpid()}"]
    argv += ["--state-dir", str(state)]
    script = 'export WATCHDOG_PID=$$; exec "$@"'
    t0 = time.monotonic()
    proc = subprocess.Popen(["/bin/sh", "-c", script, "sh", *argv], env=env, cwd=state.parent)
    run = Run(pid=proc.pid)
    try:
        deadline = t0 + START_TIMEOUT_S
        while time.monotonic() < deadline and proc.poll() is None:
            got = _recv(sock)
            if got is None:
                continue
            run.messages.append((time.monotonic() - t0, *got))
            if run.ready_s < 0 and "READY=1" in got[1].split("\n"):
                run.ready_s = time.monotonic() - t0
            if run.ready_s >= 0 and time.monotonic() - t0 > run.ready_s + 2 * WATCHDOG_USEC / 1e6:
                break
        proc.send_signal(signal.SIGTERM)
        t_stop = time.monotonic()
        while proc.poll() is None and time.monotonic() - t_stop < STOP_TIMEOUT_S:
            got = _recv(sock)
            if got is not None:
                run.messages.append((time.monotonic() - t0, *got))
        run.stop_s = time.monotonic() - t_stop
        while (got := _recv(sock)) is not None:
            run.messages.append((time.monotonic() - t0, *got))
        run.exit_code = proc.poll()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return run


@pytest.mark.slow
def test_ready_watchdog_stopping_and_a_warm_restart(notify_socket, tmp_path: Path) -> None:
    if shutil.which("carslam", path=str(Path(sys.executable).parent)) is None:
        pytest.skip("the carslam entry point is not installed in this venv")
    path, sock = notify_socket
    cache = tmp_path / "numba-cache"
    runs = []
    for i in range(2):
        state = tmp_path / f"state{i}"
        runs.append(run_daemon(path, sock, state, cache))
    for i, run in enumerate(runs):
        where = f"start {i + 1}: {run.messages}"
        assert run.ready_s > 0, f"no READY=1 within {START_TIMEOUT_S} s; {where}"
        # NotifyAccess=main: every message comes from the main process
        assert {pid for _, pid, _ in run.messages} == {run.pid}, where
        pings = [t for t in run.times("WATCHDOG=1") if t >= run.ready_s]
        assert len(pings) >= 2, where
        gaps = [b - a for a, b in itertools.pairwise(pings)]
        assert max(gaps, default=0.0) < WATCHDOG_USEC / 1e6, where
        assert run.times("STOPPING=1"), where
        assert run.exit_code == 0 and run.stop_s < STOP_TIMEOUT_S, where
    print(f"READY after {runs[0].ready_s:.1f} s (cold cache), {runs[1].ready_s:.1f} s (warm)")
    assert any(cache.rglob("*.nbi")), "the kernels were not cached in NUMBA_CACHE_DIR"
    assert runs[1].ready_s < runs[0].ready_s


@pytest.mark.slow
def test_ahead_of_time_kernels_start_without_compiling(notify_socket, tmp_path: Path) -> None:
    """With the AOT module built and current, ``carslam run`` is READY without numba compiling
    (or caching) anything, and keeps the watchdog and SIGTERM contract."""
    import carslam.mapping.kernels  # noqa: F401  (importing it chooses the backend)
    from carslam.jit import backend_info

    if shutil.which("carslam", path=str(Path(sys.executable).parent)) is None:
        pytest.skip("the carslam entry point is not installed in this venv")
    info = backend_info("carslam.mapping.kernels")
    if info["backend"] != "aot":
        pytest.skip(f"no usable AOT kernels (`make kernels`): {info['reason']}")
    path, sock = notify_socket
    cache = tmp_path / "numba-cache"
    run = run_daemon(path, sock, tmp_path / "state", cache, kernels="aot")
    where = f"{run.messages}"
    assert run.ready_s > 0, f"no READY=1 within {START_TIMEOUT_S} s; {where}"
    assert [t for t in run.times("WATCHDOG=1") if t >= run.ready_s], where
    assert run.exit_code == 0 and run.times("STOPPING=1"), where
    assert not any(cache.rglob("*.nbi")), "a kernel was JIT-compiled despite the AOT module"
