"""``carslam fake-stm32``: options, summary, report, recording, signals, clear errors."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from stm32_helpers import unique_channel

from carslam.cli import main
from firmware_protocol.receiver import FrameReceiver
from firmware_protocol.recording import Recording


def test_runs_for_its_duration_and_reports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "report.json"
    rec = tmp_path / "drive"
    t0 = time.monotonic()
    rc = main(
        [
            "fake-stm32",
            "--interface", "virtual",
            "--channel", unique_channel(),
            "--duration", "1.0",
            "--faults", "drop=0.05,dup=0.02,unknown=0.01",
            "--seed", "7",
            "--report", str(report),
            "--record", str(rec),
        ]
    )  # fmt: skip
    elapsed = time.monotonic() - t0
    assert rc == 0 and 0.95 <= elapsed < 3.0
    out = capsys.readouterr().out
    assert (
        "fake-stm32 on virtual:" in out
        and "sent ODOMETRY" in out
        and "a receiver should count" in out
    )
    doc = json.loads(report.read_text())
    assert set(doc) >= {"bus", "emulator", "faults"}
    assert doc["faults"]["seed"] == 7 and doc["emulator"]["state"] == "BOOT"
    sent = doc["bus"]["frames_sent"]
    assert sent == doc["emulator"]["frames_sent_total"] == sum(doc["faults"]["frames_out"].values())
    # the recording holds exactly what was sent, and decodes with the receiver's counts
    recording = Recording.open(rec)
    msgs = list(recording.messages())
    assert len(msgs) == sent and recording.errors.count == 0
    assert recording.meta["faults"]["spec"] == "drop=0.05,dup=0.02,unknown=0.01"
    assert recording.world is not None and len(recording.world["walls"]) == 8
    assert recording.truth is not None
    assert len(recording.truth) == doc["faults"]["frames_in"]["ODOMETRY"]
    rx = FrameReceiver()
    for m in msgs:
        rx.feed(m)
    stats = rx.stats.as_dict()
    assert stats["unknown_ids"] == doc["faults"]["expected"]["unknown_ids"]
    assert stats["duplicates"] == doc["faults"]["expected"]["duplicates"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--faults", "drop=7"], "--faults: fault item 'drop=7': probability must be <= 1"),
        (["--duration", "-1"], "--duration must be positive"),
        (["--n-bins", "2"], "--n-bins must be 3..765"),
        (["--room", "12"], "--room must be WIDTHxHEIGHT in metres (e.g. 12x8), got '12'"),
        (["--room", "12xwide"], "--room must be WIDTHxHEIGHT"),
        (["--room", "2x8"], "--room sides must be 3..50 m, got '2x8'"),
        (["--room", "8x51"], "--room sides must be 3..50 m, got '8x51'"),
        (
            ["--room", "4x4"],
            "--room must keep the car's 1 m circle 0.15 m from the pillar, got '4x4' "
            "(it comes within 0.02 m)",
        ),
        (["--room", "3x3"], "got '3x3' (it comes within 0.00 m)"),
        (["--room", "5x3"], "got '5x3' (it comes within 0.10 m)"),
    ],
)
def test_bad_options_are_clear_errors(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["fake-stm32", "--interface", "virtual", "--channel", unique_channel(), *argv])
    assert rc == 2 and message in capsys.readouterr().err


def test_room_sets_the_built_in_cars_room(tmp_path: Path) -> None:
    rec = tmp_path / "drive"
    argv = ["--interface", "virtual", "--channel", unique_channel(), "--duration", "0.3"]
    assert main(["fake-stm32", *argv, "--room", "12x8", "--quiet", "--record", str(rec)]) == 0
    recording = Recording.open(rec)
    assert recording.world is not None
    walls = [tuple(w) for w in recording.world["walls"]]
    xs = [v for w in walls for v in (w[0], w[2])]
    ys = [v for w in walls for v in (w[1], w[3])]
    assert (min(xs), max(xs), min(ys), max(ys)) == (0.0, 12.0, 0.0, 8.0)
    # the car starts on its circle round the room's centre (6, 4), not the 6 x 4 m room's
    assert recording.truth is not None and len(recording.truth)
    x0, y0 = float(recording.truth["x"][0]), float(recording.truth["y"][0])
    assert abs(((x0 - 6.0) ** 2 + (y0 - 4.0) ** 2) ** 0.5 - 1.0) < 0.05


def test_a_standing_car_may_have_a_room_too_small_for_the_circle(tmp_path: Path) -> None:
    rec = tmp_path / "drive"
    argv = ["--interface", "virtual", "--channel", unique_channel(), "--duration", "0.2"]
    argv += ["--source", "stand", "--room", "3x3", "--quiet", "--record", str(rec)]
    assert main(["fake-stm32", *argv]) == 0
    world = Recording.open(rec).world
    assert world is not None and max(v for w in world["walls"] for v in w) == 3.0


def test_unwritable_record_folder_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "file").write_text("x")
    argv = ["--interface", "virtual", "--channel", unique_channel(), "--duration", "0.1"]
    rc = main(["fake-stm32", *argv, "--record", str(tmp_path / "file")])
    assert rc == 2 and "cannot write a recording there" in capsys.readouterr().err


def test_unavailable_interface_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(
        ["fake-stm32", "--interface", "socketcan", "--channel", "nosuchcan9", "--duration", "0.2"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "cannot open socketcan channel 'nosuchcan9'" in err


@pytest.mark.slow
def test_sigusr1_resets_and_sigterm_stops(tmp_path: Path) -> None:
    report = tmp_path / "r.json"
    carslam = Path(sys.executable).with_name("carslam")
    proc = subprocess.Popen(
        [str(carslam), "fake-stm32", "--interface", "virtual", "--channel", "x",
         "--report", str(report)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    assert proc.stderr is not None
    assert "fake-stm32: running on virtual:x" in proc.stderr.readline()  # signals handled now
    try:
        time.sleep(0.3)
        proc.send_signal(signal.SIGUSR1)
        time.sleep(0.3)
        proc.send_signal(signal.SIGUSR2)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    doc = json.loads(report.read_text())
    assert doc["emulator"]["resets"] == 2 and doc["emulator"]["watchdog_resets"] == 1
