"""``carslam export``: a simulator drive and its SLAM output as MCAP, read back with ``mcap``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from carslam.cli import main
from carslam.io.trajectory import read_trajectory_csv

from .conftest import FAULTS, require_extra, simulate

require_extra()

from .decode import Decoders  # noqa: E402

pytestmark = pytest.mark.slow

PROTOBUF_TOPICS = {
    "/map": "foxglove.Grid",
    "/tf": "foxglove.FrameTransforms",
    "/tf_static": "foxglove.FrameTransforms",
    "/pose": "foxglove.PoseInFrame",
    "/odom": "foxglove.Odometry",
    "/path": "foxglove.PosesInFrame",
    "/scan": "foxglove.LaserScan",
    "/truth": "foxglove.PoseInFrame",
    "/world": "foxglove.SceneUpdate",
}
CAN_IDS = {
    "ODOMETRY": 0x100,
    "STM32_STATUS": 0x0A0,
    "DRIVE_CMD": 0x080,
    "AUX_CMD": 0x081,
    "HOST_HEARTBEAT": 0x090,
}


def read_mcap(path: Path) -> tuple[Any, dict[str, list[tuple[int, Any]]], Any]:
    """(summary, topic -> [(log_time, decoded)], schemas by topic) of an MCAP file."""
    from mcap.reader import make_reader

    dec = Decoders()
    by_topic: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    schemas: dict[str, Any] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            schemas[channel.topic] = (schema, channel)
            value = dec.decode(
                schema.name, schema.encoding, schema.data, channel.message_encoding, msg.data
            )
            by_topic[channel.topic].append((msg.log_time, value))
    return summary, by_topic, schemas


def validate_mcap(path: Path) -> int:
    """Read every record with CRC checks (the library's own validation); the record count."""
    from mcap.records import Footer
    from mcap.stream_reader import StreamReader

    n = 0
    last = None
    with path.open("rb") as f:
        for record in StreamReader(f, validate_crcs=True).records:
            n += 1
            last = record
    assert isinstance(last, Footer)
    return n


def frame_counts(can_log: Path) -> Counter[int]:
    ids: Counter[int] = Counter()
    for line in can_log.read_text().splitlines():
        ident = line.split()[2].partition("#")[0]
        ids[int(ident, 16)] += 1
    return ids


def yaw_of(q: Any) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def stamp_s(ts: Any) -> float:
    return ts.seconds + ts.nanos * 1e-9


@pytest.fixture(scope="module")
def exported(sim_drive: Path, sim_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    out = tmp_path_factory.mktemp("fox-export") / "drive.mcap"
    assert main(["export", str(sim_drive), "--map", str(sim_map), "--mcap", str(out)]) == 0
    return out, read_mcap(out)


def test_topics_and_schemas(exported: Any) -> None:
    _path, (_summary, by_topic, schemas) = exported
    for topic, name in PROTOBUF_TOPICS.items():
        schema, channel = schemas[topic]
        assert (schema.name, schema.encoding, channel.message_encoding) == (
            name,
            "protobuf",
            "protobuf",
        ), topic
    for frame in CAN_IDS:
        schema, channel = schemas[f"/can/{frame}"]
        assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
        js = json.loads(schema.data)
        assert js["title"] == f"carslam.can.{frame}"
        # every field of a message is a DBC signal, and has its description
        _, first = by_topic[f"/can/{frame}"][0]
        assert set(first) == set(js["properties"]), frame
    odo = json.loads(schemas["/can/ODOMETRY"][0].data)["properties"]
    assert odo["gyro_z"]["description"] == "gyro_z [deg/s]"
    assert odo["wheel_speed"]["description"] == "wheel_speed [cm/s]"
    assert schemas["/can/ODOMETRY"][1].metadata["unit.gyro_z"] == "deg/s"
    diag = json.loads(schemas["/diagnostics"][0].data)
    assert diag["properties"]["can"]["properties"]["crc_errors"] == {"type": "number"}
    assert schemas["/scan"][1].metadata["range_max_m"] == "12.0"


def test_counts_equal_the_drives_frames(exported: Any, sim_drive: Path, sim_map: Path) -> None:
    _path, (summary, by_topic, _schemas) = exported
    ids = frame_counts(sim_drive / "can.log")
    for frame, fid in CAN_IDS.items():
        assert len(by_topic[f"/can/{frame}"]) == ids[fid], frame
    assert len(by_topic["/odom"]) == len(by_topic["/tf"]) == ids[0x100]
    assert len(by_topic["/scan"]) == ids[0x200]  # every LIDAR_SCAN_HEADER: a scan
    t, _traj = read_trajectory_csv(sim_map / "trajectory.csv")
    assert len(by_topic["/path"]) == len(t) == len(by_topic["/scan"])
    truth_rows = len((sim_drive / "truth.csv").read_text().splitlines()) - 1
    assert len(by_topic["/truth"]) == truth_rows
    assert len(by_topic["/map"]) == len(by_topic["/world"]) == len(by_topic["/tf_static"]) == 1
    assert 9 <= len(by_topic["/diagnostics"]) <= 11  # 1 Hz over 10 s
    stats = summary.statistics
    assert stats.message_count == sum(len(v) for v in by_topic.values())
    for cid, n in stats.channel_message_counts.items():
        assert len(by_topic[summary.channels[cid].topic]) == n


def test_times_are_monotonic_and_the_drives_own(exported: Any, sim_drive: Path) -> None:
    _path, (_summary, by_topic, _schemas) = exported
    for topic, msgs in by_topic.items():
        times = [t for t, _ in msgs]
        assert times == sorted(times), topic
    first = float(sim_drive.joinpath("can.log").read_text().split(maxsplit=1)[0].strip("()"))
    for topic in ("/odom", "/scan", "/pose"):
        for log_time, m in by_topic[topic]:
            assert log_time == round(stamp_s(m.timestamp) * 1e9), topic  # header = log time
    # ODOMETRY frames are stamped with their odometry pose's (tick-mapped) time
    assert [t for t, _ in by_topic["/can/ODOMETRY"]] == [t for t, _ in by_topic["/odom"]]
    assert abs(by_topic["/odom"][0][0] * 1e-9 - first) < 0.05
    assert by_topic["/odom"][-1][0] * 1e-9 - first == pytest.approx(10.0, abs=0.1)
    speed = [m.linear_velocity.x for _, m in by_topic["/odom"]]
    assert 0.1 < max(speed) < 3.0  # the drive's speed (m/s) for the speed plot


def test_path_is_trajectory_csv(exported: Any, sim_map: Path) -> None:
    _path, (_summary, by_topic, _schemas) = exported
    t, traj = read_trajectory_csv(sim_map / "trajectory.csv")
    paths = by_topic["/path"]
    for k, (log_time, msg) in enumerate(paths):
        assert msg.frame_id == "map"
        assert len(msg.poses) == k + 1
        assert log_time == round(t[k] * 1e9)
    _, last = paths[-1]
    got = np.array([(p.position.x, p.position.y, yaw_of(p.orientation)) for p in last.poses])
    assert np.allclose(got[:, :2], traj[:, :2], atol=1e-9, rtol=0)
    dyaw = (got[:, 2] - traj[:, 2] + math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(dyaw)) < 1e-9
    # /pose follows the SLAM poses: just after each scan it is near that scan's SLAM pose
    pose_t = np.array([lt for lt, _ in by_topic["/pose"]], dtype=np.int64)
    pose_xy = np.array([(m.pose.position.x, m.pose.position.y) for _, m in by_topic["/pose"]])
    near = 0
    for k in range(1, len(t)):
        i = int(np.searchsorted(pose_t, round(t[k] * 1e9)))
        if i < len(pose_t) and np.hypot(*(pose_xy[i] - traj[k, :2])) < 0.2:
            near += 1
    assert near >= 0.9 * (len(t) - 1), (near, len(t))
    assert np.all(np.diff(pose_t) >= 19_980_000)  # at most 50 Hz, as the daemon streams it


def test_map_grid_equals_the_map_files(exported: Any, sim_map: Path) -> None:
    from carslam.io.mapfiles import load_map

    occ, meta = load_map(sim_map / "map.yaml")
    _path, (_summary, by_topic, _schemas) = exported
    _, grid = by_topic["/map"][0]
    assert (grid.column_count, grid.cell_stride, grid.row_stride) == (
        occ.shape[1],
        5,
        5 * occ.shape[1],
    )
    assert grid.cell_size.x == meta.resolution_m
    assert (grid.pose.position.x, grid.pose.position.y) == pytest.approx(meta.origin[:2])
    cells = np.frombuffer(grid.data, dtype=np.uint8).reshape(occ.shape[0], occ.shape[1], 5)
    assert np.array_equal(cells[:, :, 0].view(np.int8), occ)
    assert {f.name for f in grid.fields} == {"occupancy", "red", "green", "blue", "alpha"}


def test_scan_bins_and_frames(exported: Any) -> None:
    _path, (_summary, by_topic, _schemas) = exported
    _, scan = by_topic["/scan"][5]
    n = len(scan.ranges)
    assert n == 360 and scan.frame_id == "laser"
    assert scan.start_angle == pytest.approx(0.0)
    assert scan.end_angle == pytest.approx(2 * math.pi * 359 / 360)
    r = np.array(scan.ranges)
    assert np.all((r[np.isfinite(r)] >= 0.0) & (r[np.isfinite(r)] <= 12.0))
    _, tf = by_topic["/tf"][-1]
    edges = {(x.parent_frame_id, x.child_frame_id) for x in tf.transforms}
    assert edges == {("map", "odom"), ("odom", "base_link"), ("base_link", "laser")}
    _, static = by_topic["/tf_static"][0]
    assert [(x.parent_frame_id, x.child_frame_id) for x in static.transforms] == [("world", "map")]
    _, world = by_topic["/world"][0]
    assert world.entities[0].frame_id == "world" and len(world.entities[0].lines[0].points) >= 8


def test_file_passes_mcap_validation(exported: Any) -> None:
    path, _ = exported
    assert validate_mcap(path) > 100
    from mcap.reader import make_reader

    with path.open("rb") as f:
        meta = list(make_reader(f).iter_metadata())
    report = json.loads(meta[0].metadata["report"])
    assert meta[0].name == "carslam.export" and report["topics"]["/scan"] > 0


def test_damaged_log_exports_what_is_good(tmp_path: Path) -> None:
    from firmware_protocol.receiver import FrameEvent, FrameReceiver
    from firmware_protocol.recording import iter_messages

    drive = tmp_path / "faulty"
    info = simulate(drive, seconds=6.0, faults=FAULTS)
    expected = info["meta"]["faults"]["report"]["expected"]  # type: ignore[index]
    log = drive / "can.log"
    lines = log.read_text().splitlines(keepends=True)
    lines.insert(len(lines) // 3, "this is not a candump line\n")
    lines.insert(len(lines) // 2, "(12.5) can0 1XY#0011\n")
    lines.append(lines[-1][: len(lines[-1]) // 2])  # a torn last line
    log.write_text("".join(lines))
    out = tmp_path / "faulty.mcap"
    assert main(["export", str(drive), "--mcap", str(out), "--json"]) == 0
    from carslam.foxglove.export import export_drive

    report = export_drive(drive, tmp_path / "again.mcap")
    skipped = report.skipped
    assert skipped["log_lines"] == 3
    for key in ("crc_errors", "dlc_errors", "duplicates", "unknown_ids"):
        assert skipped[key] == expected[key], key
    assert skipped["crc_errors"] > 0
    # every E2E-valid decoded frame is exported, nothing else
    rx = FrameReceiver()
    good: Counter[str] = Counter()
    for msg in iter_messages(log, strict=False):
        for ev in rx.feed(msg):
            if isinstance(ev, FrameEvent):
                good[type(ev.frame).NAME] += 1
    _summary, by_topic, _schemas = read_mcap(out)
    for name, n in good.items():
        assert len(by_topic[f"/can/{name}"]) == n, name
    assert validate_mcap(out) > 100
    assert report.topics["/scan"] > 20


def test_export_errors_and_output(tmp_path: Path, sim_drive: Path, capsys: Any) -> None:
    assert main(["export", str(tmp_path / "nope"), "--mcap", str(tmp_path / "x.mcap")]) == 2
    assert "no such recording folder" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()
    bad = ["export", str(sim_drive), "--map", str(tmp_path), "--mcap", str(tmp_path / "y.mcap")]
    assert main(bad) == 2
    assert "trajectory.csv" in capsys.readouterr().err
    assert main(["export", str(sim_drive), "--mcap", str(tmp_path / "z.mcap")]) == 0
    text = capsys.readouterr().out
    assert "nothing skipped" in text and "/can/ODOMETRY" in text and "/path" not in text


def test_missing_extra_is_one_clear_error(tmp_path: Path, sim_drive: Path) -> None:
    code = (
        "import sys; sys.modules['foxglove'] = None\n"
        "from carslam.cli import main\n"
        f"sys.exit(main(['export', {str(sim_drive)!r}, '--mcap', {str(tmp_path / 'o.mcap')!r}]))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert "pip install 'carslam[foxglove]'" in run.stderr
    assert "Traceback" not in run.stderr


def test_the_cars_install_never_imports_foxglove() -> None:
    code = (
        "import sys\n"
        "import carslam.daemon, carslam.cli, carslam.commands.run, carslam.commands.foxglove\n"
        "import carslam.commands.export\n"
        "from carslam.cli import build_parser\n"
        "build_parser(['run'])\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('foxglove', 'mcap', 'websockets')]\n"
        "assert not bad, bad\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
