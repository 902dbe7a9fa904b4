"""The daemon end to end on a real SocketCAN bus, as separate processes: runs in the UML guest.

On ``vcan0``, each in its own process, as on the car:

- ``carslam run --config carslam.toml`` (the daemon; a small test config: 4 particles, its
  ZeroMQ streams on 127.0.0.1, teleop on, ``NOTIFY_SOCKET`` pointing at a socket of this
  module, so ``READY=1`` is seen as systemd would see it);
- ``carslam fake-stm32 --source circle --n-bins 90 --record DIR --faults silence=D@S``: the
  fake STM32 with its built-in car (obeying the bus's DRIVE_CMD, its ground truth recorded);
  SIGUSR1 resets it, the fault SPEC silences the board mid-drive.  (``carslam sim --bus``, the
  full simulator, needs more CPU than the one-CPU guest has beside the daemon: it fell 20 s
  behind real time there.)
- ``tests/hil/daemon_client.py``: a teleop client (a StreamClient), driving a shuttle at 20 Hz;
- ``candump -l vcan0``: every frame, the record the checks read; its DRIVE_CMD lines are decoded
  afterwards by ``python -m cantools decode dbc/carslam.dbc`` too.

One session, timed on the fake STM32's clock (emulator seconds since its first frame):
client A drives; the STM32 is reset after ``RESET_AT_S`` and the board is silent from
``SILENCE_AT_S`` for ``SILENCE_S``; client A is SIGKILLed; client B drives; the daemon is
SIGKILLed while it drives (the fake STM32's own 200 ms deadman must stop the car); a second
daemon starts (re-arm required), client B re-arms and drives, presses the e-stop, the daemon is
SIGKILLed again; a third daemon starts with the e-stop latched although client B tries to drive.
The tests below judge what the bus, the clients and the daemons recorded.  The same scenarios
on python-can's virtual bus, in one process: tests/daemon/test_safety.py and
test_reliability.py.  Not collected on the host; see tests/hil/test_hil_vcan.py.  Everything a
session records stays in its folder (with ``session.json``, the times of its steps):
``CARSLAM_HIL_DAEMON_SESSION=<folder> pytest tests/hil/guest_daemon.py`` judges it again, no
guest needed.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "carslam.dbc"
CHANNEL = os.environ.get("CARSLAM_TEST_CHANNEL", "vcan0")
CAPTURE_RCVBUF_BYTES = 8 * 1024 * 1024
#: judge a recorded session (the folder a run left, with its session.json) instead of running one
RECORDED_ENV = "CARSLAM_HIL_DAEMON_SESSION"
#: the same for guest_explore.py's session (it imports this module's helpers)
EXPLORE_RECORDED_ENV = "CARSLAM_HIL_EXPLORE_SESSION"
pytestmark = pytest.mark.hil

sys.path.insert(0, str(REPO / "tests" / "stm32"))
from stm32_helpers import wait_for_raw_receivers  # noqa: E402

if (
    not os.path.exists(f"/sys/class/net/{CHANNEL}")
    and os.environ.get("CARSLAM_UML_GUEST") != "1"
    and not os.environ.get(RECORDED_ENV)
    and not os.environ.get(EXPLORE_RECORDED_ENV)
):
    pytest.skip(
        f"no {CHANNEL} here: run in a guest, python tools/uml/umlcan.py -- pytest {__file__}",
        allow_module_level=True,
    )

from carslam.transport.config import free_port_pair  # noqa: E402
from firmware_protocol import codec  # noqa: E402
from firmware_protocol.frames import FaultFlag, HostState, Stm32State  # noqa: E402

DRIVE_CMD, HEARTBEAT, STATUS, ODOMETRY = 0x080, 0x090, 0x0A0, 0x100
#: the fault SPEC's times, emulator seconds
#: (the reset is a signal sent once the car drives after RESET_AT_S; the silence is in the
#: fake STM32's fault SPEC: the session fails, saying so, if the re-arm after the reset is later)
RESET_AT_S, SILENCE_AT_S, SILENCE_S = 6.0, 15.0, 2.0
#: client A is killed at this emulator time (driving by then); the daemon no earlier than this
KILL_CLIENT_AT_S, KILL_DAEMON_AT_S = 20.0, 24.0
THROTTLE_PCT, STEERING_PCT = 15, 40
#: lidar bins a revolution: 45 (17 frames a revolution, ~270 frames/s on the bus in all, the
#: host's included) rather than the car's 360 (~850 frames/s): in the one-CPU guest, where
#: every system call traps into the UML kernel, each frame costs its sender and every reader
#: system calls (the guest spent twice as long in the kernel as in user space at 90 bins, the
#: fake STM32 and the daemon ~45 % and ~60 % of the CPU each)
N_BINS = 45
#: the bounds the tests state
CLIENT_STOP_S = 0.25  # client killed -> throttle 0 on the bus (teleop.deadman_s)
FIRMWARE_DEADMAN_S = 0.2
STATUS_PERIOD_S = 0.1
MAX_POSE_ERROR_M = 0.3  # client's pose vs the simulator's truth (anchored at the first pose)
#: scheduling priorities (nice) in the one-CPU guest, standing for the machines each process
#: runs on: the car (the daemon; the STM32, a microcontroller of its own; the bus analyser
#: candump) before the laptop (the clients).  With everything at nice 0 the clients' share
#: left the fake STM32 seconds behind its schedule: it read the daemon's commands up to 1 s
#: late and tripped its deadman on them, a fault of the test bench, not of the daemon
NICE_CAR, NICE_LAPTOP = -5, 5

CONFIG = """\
[can]
interface = "socketcan"
channel = "{channel}"
[slam]
particles = 4
particles_min = 2
particles_max = 8
[transport]
pub_endpoint = "tcp://127.0.0.1:{port}"
router_endpoint = "tcp://127.0.0.1:{router}"
teleop_enabled = true
[daemon]
diag_period_s = 0.5
save_period_s = 60.0
"""


def cpu_s(proc: subprocess.Popen[bytes]) -> float | None:
    """CPU seconds (user + system) ``proc`` has used so far; None once it has been reaped."""
    try:
        fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bin_path(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


class Notifications:
    """A ``NOTIFY_SOCKET`` of our own: what a daemon tells systemd, with arrival times."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.items: list[tuple[float, str]] = []
        self.closed = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.closed:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.time()
            for line in data.decode("utf-8", "replace").splitlines():
                self.items.append((now, line))

    def first(self, line: str) -> float | None:
        return next((t for t, text in self.items if text == line), None)

    def close(self) -> None:
        self.closed = True
        self.thread.join(timeout=2)
        self.sock.close()


class BusWatcher:
    """One frame id (a kernel filter), decoded on a thread of its own, to time the session live:
    ``items`` holds :meth:`row` of every such frame, in bus order."""

    frame_id: int

    def __init__(self) -> None:
        from firmware_protocol.bus import open_bus

        self.bus = open_bus(
            "socketcan", CHANNEL, can_filters=[{"can_id": self.frame_id, "can_mask": 0x7FF}]
        )
        self.items: list[Any] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def row(self, timestamp: float, frame: Any) -> Any:
        raise NotImplementedError

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.2)
            if msg is None or msg.arbitration_id != self.frame_id:
                continue
            self.items.append(self.row(msg.timestamp, codec.decode(msg)))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        self.bus.shutdown()


class StatusWatcher(BusWatcher):
    """STM32_STATUS only (10 frames/s): ``items`` are (timestamp, state, fault flags)."""

    frame_id = STATUS

    def row(self, timestamp: float, frame: Any) -> tuple[float, int, int]:
        return (timestamp, int(frame.state), int(frame.fault_flags))

    @property
    def epoch(self) -> float | None:
        return self.items[0][0] if self.items else None

    def emulator_s(self) -> float:
        return time.time() - self.epoch if self.epoch is not None else -1.0

    def state_since(self, t: float) -> list[int]:
        return [s for ts, s, _ in self.items if ts >= t]


def wait_until(cond: Callable[[], object], timeout_s: float, what: str, alive: Any = ()) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        for proc in alive:
            assert proc.poll() is None, f"{what}: {proc.args[:3]} exited with {proc.returncode}"
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s:g} s"
        time.sleep(0.05)


@dataclass
class Daemon:
    proc: subprocess.Popen[bytes]
    notify: Notifications
    log: Path
    started: float
    ready: float | None = None
    killed: float | None = None


@dataclass
class DaemonRun:
    """A daemon of the session as recorded (wall-clock times)."""

    started: float
    ready: float | None
    killed: float | None
    log: str


@dataclass
class Session:
    out: Path
    epoch: float
    messages: list[can.Message]
    decoded: str
    clients: dict[str, list[dict[str, Any]]]
    daemons: list[DaemonRun]
    status: list[tuple[float, int, int]]
    times: dict[str, float]
    stm32_report: dict[str, Any]
    truth: Any
    stats: dict[str, Any]

    def frames(self, frame_id: int, t0: float = 0.0, t1: float = float("inf")) -> list[Any]:
        return [
            (m.timestamp, codec.decode(m))
            for m in self.messages
            if m.arbitration_id == frame_id and t0 <= m.timestamp <= t1
        ]

    def client(self, name: str, kind: str) -> list[dict[str, Any]]:
        return [r for r in self.clients[name] if r["k"] == kind]


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break  # the last line of a killed client may be cut
    return out


class Processes:
    """A session's processes (both guest modules): each started in ``out`` with its output in a
    log and a nice value, its CPU seconds noted (``cpu``, by log name) before it ends."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.procs: list[subprocess.Popen[bytes]] = []
        self.cpu: dict[str, float | None] = {}
        self._names: dict[int, str] = {}

    def start(
        self, argv: list[str], log: Path, nice: int = 0, **kw: Any
    ) -> subprocess.Popen[bytes]:
        with log.open("wb") as fh:
            proc = subprocess.Popen(
                argv,
                stdout=fh,
                stderr=subprocess.STDOUT,
                cwd=self.out,
                preexec_fn=(lambda: os.nice(nice)) if nice else None,
                **kw,
            )
        self.procs.append(proc)
        self._names[proc.pid] = log.stem
        return proc

    def start_daemon(self, cfg: Path, n: int) -> Daemon:
        """``carslam run --config cfg`` (the n-th daemon of the session), its READY=1 seen on a
        ``NOTIFY_SOCKET`` of ours, its loop's hold-ups traced in its log."""
        notify = Notifications(self.out / f"notify{n}.sock")
        env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), PYTHONUNBUFFERED="1")
        # who held the loop up, in the log (a beat every 30 ms: a turn of the loop each)
        env.setdefault("CARSLAM_STALL_TRACE_MS", "120")
        state = str(self.out / "state")
        argv = [bin_path("carslam"), "run", "--config", str(cfg), "--state-dir", state]
        log = self.out / f"daemon{n}.log"
        return Daemon(self.start(argv, log, nice=NICE_CAR, env=env), notify, log, time.time())

    def note_cpu(self, proc: subprocess.Popen[bytes]) -> None:
        self.cpu[self._names[proc.pid]] = cpu_s(proc)

    def note_cpu_of_running(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                self.note_cpu(proc)

    def sigkill(self, proc: subprocess.Popen[bytes]) -> float:
        """SIGKILL ``proc``; the time just before the signal was sent."""
        self.note_cpu(proc)
        t = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        return t


def recorded_or_run(
    tmp_path_factory: pytest.TempPathFactory,
    recorded_env: str,
    name: str,
    run: Callable[[Path], None],
    clients: tuple[str, ...] = ("a", "b"),
) -> Session:
    """A session of this module or guest_explore.py: the recorded folder ``$recorded_env``
    judged again (e.g. on a laptop), else ``run`` in a new folder ``name<N>``."""
    recorded = os.environ.get(recorded_env)
    if recorded:
        return load_session(Path(recorded), clients=clients)
    out = tmp_path_factory.mktemp(name)
    run(out)
    return load_session(out, clients=clients)


def write_config(out: Path, template: str) -> tuple[Path, str]:
    """``template`` (a daemon config with ``{channel}``, ``{port}``, ``{router}``) on free
    ports as ``out/carslam.toml``; that path and the daemon's PUB endpoint."""
    port = free_port_pair()
    cfg = out / "carslam.toml"
    cfg.write_text(template.format(channel=CHANNEL, port=port, router=port + 1), encoding="utf-8")
    return cfg, f"tcp://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    return recorded_or_run(tmp_path_factory, RECORDED_ENV, "daemon", run_session)


def run_session(out: Path) -> None:
    """Run the session (module docstring) with everything it records in ``out``."""
    cfg, pub = write_config(out, CONFIG)
    ps = Processes(out)
    start, sigkill = ps.start, ps.sigkill
    times: dict[str, float] = {}
    daemons: list[Daemon] = []
    rcvbuf = ["-r", str(CAPTURE_RCVBUF_BYTES)]

    def start_daemon() -> Daemon:
        d = ps.start_daemon(cfg, len(daemons) + 1)
        daemons.append(d)
        return d

    def wait_ready(d: Daemon) -> None:
        wait_until(lambda: d.notify.first("READY=1"), 120, "daemon READY=1", alive=[d.proc])
        d.ready = d.notify.first("READY=1")

    def client(name: str, *extra: str) -> subprocess.Popen[bytes]:
        argv = [sys.executable, str(REPO / "tests" / "hil" / "daemon_client.py"), "--pub", pub,
                "--log", str(out / f"client_{name}.jsonl"), "--throttle", str(THROTTLE_PCT),
                "--steering", str(STEERING_PCT), *extra]  # fmt: skip
        return start(argv, out / f"client_{name}.log", nice=NICE_LAPTOP)

    watcher: StatusWatcher | None = None
    logger = stm = None
    try:
        logger = start(["candump", *rcvbuf, "-l", CHANNEL], out / "candump-l.out", nice=NICE_CAR)
        wait_for_raw_receivers(CHANNEL, 1)
        watcher = StatusWatcher()
        d1 = start_daemon()
        wait_ready(d1)
        # client A first (connected, re-armed): the fault times are the fake STM32's clock;
        # client B starts now too, paused (a Python start-up takes seconds on the guest's CPU)
        a = client("a")
        b = client("b", "--paused")
        log_a = out / "client_a.jsonl"
        wait_until(
            lambda: log_a.is_file() and b'"k": "diag"' in log_a.read_bytes(),
            60,
            "client A connected",
            alive=[d1.proc, a],
        )
        faults = f"silence={SILENCE_S:g}@{SILENCE_AT_S:g}"
        stm_argv = [bin_path("carslam"), "fake-stm32", "--interface", "socketcan", "--channel",
                    CHANNEL, "--source", "circle", "--n-bins", str(N_BINS), "--seed", "1",
                    "--faults", faults, "--record", str(out / "rec"),
                    "--report", str(out / "stm32.json")]  # fmt: skip
        stm = start(stm_argv, out / "stm32.out", nice=NICE_CAR)
        times["stm32_started"] = time.time()
        wait_until(lambda: watcher.epoch, 60, "the fake STM32's first STATUS", alive=[stm])
        alive = [stm, d1.proc, a, b]
        at = watcher.emulator_s
        wait_until(lambda: at() >= RESET_AT_S, 60, "client A's drive", alive=alive)
        wait_until(
            lambda: watcher.items[-1][1] == Stm32State.DRIVING, 20, "driving before the reset"
        )
        times["stm32_reset"] = time.time()
        stm.send_signal(signal.SIGUSR1)  # the fake STM32 resets (as a brown-out would)
        t_reset = times["stm32_reset"]
        wait_until(
            lambda: Stm32State.DRIVING in watcher.state_since(t_reset + 0.3),
            20,
            "client A re-armed after the reset",
            alive=alive,
        )
        assert at() < SILENCE_AT_S, f"the session is late: {at():.1f} s at the silence"
        wait_until(lambda: at() >= KILL_CLIENT_AT_S, 60, "client A's drive", alive=alive)
        wait_until(
            lambda: watcher.items[-1][1] == Stm32State.DRIVING, 10, "driving before the kill"
        )
        t_kill = times["client_a_killed"] = sigkill(a)
        b.send_signal(signal.SIGUSR2)  # client B connects and drives
        alive = [stm, d1.proc, b]
        wait_until(lambda: at() >= KILL_DAEMON_AT_S, 60, "client B's start", alive=alive)
        wait_until(
            lambda: (
                Stm32State.DRIVING in watcher.state_since(t_kill + 1.0)
                and watcher.items[-1][1] == Stm32State.DRIVING
            ),
            30,
            "client B driving",
            alive=alive,
        )
        d1.killed = sigkill(d1.proc)
        d2 = start_daemon()
        wait_ready(d2)
        alive = [stm, d2.proc, b]
        assert d2.ready is not None
        ready2 = d2.ready
        wait_until(
            lambda: Stm32State.DRIVING in watcher.state_since(ready2),
            30,
            "client B re-armed the second daemon",
            alive=alive,
        )
        times["estop_pressed"] = time.time()
        b.send_signal(signal.SIGUSR1)
        wait_until(lambda: (out / "state" / "estop.json").is_file(), 10, "estop.json", alive=alive)
        wait_until(lambda: watcher.items[-1][1] == Stm32State.FAILSAFE, 5, "the e-stop on the bus")
        d2.killed = sigkill(d2.proc)
        time.sleep(0.2)
        b.send_signal(signal.SIGUSR2)  # client B tries to drive (and to re-arm) again
        d3 = start_daemon()
        wait_ready(d3)
        time.sleep(4.0)
        times["end"] = time.time()
        ps.note_cpu_of_running()
        for proc in (b, d3.proc, stm):
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
        times["stm32_rc"] = float(stm.returncode)
        times["daemon3_rc"] = float(d3.proc.returncode)
        time.sleep(0.3)
    finally:
        record = {"times": times, "status": watcher.items if watcher is not None else []}
        end_session(ps, logger, daemons, [watcher], record)


def end_session(
    ps: Processes,
    logger: subprocess.Popen[bytes] | None,
    daemons: list[Daemon],
    watchers: list[Any],
    record: dict[str, Any],
) -> None:
    """A session's end (this module's and guest_explore.py's): the watchers closed, every
    process still running stopped (candump, ``logger``, by SIGINT: it then writes out its
    log; the fake STM32 by SIGTERM: its report and recording's meta.json; the rest by
    SIGKILL), the daemons' notify sockets closed, and ``record`` with the processes' CPU
    seconds and the daemons' times written to ``session.json``."""
    for watcher in watchers:
        if watcher is not None:
            watcher.close()
    for proc in ps.procs:  # (a session that failed early: what its processes used until then)
        if proc.poll() is None and ps._names[proc.pid] not in ps.cpu:
            ps.note_cpu(proc)
    for proc in reversed(ps.procs):
        if proc.poll() is None:  # (the fake STM32 by SIGTERM: it writes its report and meta)
            stm32 = ps._names[proc.pid] == "stm32"
            proc.send_signal(
                signal.SIGINT if proc is logger else signal.SIGTERM if stm32 else signal.SIGKILL
            )
    for proc in ps.procs:
        proc.wait(timeout=60)
    for d in daemons:
        d.notify.close()
    record["cpu_s"] = ps.cpu
    record["daemons"] = [
        {"started": d.started, "ready": d.ready, "killed": d.killed, "log": d.log.name}
        for d in daemons
    ]
    (ps.out / "session.json").write_text(json.dumps(record, indent=1), encoding="utf-8")


def print_cpu(session: Session) -> None:
    """Each process's CPU seconds in the session (the first thing to look at when a bound
    failed: a guest whose processes need more CPU than it has cannot keep real time)."""
    cpu = json.loads((session.out / "session.json").read_text())["cpu_s"]
    wall = session.times["end"] - session.epoch
    print(f"CPU seconds in {wall:.0f} s: " + ", ".join(f"{k} {v:.1f}" for k, v in cpu.items() if v))


def load_session(out: Path, clients: tuple[str, ...] = ("a", "b")) -> Session:
    record = json.loads((out / "session.json").read_text(encoding="utf-8"))
    logs = sorted(out.glob("candump-*.log"))
    assert len(logs) == 1, f"candump -l wrote {logs}"
    with can.CanutilsLogReader(str(logs[0])) as reader:
        messages = list(reader)
    # the log's DRIVE_CMD lines through the cantools CLI (it reads candump -l lines too)
    drive_lines = [ln for ln in logs[0].read_text().splitlines() if f" {DRIVE_CMD:03X}#" in ln]
    decoded = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(DBC)],
        input="\n".join(drive_lines).encode() + b"\n",
        capture_output=True,
        timeout=300,
        check=True,
    ).stdout.decode()
    from firmware_protocol.recording import Recording

    report_path = out / "stm32.json"
    summary = json.loads(report_path.read_text()) if report_path.is_file() else {}
    stats_path = out / "state" / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    status = [tuple(x) for x in record["status"]]
    assert status, "the fake STM32 sent no STATUS"
    return Session(
        out=out,
        epoch=status[0][0],
        messages=messages,
        decoded=decoded,
        clients={n: read_jsonl(out / f"client_{n}.jsonl") for n in clients},
        daemons=[DaemonRun(**d) for d in record["daemons"]],
        status=status,  # type: ignore[arg-type]
        times=record["times"],
        stm32_report=summary,
        truth=Recording.open(out / "rec").truth,
        stats=stats,
    )


def _max_gap(ts: list[float]) -> float:
    return max((b - a for a, b in itertools.pairwise(ts)), default=float("inf"))


def test_the_session_ran(session: Session) -> None:
    assert session.times["stm32_rc"] == 0, (session.out / "stm32.out").read_text()[-2000:]
    assert session.times["daemon3_rc"] == 0, (session.out / session.daemons[2].log).read_text()
    for d in session.daemons:
        assert d.ready is not None
    print(
        "daemon READY after "
        + ", ".join(f"{d.ready - d.started:.1f} s" for d in session.daemons if d.ready)
    )
    print_cpu(session)


def _steady(session: Session, n: int) -> tuple[float, float]:
    """Daemon ``n``'s window from READY=1 + 1 s (half its life if it was shorter) to its kill
    (or the session's end)."""
    d = session.daemons[n]
    assert d.ready is not None
    end = d.killed or session.times["end"]
    return d.ready + min(1.0, (end - d.ready) / 2), end


def pose_error(session: Session, poses: list[dict[str, Any]]) -> Any:
    """The client's poses against the simulator's truth (anchored at the client's first pose)."""
    from carslam.evaluate.truth import evaluate_truth

    t_est = np.array([p["t_s"] for p in poses])
    est = np.array([(p["x"], p["y"], p["yaw"]) for p in poses])
    truth = session.truth
    assert truth is not None and len(truth) > 100
    poses_truth = np.column_stack([truth["x"], truth["y"], truth["yaw"]]).astype(np.float64)
    return evaluate_truth(t_est, est, np.asarray(truth["t"], dtype=np.float64), poses_truth)


def test_map_and_pose_reach_the_client(session: Session) -> None:
    maps = session.client("a", "map")
    assert maps, "client A assembled no map"
    assert maps[-1]["known"] > 2000 and maps[-1]["occupied"] > 200, maps[-1]
    silence = session.epoch + SILENCE_AT_S
    poses = [p for p in session.client("a", "pose") if p["t_s"] < silence]
    assert len(poses) > 50, f"{len(poses)} poses"
    res = pose_error(session, poses)
    print(
        f"client A pose vs truth: {res.matched_poses} poses, mean {res.avg_position_error_m:.3f} m,"
        f" max {res.max_position_error_m:.3f} m, ATE RMSE {res.ate_rmse_m:.3f} m, yaw "
        f"{res.avg_yaw_error_deg:.2f} deg"
    )
    assert res.matched_poses > 50
    assert res.max_position_error_m <= MAX_POSE_ERROR_M, res


def test_client_commands_are_drive_cmd_frames_on_the_bus(session: Session) -> None:
    db = cantools.database.load_file(str(DBC))
    drive = [m for m in session.messages if m.arbitration_id == DRIVE_CMD]
    decoded = [db.decode_message(DRIVE_CMD, bytes(m.data), decode_choices=False) for m in drive]
    driving = [d for d in decoded if d["enable"] == 1]
    assert driving, "no DRIVE_CMD with enable = 1"
    assert {int(d["throttle"]) for d in driving} <= {THROTTLE_PCT, -THROTTLE_PCT, 0}
    assert {int(d["throttle"]) for d in driving} >= {THROTTLE_PCT, -THROTTLE_PCT}
    assert {int(d["steering"]) for d in driving} == {STEERING_PCT}
    # the CLI decoder names every DRIVE_CMD frame candump -l logged
    assert session.decoded.count("DRIVE_CMD(") == len(drive), (len(drive), session.decoded[-500:])
    assert "enable: enabled" in session.decoded and f"throttle: {THROTTLE_PCT} %" in session.decoded


def test_the_simulated_car_moves(session: Session) -> None:
    truth = session.truth
    t0, t1 = session.epoch, session.times["client_a_killed"]
    sel = (truth["t"] >= t0) & (truth["t"] <= t1)
    xy = np.column_stack([truth["x"][sel], truth["y"][sel]])
    path_m = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
    print(f"client A drove the car {path_m:.2f} m")
    assert path_m > 1.0
    speeds = [f.wheel_speed for _, f in session.frames(ODOMETRY, t0, t1)]
    assert max(speeds) >= 20  # cm/s: 15 % throttle is ~0.36 m/s


def test_killing_the_client_stops_the_car_within_250_ms(session: Session) -> None:
    t_kill = session.times["client_a_killed"]
    last_cmd = max(c["wall"] for c in session.client("a", "cmd"))
    # the kill's time is taken just before the signal is sent: on a busy guest the client may
    # log one more command before the signal lands (the stop is timed from that command)
    assert last_cmd <= t_kill + 0.1
    before = [f for t, f in session.frames(DRIVE_CMD, t_kill - 0.1, t_kill)]
    assert before and before[-1].enable and before[-1].throttle != 0, "not driving at the kill"
    stop = next(t for t, f in session.frames(DRIVE_CMD, t_kill) if f.throttle == 0)
    print(
        f"client killed: throttle 0 on the bus {1000 * (stop - last_cmd):.0f} ms after its last "
        f"command ({1000 * (stop - t_kill):.0f} ms after the SIGKILL)"
    )
    ticks = [t for t, _ in session.frames(DRIVE_CMD, last_cmd - 0.1, stop)]
    assert stop - last_cmd <= CLIENT_STOP_S, (
        f"throttle 0 {1000 * (stop - last_cmd):.0f} ms after the last command; DRIVE_CMD every "
        f"up to {1000 * _max_gap(ticks):.0f} ms meanwhile (the deadman is timed on the daemon's "
        "loop: a loop held up by a starved CPU stops the car that much later)"
    )
    # and it stays stopped until client B drives
    b_first = min(c["wall"] for c in session.client("b", "cmd"))
    assert all(f.throttle == 0 for _, f in session.frames(DRIVE_CMD, stop, b_first))


def assert_stm32_deadman_after_kill(
    session: Session, killed: float | None, until: float | None, what: str, settle_s: float = 1.0
) -> None:
    """The daemon SIGKILLed at ``killed`` while ``what`` drove: its last DRIVE_CMD drove, the
    fake STM32 reported FAILSAFE + cmd_timeout 200 ms (its deadman) to 200 ms + a STATUS period
    (+ 50 ms) after it and counted the trip, and the car stood still from ``settle_s`` after it
    to ``until``."""
    assert killed is not None and until is not None
    drive = session.frames(DRIVE_CMD, killed - 1.0, killed + 0.02)
    t_last, last = drive[-1]
    assert last.enable and last.throttle != 0, f"{what} was not driving when the daemon died"
    failsafe = [
        t
        for t, state, flags in session.status
        if t > t_last and state == Stm32State.FAILSAFE and flags & FaultFlag.CMD_TIMEOUT
    ]
    assert failsafe, "the fake STM32 never reported its deadman"
    print(f"daemon SIGKILLed: STM32 FAILSAFE (cmd_timeout) {1000 * (failsafe[0] - t_last):.0f} ms")
    assert failsafe[0] - t_last >= FIRMWARE_DEADMAN_S - 0.01
    assert failsafe[0] - t_last <= FIRMWARE_DEADMAN_S + STATUS_PERIOD_S + 0.05
    truth = session.truth
    sel = (truth["t"] >= t_last + settle_s) & (truth["t"] <= until)
    moved_m = float(np.ptp(truth["x"][sel]) + np.ptp(truth["y"][sel]))
    assert sel.sum() > 50 and moved_m < 0.01, f"the car still moved {moved_m:.3f} m"
    assert session.stm32_report["emulator"]["deadman_trips"] >= 1


def test_sigkill_of_the_daemon_trips_the_stm32_deadman(session: Session) -> None:
    # standing until the second daemon is ready
    d1, d2 = session.daemons[0], session.daemons[1]
    assert_stm32_deadman_after_kill(session, d1.killed, d2.ready, "the car")


def test_a_restarted_daemon_needs_a_rearm(session: Session) -> None:
    d2 = session.daemons[1]
    assert d2.ready is not None and d2.killed is not None
    diags = [r for r in session.client("b", "diag") if d2.ready - 1 <= r["wall"] <= d2.killed]
    assert diags and diags[0]["data"]["teleop"]["rearm_required"], diags[:1]
    rearm = min(
        c["wall"] for c in session.client("b", "cmd") if c["wall"] > d2.ready and not c["enable"]
    )
    driving = [t for t, s, _ in session.status if d2.ready <= t and s == Stm32State.DRIVING]
    assert driving and driving[0] > rearm, "the second daemon drove before a re-arm"
    frames = session.frames(DRIVE_CMD, d2.started, rearm)
    assert frames and not any(f.enable for _, f in frames)


def test_a_restarted_daemon_keeps_the_estop_latched(session: Session) -> None:
    d2, d3 = session.daemons[1], session.daemons[2]
    assert d2.killed is not None and d3.ready is not None
    pressed = [t for t, f in session.frames(DRIVE_CMD, session.times["estop_pressed"]) if f.estop]
    assert pressed and pressed[0] < d2.killed, "the e-stop never reached the bus"
    # client B tries to drive (and to re-arm) the third daemon
    tries = [c for c in session.client("b", "cmd") if c["wall"] > d3.ready]
    assert any(c["enable"] for c in tries) and any(not c["enable"] for c in tries)
    frames = session.frames(DRIVE_CMD, d3.started, session.times["end"])
    assert frames, "the third daemon sent no DRIVE_CMD"
    bad = [(round(t - session.epoch, 2), f) for t, f in frames if f.enable or not f.estop]
    assert not bad, f"the e-stop did not hold after the restart: {bad[:3]}"
    states = {s for t, s, _ in session.status if d2.killed < t < session.times["end"]}
    assert Stm32State.DRIVING not in states
    diags = [r["data"]["teleop"] for r in session.client("b", "diag") if r["wall"] > d3.ready]
    # latched throughout; re-arm required from the start (client B's enable 0 -- a refused
    # release -- also counts as the re-arm's first half, which the latch makes moot)
    assert diags and diags[0]["rearm_required"] and all(t["estop_latched"] for t in diags), diags
    assert diags[-1]["refused_release"] >= 1
    assert session.stats["teleop"]["estop_latched"]


def test_stm32_reset_mid_drive_is_survived_and_reported(session: Session) -> None:
    t_reset = session.times["stm32_reset"]
    boot = [t for t, s, _ in session.status if t >= t_reset and s == Stm32State.BOOT]
    assert boot and boot[0] - t_reset < 0.5
    t_kill = session.times["client_a_killed"]
    again = [t for t, s, _ in session.status if boot[0] < t < t_kill and s == Stm32State.DRIVING]
    assert again, "the car never drove again after the reset"
    print(f"STM32 reset: driving again {again[0] - boot[0]:.2f} s after BOOT")
    rearms = [c for c in session.client("a", "cmd") if boot[0] < c["wall"] < again[0]]
    assert any(not c["enable"] for c in rearms), "no re-arm before driving on"
    diag = session.client("a", "diag")[-1]["data"]
    assert diag["can"]["stm32_resets"] >= 1 and diag["teleop"]["rearms"] >= 1
    assert any(p["t_s"] > again[0] for p in session.client("a", "pose"))


def test_bus_silence_mid_drive_is_survived_and_reported(session: Session) -> None:
    # the silence as the bus shows it: the longest STATUS gap around the SPEC's window (a fake
    # STM32 held up by the guest's CPU sends late, so the window is not taken from its clock)
    around = [
        t
        for t, _, _ in session.status
        if session.epoch + SILENCE_AT_S - 1.0 <= t <= session.epoch + SILENCE_AT_S + SILENCE_S + 1.0
    ]
    s0, s1 = max(itertools.pairwise(around), key=lambda ab: ab[1] - ab[0])
    assert s1 - s0 >= SILENCE_S - 0.1, f"no {SILENCE_S:g} s silence on the bus: {s1 - s0:.2f} s"
    beats = session.frames(HEARTBEAT, s0 + 0.7, s1)
    assert beats and all(f.host_state == HostState.DEGRADED for _, f in beats), beats[:3]
    drive = [t for t, _ in session.frames(DRIVE_CMD, s0, s1)]
    gap = _max_gap([s0, *drive, s1])
    print(f"bus silent {SILENCE_S:g} s: longest DRIVE_CMD gap meanwhile {1000 * gap:.0f} ms")
    assert gap < FIRMWARE_DEADMAN_S
    degraded = {
        reason
        for r in session.client("a", "diag")
        if s0 <= r["wall"] <= s1 + 0.5
        for reason in r["data"]["degraded"]
    }
    assert degraded & {"stm32_silent", "odometry_stalled", "lidar_stalled"}, degraded
    t_kill = session.times["client_a_killed"]
    assert [t for t, s, _ in session.status if s1 < t < t_kill and s == Stm32State.DRIVING]
    after = [p for p in session.client("a", "pose") if p["t_s"] > s1 + 0.5]
    assert after, "no pose after the silence"
    whole = pose_error(session, session.client("a", "pose"))  # anchored before the silence
    print(f"client A pose vs truth, the silence included: max {whole.max_position_error_m:.2f} m")


def test_drive_cmd_cadence_and_loop_stall_are_reported(session: Session) -> None:
    lines = []
    for n in range(len(session.daemons)):
        t0, t1 = _steady(session, n)
        gap = _max_gap([t for t, _ in session.frames(DRIVE_CMD, t0, t1)])
        lines.append(f"daemon {n + 1}: longest DRIVE_CMD gap {1000 * gap:.0f} ms")
        assert gap < FIRMWARE_DEADMAN_S, lines[-1]
    teleop = session.client("a", "diag")[-1]["data"]["teleop"]
    lines.append(f"daemon 1: loop_longest_gap_s {teleop['loop_longest_gap_s']}")
    print("; ".join(lines))
    assert session.client("a", "diag")[-1]["data"]["daemon"]["firmware_deadman_trips"] == 0
