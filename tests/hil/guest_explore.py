"""The daemon's explorer on a real SocketCAN bus, as separate processes: runs in the UML guest.

On ``vcan0``, each in its own process, as in tests/hil/guest_daemon.py (whose helpers this
module uses): ``carslam run`` with ``[explore] enabled = true`` (the daemon and its explorer),
``carslam fake-stm32 --world office --n-bins 30 --record DIR`` (the simulator's car obeying the
bus's DRIVE_CMD in the office world, its truth recorded: the cupboards that divide the room
hide parts of it, so the explorer has goals for long enough -- in the built-in circle car's
convex room with one pillar it saw almost everything from anywhere and often finished after
one goal, before the session could press the e-stop on a moving car),
an idle teleop client (``tests/hil/daemon_client.py --idle``: a laptop watching, it only
presses the e-stop and releases it) and ``candump -l vcan0``.  The explorer's kernels are
loaded from numba's cache, which the host test fills first (tests/hil/test_hil_vcan.py):
compiling them in the one-CPU guest would take a minute (the simulator's kernels too, which
the fake STM32 loads).

One session, one daemon: the car stands ``STAND_S``; ``carslam explore --connect ... start``
(the command line, as an outside script runs it); the explorer drives; the client presses the
e-stop while it drives; ``carslam explore start`` again (refused: the latch holds); the
client releases the e-stop; ``explore start`` once more, the explorer drives again; the daemon
is SIGKILLed while it drives: the fake STM32's own 200 ms deadman must stop the car.  The tests
judge the candump log (decoded), the client's log, the fake STM32's report and recording, and
the replies of ``carslam explore``.  ``CARSLAM_HIL_EXPLORE_SESSION=<folder> pytest
tests/hil/guest_explore.py`` judges a recorded session again, no guest needed.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from guest_daemon import (
    CAPTURE_RCVBUF_BYTES,
    CHANNEL,
    DRIVE_CMD,
    EXPLORE_RECORDED_ENV,
    FIRMWARE_DEADMAN_S,
    NICE_CAR,
    NICE_LAPTOP,
    ODOMETRY,
    REPO,
    STATUS_PERIOD_S,
    BusWatcher,
    Daemon,
    Processes,
    Session,
    StatusWatcher,
    _max_gap,
    assert_stm32_deadman_after_kill,
    bin_path,
    end_session,
    print_cpu,
    recorded_or_run,
    wait_for_raw_receivers,
    wait_until,
    write_config,
)
from guest_daemon import CONFIG as DAEMON_CONFIG  # (the module skips without vcan0)

from firmware_protocol.frames import FaultFlag, Stm32State

pytestmark = pytest.mark.hil

#: lidar bins a revolution: 30 (guest_daemon.py's 45 left the daemon's loop starved here -- its
#: DRIVE_CMD up to 0.58 s apart, the firmware's deadman tripping -- in a guest whose daemon
#: also has numba loaded and the explorer running: fewer frames, fewer system calls for every
#: reader; 12 degrees between the rays is still a map the explorer plans in)
N_BINS = 30
#: the fake STM32's world (``--world``): the office, whose two cupboards divide it (in the
#: built-in circle car's convex rooms, 6 x 4 m and 12 x 8 m with a pillar, the explorer saw
#: almost everything from anywhere: it drove 0.04-0.08 m before the e-stop in the smaller, and
#: in the larger finished after one goal in three of five sessions, before its 40th command)
WORLD = "office"
#: the simulator's car coasts to a stop once the motor is stopped (its first-order speed lag,
#: 0.35 s): it stands still from this long after the e-stop or the kill (from 0.4 m/s, 1.5 s
#: leave ~2 mm to roll; 1 s, the circle car's bound, left up to 7 mm)
SETTLE_S = 1.5
#: stand this long after READY=1 before exploring (the gyro bias is learnt at standstill)
STAND_S = 2.0
#: moving DRIVE_CMD (enable 1, throttle != 0; 50 a second) before the e-stop and before the
#: kill, both pressed on a moving one (in the 6 x 4 m room, 25 and 10: the explorer finished
#: within seconds there -- 3.8 s, 3 goals -- and 10 moving commands from a standstill moved
#: the car 0.046 m even in the 12 x 8 m room, under the test's 0.05 m)
MOVING_BEFORE_ESTOP, MOVING_BEFORE_KILL = 40, 30
#: the client's e-stop -> estop = 1, throttle 0 in every DRIVE_CMD (the e-stop bound)
ESTOP_S = 0.1

#: ``carslam explore ARGS`` -- the command line's own ``main`` -- in a process that has made
#: its imports and waits for SIGUSR1 to run: a Python start-up takes seconds of the guest's
#: one CPU at the laptop's priority (a plain ``carslam explore`` took over 60 s there)
CLI_ON_SIGNAL = """\
import signal, sys
from carslam.cli import main
import carslam.commands.explore, carslam.transport.client, carslam.transport.curve
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})
print("waiting", flush=True)
signal.sigwait({signal.SIGUSR1})
sys.exit(main(sys.argv[1:]))
"""

#: the daemon session's config, exploring
CONFIG = DAEMON_CONFIG + "[explore]\nenabled = true\n"


class DriveWatcher(BusWatcher):
    """DRIVE_CMD only (50 frames/s): ``items`` are (timestamp, enable and throttle != 0)."""

    frame_id = DRIVE_CMD

    def row(self, timestamp: float, frame: Any) -> tuple[float, bool]:
        return (timestamp, bool(frame.enable and frame.throttle != 0))

    def moving_since(self, t: float) -> int:
        return sum(1 for ts, moving in self.items if ts >= t and moving)

    def moving_now(self) -> bool:
        return bool(self.items) and self.items[-1][1] and time.time() - self.items[-1][0] < 0.05


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    return recorded_or_run(
        tmp_path_factory, EXPLORE_RECORDED_ENV, "explore", run_session, clients=("e",)
    )


def run_session(out: Path) -> None:
    """Run the session (module docstring) with everything it records in ``out``."""
    cfg, pub = write_config(out, CONFIG)
    ps = Processes(out)
    start = ps.start
    times: dict[str, float] = {}
    replies: list[dict[str, Any]] = []
    daemons: list[Daemon] = []

    clis: list[tuple[subprocess.Popen[bytes], Path]] = []

    def prepare_cli(n: int) -> None:
        """``carslam explore --connect PUB start --json``, imported, waiting (CLI_ON_SIGNAL)."""
        log = out / f"explore_cli{n}.out"
        argv = [sys.executable, "-c", CLI_ON_SIGNAL, "explore", "--connect", pub, "start",
                "--json", "--timeout", "10"]  # fmt: skip
        clis.append((start(argv, log, nice=NICE_LAPTOP), log))

    def explore() -> dict[str, Any]:
        """Run the next prepared ``carslam explore ... start``; its reply and exit status."""
        proc, log = clis[len(replies)]
        wait_until(lambda: b"waiting" in log.read_bytes(), 60, "carslam explore", alive=[proc])
        t = time.time()
        proc.send_signal(signal.SIGUSR1)
        proc.wait(timeout=30)
        text = log.read_text()
        answer = {"output": text[-500:]}
        for line in text.splitlines():
            if line.startswith("{"):  # the --json reply (stderr says why it was refused)
                answer.update(json.loads(line))
        reply = {"wall": t, "s": time.time() - t, "rc": proc.returncode, **answer}
        replies.append(reply)
        return reply

    status: StatusWatcher | None = None
    drive: DriveWatcher | None = None
    logger = None
    try:
        logger = start(
            ["candump", "-r", str(CAPTURE_RCVBUF_BYTES), "-l", CHANNEL],
            out / "candump-l.out",
            nice=NICE_CAR,
        )
        wait_for_raw_receivers(CHANNEL, 1)
        status, drive = StatusWatcher(), DriveWatcher()
        d = ps.start_daemon(cfg, 1)
        daemons.append(d)
        # the fake STM32 and the client start beside the daemon (start-ups take seconds here)
        stm_argv = [bin_path("carslam"), "fake-stm32", "--interface", "socketcan", "--channel",
                    CHANNEL, "--world", WORLD, "--n-bins", str(N_BINS),
                    "--seed", "1", "--record", str(out / "rec"),
                    "--report", str(out / "stm32.json")]  # fmt: skip
        stm = start(stm_argv, out / "stm32.out", nice=NICE_CAR)
        log_e = out / "client_e.jsonl"
        e = start(
            [sys.executable, str(REPO / "tests" / "hil" / "daemon_client.py"), "--pub", pub,
             "--log", str(log_e), "--idle"], out / "client_e.log", nice=NICE_LAPTOP,
        )  # fmt: skip
        for n in range(3):
            prepare_cli(n + 1)
        alive = [d.proc, stm, e]
        wait_until(lambda: d.notify.first("READY=1"), 120, "daemon READY=1", alive=alive)
        d.ready = d.notify.first("READY=1")
        wait_until(lambda: status.epoch, 60, "the fake STM32's first STATUS", alive=alive)
        wait_until(
            lambda: log_e.is_file() and b'"k": "diag"' in log_e.read_bytes(),
            120,  # (its start-up at the laptop's priority beside the daemon's: 60 s was short once)
            "the client connected",
            alive=alive,
        )
        time.sleep(STAND_S)
        # 1. the explorer drives
        times["explore_start"] = t_start = time.time()
        explore()
        wait_until(lambda: drive.moving_since(t_start) > 0, 20, "the explorer driving", alive=alive)
        times["driving"] = time.time()
        wait_until(
            lambda: drive.moving_since(t_start) >= MOVING_BEFORE_ESTOP and drive.moving_now(),
            30,
            "the explorer driving on",
            alive=alive,
        )
        # 2. the client's e-stop; explore start does not release it
        times["estop_pressed"] = time.time()
        e.send_signal(signal.SIGUSR1)
        wait_until(lambda: status.items[-1][1] == Stm32State.FAILSAFE, 5, "the e-stop on the bus")
        time.sleep(0.5)
        explore()
        time.sleep(SETTLE_S)  # (the truth must stand still from SETTLE_S after the e-stop)
        # 3. released by the client that pressed it; explore start drives again
        times["released"] = time.time()
        e.send_signal(signal.SIGUSR2)
        wait_until(lambda: b'"release": true' in log_e.read_bytes(), 10, "the release", alive=alive)
        time.sleep(0.8)  # the client's teleop lease (0.5 s) runs out
        times["explore_restart"] = t_restart = time.time()
        explore()
        wait_until(
            lambda: drive.moving_since(t_restart) > 0, 20, "the explorer driving again", alive=alive
        )
        # 4. SIGKILL of the daemon while the explorer drives
        wait_until(
            lambda: drive.moving_since(t_restart) >= MOVING_BEFORE_KILL and drive.moving_now(),
            30,
            "the explorer driving on after the restart",
            alive=alive,
        )
        d.killed = ps.sigkill(d.proc)
        time.sleep(3.0)
        times["end"] = time.time()
        ps.note_cpu_of_running()
        for proc in (e, stm):
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
        times["stm32_rc"] = float(stm.returncode)
        time.sleep(0.3)
    finally:
        record = {
            "times": times,
            "replies": replies,
            "status": status.items if status is not None else [],
        }
        end_session(ps, logger, daemons, [status, drive], record)


def replies(session: Session) -> list[dict[str, Any]]:
    return list(json.loads((session.out / "session.json").read_text())["replies"])


def path_m(session: Session, t0: float, t1: float) -> float:
    truth = session.truth
    sel = (truth["t"] >= t0) & (truth["t"] <= t1)
    xy = np.column_stack([truth["x"][sel], truth["y"][sel]])
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))


def moving(frames: list[Any]) -> list[Any]:
    return [(t, f) for t, f in frames if f.enable and f.throttle != 0]


def test_the_session_ran(session: Session) -> None:
    assert session.times["stm32_rc"] == 0, (session.out / "stm32.out").read_text()[-2000:]
    d = session.daemons[0]
    assert d.ready is not None and d.killed is not None
    first, _, again = replies(session)
    assert first["rc"] == 0 and first["accepted"], first
    assert again["rc"] == 0 and again["accepted"], again
    print(f"daemon READY after {d.ready - d.started:.1f} s (explore kernels from the cache)")
    print_cpu(session)


def test_the_explorer_drives_the_car(session: Session) -> None:
    t0, t1 = session.times["explore_start"], session.times["estop_pressed"]
    # the client sent nothing before its e-stop: what drove was the explorer
    assert all(c["wall"] >= t1 for c in session.client("e", "cmd"))
    drive = session.frames(DRIVE_CMD, t0, t1)
    before = session.frames(DRIVE_CMD, session.epoch, t0)
    assert before and not moving(before), "the car was driven before explore start"
    go = moving(drive)
    print(
        f"explore start -> first moving DRIVE_CMD {1000 * (go[0][0] - t0):.0f} ms; "
        f"{len(go)} of {len(drive)} DRIVE_CMD with enable 1, throttle != 0 "
        f"(throttle {min(f.throttle for _, f in go)}..{max(f.throttle for _, f in go)} %, "
        f"steering {min(f.steering for _, f in go)}..{max(f.steering for _, f in go)} %)"
    )
    assert len(go) >= MOVING_BEFORE_ESTOP
    assert "enable: enabled" in session.decoded
    assert session.decoded.count("DRIVE_CMD(") == len(session.frames(DRIVE_CMD))
    travelled = path_m(session, t0, t1)
    speeds = [f.wheel_speed for _, f in session.frames(ODOMETRY, t0, t1)]
    print(f"the explorer drove the car {travelled:.2f} m in {t1 - t0:.1f} s ({max(speeds)} cm/s)")
    assert travelled > 0.1  # (0.197 m in one session: the explorer's first goal is near)
    assert max(speeds) >= 10
    diags = [r["data"]["explore"] for r in session.client("e", "diag") if t0 < r["wall"] < t1]
    assert any(x["state"] == "exploring" for x in diags), diags[-1:]
    last = diags[-1]
    print(
        f"diag.explore before the e-stop: {last['commands']} commands, {last['plans']} plans, "
        f"{last['safety_stops']} safety stops, {last['ticks_held']} held / "
        f"{last['ticks_repeated']} repeated ticks, scan age max {last['scan_age_max_s']} s"
    )
    assert last["update_errors"] == 0 and last["plans"] >= 1


def test_a_client_estop_stops_the_explorer_within_100_ms(session: Session) -> None:
    estops = [c["wall"] for c in session.client("e", "cmd") if c["estop"]]
    assert estops, "the client sent no e-stop"
    pressed = estops[0]
    released = session.times["released"]
    frames = session.frames(DRIVE_CMD, pressed - 0.5, released)
    assert moving([x for x in frames if x[0] < pressed]), "the car was not driving at the e-stop"
    first = next(t for t, f in frames if t >= pressed and f.estop)
    late = [(round(t - pressed, 3), f) for t, f in frames if t >= first and not
            (f.estop and f.throttle == 0 and not f.enable)]  # fmt: skip
    failsafe = next(t for t, s, _ in session.status if t >= first and s == Stm32State.FAILSAFE)
    print(
        f"client e-stop: estop = 1 on the bus {1000 * (first - pressed):.0f} ms after it was "
        f"sent, STM32 FAILSAFE after {1000 * (failsafe - pressed):.0f} ms"
    )
    assert first - pressed <= ESTOP_S
    assert not late, f"DRIVE_CMD without the e-stop after it: {late[:3]}"
    assert failsafe - first <= STATUS_PERIOD_S + 0.05
    sel_t = (session.truth["t"] >= pressed + SETTLE_S) & (session.truth["t"] <= released)
    moved = float(np.ptp(session.truth["x"][sel_t]) + np.ptp(session.truth["y"][sel_t]))
    assert sel_t.sum() > 50 and moved < 0.01, f"the car moved {moved:.3f} m under the e-stop"


def test_explore_start_does_not_release_the_estop(session: Session) -> None:
    refused = replies(session)[1]
    assert refused["rc"] == 1 and not refused["accepted"], refused
    assert refused["reason"] == "estop_latched", refused
    t0, t1 = refused["wall"], session.times["released"]
    frames = session.frames(DRIVE_CMD, t0, t1)
    assert frames and all(f.estop and not f.enable and f.throttle == 0 for _, f in frames)
    assert all(s == Stm32State.FAILSAFE for t, s, _ in session.status if t0 <= t <= t1)
    diags = [r["data"] for r in session.client("e", "diag") if t0 + 0.1 < r["wall"] < t1]
    assert diags and all(x["teleop"]["estop_latched"] for x in diags)
    assert all(x["explore"]["state"] == "paused" for x in diags), diags[-1]["explore"]["state"]
    assert diags[-1]["explore"]["refused_starts"] >= 1


def test_explore_start_after_the_release_drives_again(session: Session) -> None:
    t0, t1 = session.times["explore_restart"], session.daemons[0].killed
    assert t1 is not None
    go = moving(session.frames(DRIVE_CMD, t0, t1))
    print(f"after the release: {len(go)} moving DRIVE_CMD, {path_m(session, t0, t1):.2f} m driven")
    assert len(go) >= MOVING_BEFORE_KILL
    assert Stm32State.DRIVING in {s for t, s, _ in session.status if t0 <= t <= t1}
    assert path_m(session, t0, t1) > 0.05  # (a car that hit a wall never moves again)


def test_sigkill_of_the_daemon_while_exploring_trips_the_stm32_deadman(session: Session) -> None:
    d = session.daemons[0]
    assert_stm32_deadman_after_kill(
        session, d.killed, session.times["end"], "the explorer", settle_s=SETTLE_S
    )


def test_drive_cmd_cadence_while_exploring(session: Session) -> None:
    d = session.daemons[0]
    assert d.ready is not None and d.killed is not None
    t0 = session.times["explore_start"]
    gap = _max_gap([t for t, _ in session.frames(DRIVE_CMD, t0, d.killed)])
    timeouts = [
        t for t, _, flags in session.status if t0 <= t <= d.killed and flags & FaultFlag.CMD_TIMEOUT
    ]
    print(f"longest DRIVE_CMD gap from explore start to the kill: {1000 * gap:.0f} ms")
    assert gap < FIRMWARE_DEADMAN_S
    assert not timeouts, "the firmware's deadman tripped while the daemon ran"


def test_no_collision_with_the_worlds_walls(session: Session) -> None:
    """The simulator's truth: the car never touched a wall of the office in the whole session
    (the explorer, the e-stop, the kill), and the truth is the office's."""
    report = session.stm32_report
    assert report.get("world") == WORLD, report.get("world")
    assert report["collisions"] == [], report["collisions"]
    truth = session.truth
    x, y = truth["x"], truth["y"]
    print(
        f"collisions 0; the car's path in the {WORLD}: {path_m(session, 0, float('inf')):.2f} m, "
        f"x {x.min():.2f}..{x.max():.2f}, y {y.min():.2f}..{y.max():.2f}"
    )
