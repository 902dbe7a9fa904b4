"""Daemon benchmark: scan-to-pose latency, CPU at real time under a budget, start-up to READY.

Three measurements of :class:`carslam.daemon.Daemon` with the fake STM32 (CircleSource driving
its circle) in real time on a ``virtual`` bus, in this process:

Both live runs use the car's SLAM configuration: ``cpu_budget_cores = 0.5``,
``temporal_update_s = 0`` (every scan through the filter), ``threads = --threads`` (2).  The
filter's per-scan CPU is about budget / scan rate = 91 ms; the pose does not wait for all of
it: the previously most probable particle is matched first and its pose published at once
(:meth:`carslam.mapping.SlamFilter.process`), so the latency is one particle's match plus the
wait for the previous scan's round when that overran the scan period.  On a machine shared
with other loads the numbers include their contention (the load average is recorded).

``latency``
    From the moment the fake STM32 sends a revolution's *last* frame (its trailer) to the
    moment a ZeroMQ subscriber receives that scan's ``scan`` message carrying the SLAM pose
    (published right after the filter update, with the matching ``pose``).  p50 / p99 / max.
    Target: p99 <= 50 ms.
``cpu``
    The daemon's CPU use (process CPU minus the fake STM32's and the subscriber's threads, via
    psutil per-thread times) while it processes *every* scan (``temporal_update_s = 0``) with
    ``cpu_budget_cores = 0.5``.  Target: within the budget +-10 % (0.45..0.55 core) and no scan
    backlog (no scan dropped from the SLAM queue, queue empty at the end).
``ready``
    ``carslam run`` started as systemd does (``NOTIFY_SOCKET``) until it sends ``READY=1``: on
    the JIT (``CARSLAM_KERNELS=jit``) once with an empty numba cache (cold: the kernels
    compile) and once more with it (warm), and, when they are built, on the ahead-of-time
    kernels (nothing to compile).  Target (warm): <= 3 s.

    python -m bench.daemon [--seconds 30] [--skip-ready] [--skip-cpu] [--skip-latency]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can
import numpy as np
import psutil
import zmq

from bench._report import table, write_json
from carslam.transport.config import free_port_pair, local_endpoints
from firmware_protocol.bus import open_bus

TARGET_P99_S = 0.050
BUDGET_CORES = 0.5
TARGET_READY_S = 3.0
REPO = Path(__file__).resolve().parents[1]


class _Stm32Thread:
    """The fake STM32 in real time; records when each revolution's trailer went out."""

    def __init__(self, channel: str) -> None:
        from firmware_protocol.source import CircleSource
        from firmware_protocol.stm32 import Stm32Emulator

        self.bus = open_bus("virtual", channel)
        self.source = CircleSource(mode="circle", seed=5)
        self.emulator = Stm32Emulator(self.source)
        self.stop = threading.Event()
        self.trailers: dict[int, float] = {}
        self.native_id = 0
        self.thread = threading.Thread(target=self._run, name="bench-stm32", daemon=True)

    def _run(self) -> None:
        from firmware_protocol.stm32 import run_on_bus

        self.native_id = threading.get_native_id()

        def on_sent(msg: can.Message) -> None:
            if msg.arbitration_id == 0x202:
                self.trailers[msg.data[0]] = time.monotonic()

        run_on_bus(self.bus, self.emulator, self.stop, on_sent=on_sent)

    def __enter__(self) -> _Stm32Thread:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.bus.shutdown()


class _Subscriber:
    """A SUB in a thread: receive time of every scan message (by scan_id)."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.stop = threading.Event()
        self.received: list[tuple[int, float]] = []
        self.native_id = 0
        self.thread = threading.Thread(target=self._run, name="bench-sub", daemon=True)

    def _run(self) -> None:
        from carslam.transport import schema

        self.native_id = threading.get_native_id()
        ctx = zmq.Context()
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, schema.topic_prefix("scan"))
        sub.connect(self.endpoint)
        try:
            while not self.stop.is_set():
                if sub.poll(50):
                    data = sub.recv()
                    t = time.monotonic()
                    msg = schema.decode_pub(data, max_bytes=1 << 24)
                    if isinstance(msg, schema.ScanMsg):
                        self.received.append((msg.scan_id, t))
        finally:
            sub.close(0)
            ctx.term()

    def __enter__(self) -> _Subscriber:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5.0)


def _thread_cpu_s(native_ids: set[int]) -> tuple[float, float]:
    """(process CPU s, CPU s of the given threads)."""
    proc = psutil.Process()
    t = proc.cpu_times()
    total = t.user + t.system
    others = sum(th.user_time + th.system_time for th in proc.threads() if th.id in native_ids)
    return total, others


async def _live(seconds: float, *, slam: dict[str, Any], serve: bool) -> dict[str, Any]:
    """Run the daemon beside the fake STM32 for ``seconds``; measure latency and CPU."""
    from carslam.config import config_from_mapping
    from carslam.daemon import Daemon
    from carslam.teleop import TeleopCommand

    channel = f"bench-daemon-{os.getpid()}-{time.monotonic_ns()}"
    port = free_port_pair()
    pub, router = local_endpoints(port)
    cfg = config_from_mapping(
        {
            "can": {"interface": "virtual", "channel": channel},
            "slam": slam,
            "transport": {"pub_endpoint": pub, "router_endpoint": router},
            "daemon": {"save_period_s": 0.0},
        },
        "bench",
    )
    host_bus = open_bus("virtual", channel)
    state = Path(tempfile.mkdtemp(prefix="carslam-bench-"))
    daemon = Daemon(cfg, bus=host_bus, serve=serve, state_dir=state, save_on_exit=False)
    task = asyncio.create_task(daemon.run())
    await daemon.ready.wait()
    with _Stm32Thread(channel) as stm, _Subscriber(pub) as sub:
        throttle, steering = stm.source.circle_command()
        daemon.take_command(TeleopCommand(seq=0, enable=False))
        seq = 1
        await asyncio.sleep(1.0)  # warm-up: first scans, budget settles
        drops0 = daemon.counters.scans_dropped_queue
        to_slam0 = daemon.counters.scans_to_slam
        ids = {stm.native_id, sub.native_id}
        cpu0, others0 = _thread_cpu_s(ids)
        wall0 = time.monotonic()
        t_end = wall0 + seconds
        while time.monotonic() < t_end:
            daemon.take_command(
                TeleopCommand(seq=seq, throttle_pct=throttle, steering_pct=steering, enable=True)
            )
            seq += 1
            await asyncio.sleep(0.05)
        cpu1, others1 = _thread_cpu_s(ids)
        wall = time.monotonic() - wall0
        backlog = daemon.slam_pending()
        latencies = []
        for scan_id, t_rx in sub.received:
            t_tx = stm.trailers.get(scan_id)
            if t_tx is not None and 0 <= t_rx - t_tx < 2.0:
                latencies.append(t_rx - t_tx)
        stats = daemon.stats()
    daemon.request_stop()
    await task
    host_bus.shutdown()
    daemon_cpu = (cpu1 - cpu0) - (others1 - others0)
    lat = np.array(latencies) if latencies else np.array([np.nan])
    return {
        "seconds": wall,
        "cores": daemon_cpu / wall,
        "scans_to_slam": daemon.counters.scans_to_slam - to_slam0,
        "scans_dropped": daemon.counters.scans_dropped_queue - drops0,
        "backlog_at_end": backlog,
        "particles": stats["slam"]["particles"],
        "latency_n": len(latencies),
        "latency_p50_s": float(np.percentile(lat, 50)),
        "latency_p99_s": float(np.percentile(lat, 99)),
        "latency_max_s": float(np.max(lat)),
    }


def _ready_time(cache_dir: Path, kernels: str = "jit", timeout_s: float = 600.0) -> float:
    """Seconds from starting ``carslam run`` to its READY=1 (NUMBA_CACHE_DIR=cache_dir,
    CARSLAM_KERNELS=kernels)."""
    tmp = Path(tempfile.mkdtemp(prefix="carslam-ready-"))
    sock_path = tmp / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.1)
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path), NUMBA_CACHE_DIR=str(cache_dir))
    env["CARSLAM_KERNELS"] = kernels
    pub, router = local_endpoints(free_port_pair())
    cfg = tmp / "c.toml"
    cfg.write_text(
        f'[transport]\npub_endpoint = "{pub}"\nrouter_endpoint = "{router}"\n',
        encoding="utf-8",
    )
    cmd = [sys.executable, "-m", "carslam.cli", "run", "--config", str(cfg)]
    cmd += ["--interface", "virtual", "--channel", "bench-ready"]
    cmd += ["--state-dir", str(tmp / "state")]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        while time.monotonic() - t0 < timeout_s:
            try:
                data = sock.recv(4096).decode()
            except TimeoutError:
                if proc.poll() is not None:
                    err = proc.stderr.read().decode() if proc.stderr else ""
                    raise RuntimeError(f"carslam run exited {proc.returncode}: {err}") from None
                continue
            if "READY=1" in data.splitlines():
                return time.monotonic() - t0
        raise RuntimeError(f"no READY=1 within {timeout_s} s")
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        sock.close()


def _row(measure: str, value: float, unit: str, target: str, ok: object) -> dict[str, Any]:
    return {"measure": measure, "value": value, "unit": unit, "target": target, "ok": ok}


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.daemon", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="real-time run length")
    ap.add_argument(
        "--threads",
        type=int,
        default=2,
        help="[slam] threads (kernel threads; the car has 3 cores for carslam)",
    )
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--skip-ready", action="store_true")
    args = ap.parse_args(list(argv))
    rows: list[dict[str, Any]] = []
    payload: dict[str, Any] = {}
    ok = True
    # the car's configuration: a 0.5-core budget, every scan through the filter
    slam = {
        "cpu_budget_cores": BUDGET_CORES,
        "temporal_update_s": 0.0,
        "threads": args.threads,
        "particles_max": 1000,  # the budget, not the cap, chooses the count
    }
    payload["slam"] = slam
    payload["load_average_before"] = list(os.getloadavg())
    if not args.skip_latency:
        r = asyncio.run(_live(args.seconds, slam=slam, serve=True))
        payload["latency"] = r
        passed = r["latency_p99_s"] <= TARGET_P99_S
        ok &= passed
        rows.append(
            _row("scan last segment -> pose on ZMQ, p50", r["latency_p50_s"] * 1e3, "ms", "", "")
        )
        rows.append(
            _row(
                "scan last segment -> pose on ZMQ, p99",
                r["latency_p99_s"] * 1e3,
                "ms",
                "<= 50",
                passed,
            )
        )
        rows.append(
            _row(
                f"  (max; {r['latency_n']} scans, {r['particles']} particles)",
                r["latency_max_s"] * 1e3,
                "ms",
                "",
                "",
            )
        )
    if not args.skip_cpu:
        r = asyncio.run(_live(args.seconds, slam=slam, serve=True))
        payload["cpu"] = r
        within = abs(r["cores"] - BUDGET_CORES) <= 0.1 * BUDGET_CORES
        no_backlog = r["scans_dropped"] == 0 and r["backlog_at_end"] <= 1
        ok &= within and no_backlog
        rows.append(
            _row("daemon CPU, budget 0.5, every scan", r["cores"], "cores", "0.45..0.55", within)
        )
        rows.append(
            _row(
                f"  scans dropped from the SLAM queue (of {r['scans_to_slam']})",
                r["scans_dropped"],
                "scans",
                "0",
                no_backlog,
            )
        )
        rows.append(_row("  particles chosen by the budget", r["particles"], "", "", ""))
    if not args.skip_ready:
        cache = Path(tempfile.mkdtemp(prefix="carslam-numba-"))
        cold = _ready_time(cache)
        warm = _ready_time(cache)
        payload["ready"] = {"cold_s": cold, "warm_s": warm}
        passed = warm <= TARGET_READY_S
        ok &= passed
        rows.append(_row("start -> READY=1, JIT, cold numba cache", cold, "s", "", ""))
        rows.append(_row("start -> READY=1, JIT, warm numba cache", warm, "s", "<= 3", passed))
        import carslam.mapping.kernels  # noqa: F401  (importing it chooses the backend)
        from carslam.jit import backend_info

        info = backend_info("carslam.mapping.kernels")
        if info["backend"] == "aot":
            aot = _ready_time(Path(tempfile.mkdtemp(prefix="carslam-numba-")), kernels="aot")
            payload["ready"]["aot_s"] = aot
            rows.append(_row("start -> READY=1, AOT kernels", aot, "s", "<= 3", aot <= 3.0))
        else:
            payload["ready"]["aot"] = info["reason"]
    payload["load_average_after"] = list(os.getloadavg())
    print(table(rows, ["measure", "value", "unit", "target", "ok"]))
    print(
        f"load average before/after: {payload['load_average_before'][0]:.1f} / "
        f"{payload['load_average_after'][0]:.1f} on {os.cpu_count()} CPUs"
    )
    path = write_json("daemon", {**payload, "all_targets_met": bool(ok)})
    print(f"wrote {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
