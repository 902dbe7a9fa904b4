"""Offline recorded drives: contents, host frames, clean decoding, determinism."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from carslam.sim.drives import RecordedCommands, load_drive
from carslam.sim.effects import make_effect
from carslam.sim.model import CarModel
from carslam.sim.runner import run_offline
from carslam.sim.world import load_world
from firmware_protocol.codec import decode
from firmware_protocol.frames import AuxCmd, DriveCmd, HostHeartbeat, Odometry
from firmware_protocol.receiver import FrameReceiver
from firmware_protocol.recording import Recording, iter_messages
from firmware_protocol.scan import ReassembledScan

ERROR_KEYS = (
    "crc_errors", "dlc_errors", "duplicates", "counter_values_missing", "lost_frames",
    "unknown_ids", "error_frames", "stm32_resets", "scans_partial", "scans_dropped",
    "checksum_mismatches", "malformed_frames", "orphan_segments", "segments_missing",
)  # fmt: skip


@pytest.fixture(scope="module")
def office_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("office")
    run_offline(
        load_world("office"),
        CarModel(),
        load_drive("office"),
        seed=11,
        duration_s=12.1,  # ends inside a revolution: it must not be started
        out_dir=out,
        progress=False,
    )
    return out


def test_recording_folder_has_every_file(office_run: Path) -> None:
    rec = Recording.open(office_run)
    assert rec.world is not None and rec.world["dimensions"] == [5.3, 4.8]
    meta = rec.meta
    for key in ("wheelbase_m", "lidar_mount", "profile", "effects", "seed", "world", "drive"):
        assert key in meta
    assert meta["wheelbase_m"] == 0.26 and meta["lidar_mount"] == [0.1, 0.0, 0.0]
    assert meta["profile"] == "noisy" and meta["seed"] == 11 and meta["world"] == "office"
    assert meta["drive"] == "office" and meta["effects"] == [] and meta["collisions"] == []
    truth = rec.truth
    assert truth is not None
    np.testing.assert_allclose(np.diff(truth["t"]), 0.01, atol=1e-6)
    assert truth["t"][0] == 0.0 and truth["t"][-1] == pytest.approx(12.1)
    assert truth["x"][0] == pytest.approx(1.0) and truth["x"][-1] > 2.0  # it drove


def test_recording_decodes_cleanly_with_the_receiver(office_run: Path) -> None:
    rx = FrameReceiver()
    scans = 0
    for msg in iter_messages(office_run / "can.log"):
        for event in rx.feed(msg):
            scans += isinstance(event, ReassembledScan)
    for event in rx.flush():
        scans += isinstance(event, ReassembledScan)
    stats = rx.stats.as_dict()
    assert {k: stats[k] for k in ERROR_KEYS} == dict.fromkeys(ERROR_KEYS, 0)
    assert stats["scans_complete"] == scans == 66  # 12.1 s / 0.18182 s, the last one not begun
    assert stats["frames"] > 10000


def test_every_frame_decodes_with_the_dbc(office_run: Path) -> None:
    from firmware_protocol.codec import database

    db = database()
    names: set[str] = set()
    for msg in iter_messages(office_run / "can.log"):
        decoded = db.decode_message(msg.arbitration_id, msg.data)  # raises on a bad frame
        assert decoded
        names.add(db.get_message_by_frame_id(msg.arbitration_id).name)
    assert len(names) == 8  # all messages of the protocol: both directions


def test_both_sides_of_the_bus_are_recorded(office_run: Path) -> None:
    msgs = list(iter_messages(office_run / "can.log"))
    ts = [m.timestamp for m in msgs]
    assert ts == sorted(ts)
    by_kind: dict[type, list[float]] = {DriveCmd: [], HostHeartbeat: [], AuxCmd: [], Odometry: []}
    for m in msgs:
        if m.arbitration_id in (0x080, 0x081, 0x090, 0x100):
            f = decode(m)
            by_kind[type(f)].append(m.timestamp)
    np.testing.assert_allclose(np.diff(by_kind[DriveCmd]), 0.02, atol=1e-6)
    np.testing.assert_allclose(np.diff(by_kind[HostHeartbeat]), 0.1, atol=1e-6)
    np.testing.assert_allclose(np.diff(by_kind[Odometry]), 0.01, atol=1e-6)
    assert np.max(np.diff(by_kind[AuxCmd])) <= 0.5 + 1e-6
    assert len(by_kind[DriveCmd]) == 605
    drive = [decode(m) for m in msgs if m.arbitration_id == 0x080]
    assert not any(d.enable for d in drive[:20]) and all(d.enable for d in drive[30:])  # type: ignore[union-attr]


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    def run(seed: int, out: Path) -> bytes:
        run_offline(
            load_world("small"),
            CarModel.from_profile("noisy", [make_effect("motion_skew")]),
            load_drive("small"),
            seed=seed,
            duration_s=4.0,
            out_dir=out,
            progress=False,
        )
        return (out / "can.log").read_bytes() + (out / "truth.csv").read_bytes()

    a, b, c = run(5, tmp_path / "a"), run(5, tmp_path / "b"), run(6, tmp_path / "c")
    assert a == b
    assert a != c
    meta_a = json.loads((tmp_path / "a" / "meta.json").read_text())
    assert meta_a["effects"] == [{"name": "motion_skew"}]
    assert "[effects.motion_skew]" in meta_a["model_toml"]


@pytest.mark.slow
def test_route_drive_runs_to_its_end_without_duration() -> None:
    rx = FrameReceiver()
    result = run_offline(
        load_world("medium"),
        CarModel.from_profile("ideal"),
        load_drive("circle"),
        progress=False,
        on_message=rx.feed,
    )
    rx.flush()
    # the command script ends at 60 s, then the revolution in progress is finished
    assert 60.0 <= result.duration_s <= 60.0 + 0.18182
    stats = rx.stats.as_dict()
    assert {k: stats[k] for k in ERROR_KEYS} == dict.fromkeys(ERROR_KEYS, 0)
    assert stats["scans_complete"] == math.ceil(60.0 / 0.18182)
    assert result.collisions == []
    assert result.truth.shape[1] == 4


def test_replaying_a_recordings_commands_reproduces_it(tmp_path: Path) -> None:
    world, model = load_world("office"), CarModel()
    run_offline(
        world,
        model,
        load_drive("office"),
        seed=9,
        duration_s=5.0,
        out_dir=tmp_path / "a",
        progress=False,
    )
    replay = load_drive(tmp_path / "a")
    assert isinstance(replay, RecordedCommands) and len(replay.rows) == 250
    run_offline(
        world, model, replay, seed=9, duration_s=5.0, out_dir=tmp_path / "b", progress=False
    )
    for name in ("can.log", "truth.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    # another model, same commands: only the gyro (in ODOMETRY frames) differs
    biased = model.with_effects([make_effect("gyro_bias", {"bias_dps": 1.0})])
    run_offline(
        world, biased, load_drive(tmp_path / "a" / "can.log"), seed=9, duration_s=5.0,
        out_dir=tmp_path / "c", progress=False,
    )  # fmt: skip
    a = list(iter_messages(tmp_path / "a" / "can.log"))
    c = list(iter_messages(tmp_path / "c" / "can.log"))
    assert len(a) == len(c)
    differ = {m.arbitration_id for m, n in zip(a, c) if bytes(m.data) != bytes(n.data)}
    assert differ == {0x100}
    assert (tmp_path / "a" / "truth.csv").read_bytes() == (
        tmp_path / "c" / "truth.csv"
    ).read_bytes()


def test_the_models_lidar_rate_is_the_emulators(tmp_path: Path) -> None:
    model = CarModel.from_profile("ideal", lidar_rate_hz=10.0)
    rx = FrameReceiver()
    result = run_offline(
        load_world("office"),
        model,
        load_drive("office"),
        duration_s=2.0,
        out_dir=tmp_path,
        progress=False,
        on_message=rx.feed,
    )
    rx.flush()
    assert result.meta["lidar_period_10us"] == 10000
    assert result.source.lidar.period_s == pytest.approx(0.1)
    stats = rx.stats.as_dict()
    assert stats["scans_complete"] == 20 and stats["scans_partial"] == 0  # 2 s at 10 Hz
    scan = result.source.last_scan()
    assert scan is not None and scan.tick_t_s == pytest.approx(1.9)
