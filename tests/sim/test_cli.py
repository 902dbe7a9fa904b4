"""``carslam sim``: offline recording, plot, model files, errors; live on a virtual bus."""

from __future__ import annotations

import json
import math
import os
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from carslam.cli import main
from carslam.errors import SimulationError
from carslam.sim.drives import load_drive
from carslam.sim.effects import make_effect
from carslam.sim.model import CarModel
from carslam.sim.online import run_online
from carslam.sim.runner import run_offline
from carslam.sim.world import load_world
from firmware_protocol.codec import encode
from firmware_protocol.frames import DriveCmd
from firmware_protocol.recording import Recording, iter_messages

#: live tests run on ``virtual`` normally, on SocketCAN with CARSLAM_TEST_INTERFACE=socketcan
#: (CARSLAM_TEST_CHANNEL, default vcan0), as the fake STM32's bus tests do
INTERFACE = os.environ.get("CARSLAM_TEST_INTERFACE", "virtual")
CHANNEL = os.environ.get("CARSLAM_TEST_CHANNEL", "vcan0")


def _channel() -> str:
    return CHANNEL if INTERFACE == "socketcan" else f"t-{uuid.uuid4().hex[:8]}"


@pytest.mark.slow
def test_offline_writes_a_recording_and_a_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("matplotlib")
    out, png = tmp_path / "rec", tmp_path / "map.png"
    rc = main(
        [
            "sim", "--world", "office", "--offline", "--record", str(out), "--duration", "3",
            "--plot", str(png), "--effect", "gyro_bias:bias_dps=0.2", "--effect", "motion_skew",
            "--seed", "3", "--profile", "ideal", "--no-progress",
        ]
    )  # fmt: skip
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["effects"] == ["gyro_bias:bias_dps=0.2", "motion_skew"]
    assert summary["profile"] == "ideal" and summary["duration_s"] == 3.0
    rec = Recording.open(out)
    assert rec.meta["seed"] == 3 and rec.meta["profile"] == "ideal"
    assert [e["name"] for e in rec.meta["effects"]] == ["gyro_bias", "motion_skew"]
    assert rec.truth is not None and len(rec.truth) == 301
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_model_file_is_read(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "car.toml"
    CarModel.from_profile(
        "noisy", [make_effect("encoder_scale", {"scale": 0.5})], wheelbase_m=0.27
    ).save(model)
    out = tmp_path / "rec"
    rc = main(
        ["sim", "--world", "small", "--offline", "--record", str(out), "--duration", "1",
         "--model", str(model), "--no-progress"]
    )  # fmt: skip
    assert rc == 0
    meta = Recording.open(out).meta
    assert meta["wheelbase_m"] == 0.27 and meta["car"] == {"wheelbase_m": 0.27}
    assert meta["effects"] == [{"name": "encoder_scale", "scale": 0.5}]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--world", "atlantis", "--offline", "--record", "x"], "unknown world 'atlantis'"),
        (
            ["--world", "office", "--offline", "--effect", "gyro_bias:b=1"],
            "unknown key gyro_bias.b",
        ),
        (["--world", "office", "--offline", "--drive", "live"], "--drive live needs a bus"),
        (["--world", "office", "--offline", "--drive", "nope.csv"], "no drive 'nope.csv'"),
        (["--world", "office", "--offline", "--duration", "-1"], "--duration must be a positive"),
        (["--world", "office", "--offline", "--duration", "nan"], "--duration must be a positive"),
        (["--world", "office", "--offline", "--duration", "inf"], "--duration must be a positive"),
        (["--world", "office", "--offline", "--duration", "0"], "--duration must be a positive"),
        (["--world", "office", "--offline"], "--offline writes the recorded drive to --record"),
        (["--world", "office", "--bus", "carrier-pigeon"], "expected virtual"),
        (
            ["--world", "office", "--bus", "socketcan:nosuch9"],
            "--bus socketcan:nosuch9: cannot open",
        ),
        (["--world", "office", "--offline", "--model", "missing.toml"], "no such model file"),
        (
            ["--world", "office", "--offline", "--record", "{tmp}", "--seed", "-3"],
            "seed must be a non-negative",
        ),
        (
            ["--world", "office", "--offline", "--record", "{tmp}", "--faults", "drop=lots"],
            "--faults 'drop=lots'",
        ),
    ],
)
def test_errors_are_clear(
    args: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [a.replace("{tmp}", str(tmp_path / "rec")) for a in args]
    assert main(["sim", *args]) == 2
    assert needle in capsys.readouterr().err


def test_a_custom_world_needs_a_drive(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # even a file named like a built-in world gets no built-in tour
    world = tmp_path / "office.json"
    load_world("office").save(world)
    rc = main(["sim", "--world", str(world), "--offline", "--record", str(tmp_path / "r")])
    assert rc == 2
    assert "custom worlds have no built-in tour, give --drive" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    rc = main(
        ["sim", "--world", str(world), "--drive", "circle", "--offline", "--duration", "1",
         "--record", str(tmp_path / "r"), "--no-progress"]
    )  # fmt: skip
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["drive"] == "circle"


def test_drive_from_a_recording_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    common = ["--world", "office", "--offline", "--duration", "2", "--seed", "4", "--no-progress"]
    assert main(["sim", *common, "--record", str(a)]) == 0
    capsys.readouterr()
    assert main(["sim", *common, "--drive", str(a), "--record", str(b)]) == 0
    assert json.loads(capsys.readouterr().out)["drive"] == "a"
    for name in ("can.log", "truth.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes()


@pytest.mark.parametrize("duration", [math.nan, math.inf, 0.0, -1.0])
def test_runners_refuse_a_bad_duration(duration: float) -> None:
    world, model = load_world("office"), CarModel()
    with pytest.raises(SimulationError, match="duration_s must be a positive finite"):
        run_offline(world, model, load_drive("office"), duration_s=duration, progress=False)
    with pytest.raises(SimulationError, match="duration_s must be a positive finite"):
        run_online(
            world, model, None, bus_factory=lambda: None, stop=threading.Event(),  # type: ignore[arg-type,return-value]
            duration_s=duration,
        )  # fmt: skip


def test_a_mode_is_required() -> None:
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--world", "office"])
    assert exc.value.code == 2


@pytest.mark.slow
def test_online_with_a_drive_records_both_sides(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "live"
    channel = _channel()
    rc = main(
        [
            "sim",
            "--world",
            "office",
            "--bus",
            f"{INTERFACE}:{channel}",
            "--duration",
            "2.5",
            "--record",
            str(out),
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    # a loaded machine may stall the process past the 200 ms deadman: the host then re-arms
    assert summary["emulator"]["deadman_trips"] <= summary["host_rearms"] + 1
    assert summary["emulator"]["rx_valid"]["DRIVE_CMD"] >= 80
    ids = {m.arbitration_id for m in iter_messages(out / "can.log")}
    assert {0x080, 0x081, 0x090, 0x0A0, 0x100, 0x200, 0x201, 0x202} <= ids
    truth = Recording.open(out).truth
    assert truth is not None and 200 <= len(truth) <= 260
    assert truth["x"][-1] > truth["x"][0] + 0.05  # it drove (the tour starts at 1.5 s)


@pytest.mark.slow
def test_live_mode_obeys_drive_cmd_from_the_bus() -> None:
    channel = _channel()
    stop = threading.Event()
    result: dict = {}

    def bus() -> can.BusABC:
        return can.Bus(interface=INTERFACE, channel=channel, ignore_config=True)

    def sim() -> None:
        world = load_world("medium")
        model = CarModel.from_profile("ideal")
        result.update(run_online(world, model, None, bus_factory=bus, stop=stop, duration_s=2.5))

    host = bus()
    thread = threading.Thread(target=sim)
    thread.start()
    # wait until the fake STM32 is on the bus, then: enable = 0 (BOOT -> IDLE), then drive
    assert host.recv(timeout=10.0) is not None
    t0 = time.monotonic()
    k = 0
    while thread.is_alive() and time.monotonic() - t0 < 5.0:
        enable = time.monotonic() - t0 > 0.2
        host.send(encode(DriveCmd(throttle=20, steering=0, enable=int(enable), counter=k % 16)))
        k += 1
        while host.recv(timeout=0.0) is not None:
            pass
        time.sleep(0.02)
    thread.join(timeout=5.0)
    host.shutdown()
    emulator = result["emulator"]
    assert emulator["state"] == "DRIVING" or emulator["deadman_trips"] > 0  # a stalled sender
    assert emulator["rx_valid"]["DRIVE_CMD"] > 25
    x0, y0, _ = load_world("medium").start_pose
    x, y, _ = result["final_pose"]
    assert np.hypot(x - x0, y - y0) > 0.3  # 0.49 m/s for ~2 s, through the lag
