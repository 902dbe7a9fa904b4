"""``carslam fake-stm32 --world``: the simulator's car behind the fake STM32, on a virtual bus.

The command runs in a thread of the test (in-process, python-can's ``virtual`` interface); the
test plays the host on a second bus handle of the same channel and judges what came back: the
STATUS frames, the report and the recording (truth, world, meta).  The same STM32 as the
built-in car's (:class:`firmware_protocol.stm32.Stm32Emulator`), so the same firmware rules:
BOOT until the first enable = 0 command, the 200 ms deadman, the e-stop latch.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from stm32_helpers import unique_channel

from carslam.cli import main
from firmware_protocol.bus import open_bus
from firmware_protocol.codec import decode, encode
from firmware_protocol.frames import DriveCmd, FaultFlag, Stm32State, Stm32Status
from firmware_protocol.recording import Recording

#: the host's script, seconds from the STM32's first frame: (until, DriveCmd fields or None)
DRIVE = {"throttle": 20, "steering": 0, "enable": 1}
SCRIPT: list[tuple[float, dict[str, int] | None]] = [
    (0.4, {"enable": 0}),  # BOOT -> IDLE
    (1.9, DRIVE),  # drives
    (2.6, {**DRIVE, "estop": 1}),  # the e-stop: FAILSAFE, latched
    (3.6, DRIVE),  # enable stays 1, estop 0: still latched
    (3.9, {"enable": 0}),  # the re-arm
    (4.6, DRIVE),  # drives again
    (6.4, None),  # silence: the deadman trips 200 ms after the last command
]
DURATION_S = 6.6
#: the simulator's car coasts to a stop (first-order speed lag, 0.35 s): it stands this long
#: after the motor is stopped (from 0.5 m/s, 1.5 s leave 1.5 mm to roll)
SETTLE_S = 1.5


def run_host(channel: str, started: threading.Event) -> dict[str, Any]:
    """Wait for the STM32's first frame, then send SCRIPT's commands every 20 ms; return what
    was sent when and every STATUS received (wall-clock times, the bus's clock)."""
    bus = open_bus("virtual", channel)
    statuses: list[tuple[float, Stm32Status]] = []
    sent: list[tuple[float, dict[str, int]]] = []
    try:
        started.set()
        first = bus.recv(timeout=60.0)
        assert first is not None, "the fake STM32 sent nothing"
        t0 = time.time()
        counter, k = 0, 0
        while (t := time.time() - t0) < SCRIPT[-1][0]:
            fields = next(f for until, f in SCRIPT if t < until)
            if t >= 0.02 * k:
                k += 1
                if fields is not None:
                    bus.send(encode(DriveCmd(counter=counter, **fields)))
                    sent.append((time.time(), fields))
                    counter = (counter + 1) % 16
            msg = bus.recv(timeout=0.005)
            while msg is not None:
                if msg.arbitration_id == Stm32Status.FRAME_ID:
                    frame = decode(msg)
                    assert isinstance(frame, Stm32Status)
                    statuses.append((msg.timestamp, frame))
                msg = bus.recv(timeout=0.0)
    finally:
        bus.shutdown()
    return {"t0": t0, "sent": sent, "statuses": statuses}


@pytest.fixture(scope="module")
def world_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("world")
    channel = unique_channel()
    argv = ["fake-stm32", "--interface", "virtual", "--channel", channel, "--world", "office",
            "--n-bins", "30", "--seed", "2", "--duration", str(DURATION_S), "--quiet",
            "--record", str(out / "rec"), "--report", str(out / "report.json")]  # fmt: skip
    result: dict[str, Any] = {}
    started = threading.Event()
    host = threading.Thread(target=lambda: result.update(run_host(channel, started)))
    host.start()
    started.wait(10)  # the host's bus is open before the STM32 sends its first frame
    result["rc"] = main(argv)
    host.join(timeout=30)
    assert not host.is_alive()
    result["report"] = json.loads((out / "report.json").read_text())
    result["rec"] = Recording.open(out / "rec")
    return result


def phase(run: dict[str, Any], i: int) -> tuple[float, float]:
    """Wall-clock span of SCRIPT[i]."""
    start = SCRIPT[i - 1][0] if i else 0.0
    return run["t0"] + start, run["t0"] + SCRIPT[i][0]


def states(run: dict[str, Any], t0: float, t1: float) -> list[tuple[float, Stm32Status]]:
    return [(t, f) for t, f in run["statuses"] if t0 <= t <= t1]


def moved_m(run: dict[str, Any], t0: float, t1: float) -> float:
    truth = run["rec"].truth
    sel = (truth["t"] >= t0) & (truth["t"] <= t1)
    xy = np.column_stack([truth["x"][sel], truth["y"][sel]])
    assert len(xy) > 10, "no truth in the span"
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))


def last_state(items: list[tuple[float, Stm32Status]], pred: Callable[[Stm32Status], bool]) -> bool:
    return bool(items) and all(pred(f) for _, f in items)


@pytest.mark.slow
def test_world_car_obeys_drive_cmd(world_run: dict[str, Any]) -> None:
    assert world_run["rc"] == 0
    t0, t1 = phase(world_run, 1)
    driving = states(world_run, t0 + 0.2, t1)
    assert last_state(driving, lambda f: f.state == Stm32State.DRIVING), driving[:3]
    print(f"driven {moved_m(world_run, t0, t1):.2f} m in {t1 - t0:.1f} s at 20 % throttle")
    assert moved_m(world_run, t0, t1 + 0.1) > 0.3
    assert world_run["report"]["emulator"]["rx_valid"]["DRIVE_CMD"] >= 200
    # standing in BOOT/IDLE before the first enable = 1
    assert moved_m(world_run, *phase(world_run, 0)) < 0.005


@pytest.mark.slow
def test_world_car_latches_the_estop(world_run: dict[str, Any]) -> None:
    t0, _ = phase(world_run, 2)
    _, t1 = phase(world_run, 3)  # the e-stop, then enable 1 without the re-arm
    latched = states(world_run, t0 + 0.15, t1)
    assert last_state(latched, lambda f: f.state == Stm32State.FAILSAFE), latched[:3]
    assert moved_m(world_run, t0 + SETTLE_S, t1) < 0.003  # stands, although enable is 1
    assert world_run["report"]["emulator"]["estops"] >= 1
    # the re-arm (enable 0, then 1) drives again
    r0, r1 = phase(world_run, 5)
    assert last_state(states(world_run, r0 + 0.2, r1), lambda f: f.state == Stm32State.DRIVING)
    assert moved_m(world_run, r0, r1) > 0.1


@pytest.mark.slow
def test_world_car_trips_its_deadman(world_run: dict[str, Any]) -> None:
    last_cmd = world_run["sent"][-1][0]
    after = [(t - last_cmd, f) for t, f in world_run["statuses"] if t > last_cmd]
    first = next(dt for dt, f in after if f.state == Stm32State.FAILSAFE)
    assert 0.15 <= first <= 0.2 + 0.1 + 0.15, first  # 200 ms deadman + the 100 ms STATUS period
    assert all(f.fault_flags & FaultFlag.CMD_TIMEOUT for dt, f in after if dt >= first)
    assert world_run["report"]["emulator"]["deadman_trips"] == 1
    assert moved_m(world_run, last_cmd + SETTLE_S, world_run["t0"] + SCRIPT[-1][0]) < 0.003


@pytest.mark.slow
def test_world_car_records_truth_world_and_collisions(world_run: dict[str, Any]) -> None:
    rec, report = world_run["rec"], world_run["report"]
    assert rec.world is not None and rec.world["name"] == "office"
    assert rec.world["dimensions"] == [5.3, 4.8] and len(rec.world["walls"]) == 44
    assert rec.meta["sensor_source"] == "sim" and rec.meta["world"] == "office"
    assert rec.meta["drive"] == "live" and rec.meta["lidar_n_bins"] == 30
    assert rec.meta["collisions"] == [] and report["collisions"] == []
    assert report["world"] == "office"
    truth = rec.truth
    assert truth is not None
    dt = np.diff(truth["t"])
    # 100 Hz on the bus clock, which the live run keeps in step with the wall clock (a few
    # hundred ppm of rate)
    assert np.allclose(dt, 0.01, rtol=0.0, atol=1e-5), dt[np.abs(dt - 0.01) > 1e-5]
    duration_s = rec.meta["duration_s"]
    assert len(truth) == pytest.approx(duration_s * 100, abs=2), (len(truth), duration_s)
    assert (float(truth["x"][0]), float(truth["y"][0])) == pytest.approx((1.0, 0.62))
    # the recording holds both sides of the bus: the host's commands too
    ids = {m.arbitration_id for m in rec.messages()}
    assert DriveCmd.FRAME_ID in ids and Stm32Status.FRAME_ID in ids


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--world", "office", "--room", "12x8"], "--world and --room are mutually exclusive"),
        (["--world", "office", "--source", "stand"], "--world and --source are mutually"),
        (
            ["--world", "office", "--source", "circle", "--room", "6x4"],
            "--world and --source and --room are mutually exclusive",
        ),
        (["--world", "nowhere"], "unknown world 'nowhere': not a built-in (large, medium,"),
    ],
)
def test_world_option_errors_are_clear(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["fake-stm32", "--interface", "virtual", "--channel", unique_channel(), *argv])
    assert rc == 2 and message in capsys.readouterr().err
