"""The converters shared by the bridge and the export (no daemon, no files)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from carslam.sensor.types import LaserScan

from .conftest import require_extra

require_extra()


def test_scan_ranges_follow_rep117() -> None:
    from carslam.foxglove.convert import laser_scan, scan_ranges

    status = np.array([0, 1, 2, 0, 0], dtype=np.uint8)
    scan = LaserScan(
        t_s=12.25,
        ranges_m=np.array([1.5, 0.0, 0.0, 20.0, 0.05]),
        status=status,
        angle_min_rad=-0.5,
        angle_increment_rad=0.25,
        range_min_m=0.15,
        range_max_m=12.0,
    )
    r = scan_ranges(scan)
    assert r[0] == 1.5 and np.isposinf(r[1]) and np.isnan(r[2])
    assert np.isnan(r[3]) and np.isnan(r[4])  # HIT outside the sensor limits: not drawn
    msg = laser_scan(scan)
    assert msg is not None
    from foxglove.messages import LaserScan as FoxScan

    assert isinstance(msg, FoxScan)


def test_grid_cells_carry_occupancy_and_colour() -> None:
    from carslam.foxglove.convert import CELL_STRIDE, grid_cells

    grid = np.array([[-1, 0, 100], [50, 0, -1]], dtype=np.int8)
    cells = np.frombuffer(grid_cells(grid), dtype=np.uint8).reshape(2, 3, CELL_STRIDE)
    assert np.array_equal(cells[:, :, 0].view(np.int8), grid)
    assert tuple(cells[0, 1, 1:]) == (255, 255, 255, 255)  # free: white
    assert tuple(cells[0, 2, 1:]) == (0, 0, 0, 255)  # occupied: black
    assert cells[0, 0, 4] < 255  # unknown: see-through


def test_map_odom_composes_to_the_map_pose() -> None:
    from carslam.foxglove.convert import compose, invert

    map_pose = (2.0, -1.0, 2.5)
    odom = (0.3, 0.7, -1.0)
    correction = compose(map_pose, invert(odom))
    got = compose(correction, odom)
    assert got[:2] == pytest.approx(map_pose[:2])
    assert math.remainder(got[2] - map_pose[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def test_can_frames_in_dbc_units() -> None:
    from carslam.foxglove.convert import CanFrameCodec
    from firmware_protocol.frames import LidarScanHeader, Odometry, Stm32Status

    c = CanFrameCodec()
    odo = Odometry(gyro_z=262, wheel_speed=42, pulses_left=3, tick_ms=100, counter=7)
    v = json.loads(c.encode(odo))
    assert v["gyro_z"] == pytest.approx(262 / 131.0, rel=1e-3)  # deg/s
    assert v["wheel_speed"] == 42 and v["tick_ms"] == 100 and v["counter"] == 7
    assert json.loads(c.encode(LidarScanHeader(period=18182)))["period"] == 181820  # us
    assert c.units(Odometry)["unit.gyro_z"] == "deg/s"
    sch = c.schema(Stm32Status)
    assert sch["properties"]["battery_mv"]["description"] == "battery_mv [mV]"
    assert set(sch["properties"]) == set(c.values(Stm32Status()))


def test_json_schema_and_monotonic_log_times() -> None:
    import foxglove

    from carslam.foxglove.convert import TopicWriter, json_schema_of

    s = json_schema_of({"slam": {"neff": 3.5, "ok": True}, "faults": ["x"], "state": "IDLE"})
    assert s["properties"]["slam"]["properties"]["neff"] == {"type": "number"}
    assert s["properties"]["slam"]["properties"]["ok"] == {"type": "boolean"}
    assert s["properties"]["faults"] == {"type": "array", "items": {"type": "string"}}
    w = TopicWriter(foxglove.Context())
    w.pose(2.0, (0.0, 0.0, 0.0))
    w.pose(1.5, (0.0, 0.0, 0.0))  # late: stamped at 2.0 and counted
    w.pose(2.5, (0.0, 0.0, 0.0))
    assert w.counts["/pose"] == 3 and w.stats["reordered_/pose"] == 1
    w.diagnostics(2.5, {"cpu_pct": float("nan"), "slam": {"neff": 4.0}})  # NaN -> null
    w.close()


def test_bridge_integrates_odometry_and_resets_on_restart() -> None:
    from carslam.foxglove.bridge import Bridge, parse_listen
    from carslam.transport.schema import PoseMsg

    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_listen("[::1]:8765") == ("::1", 8765)
    with pytest.raises(Exception, match="HOST:PORT"):
        parse_listen("8765")
    with Bridge("tcp://127.0.0.1:1", listen="127.0.0.1:0") as b:
        # 1 s of driving straight at 1 m/s while turning at 0.5 rad/s, in 50 Hz poses
        for i in range(51):
            b._on_pose(PoseMsg(7, i + 1, 100.0 + i * 0.02, 5.0, 5.0, 0.0, 1.0, 0.5))
        x, y, yaw = b.odom
        assert yaw == pytest.approx(0.5)
        assert math.hypot(x - 5.0, y - 5.0) == pytest.approx(2 * math.sin(0.25) / 0.5, rel=1e-3)
        assert b.topics.counts["/pose"] == 51 and b.topics.counts["/tf"] == 51
        b._on_pose(PoseMsg(8, 1, 50.0, 1.0, 2.0, 3.0))  # another daemon: times start over
        assert b.stats["daemon_restarts"] == 1 and b.odom == (1.0, 2.0, 3.0)
        assert b.topics.stats["reordered_/pose"] == 0 and b.car_t_s == 50.0
        b._on_pose(PoseMsg(7, 99, 101.5, 9.0, 9.0, 0.0))  # the old daemon's, late: dropped
        assert b.stats["daemon_restarts"] == 1 and b.stats["stale_stream_messages"] == 1
        assert b.car_t_s == 50.0 and b.topics.counts["/pose"] == 52


def test_layout_file_is_current_and_names_our_topics() -> None:
    import runpy
    from pathlib import Path

    tool = Path(__file__).resolve().parents[2] / "tools" / "foxglove" / "make_layout.py"
    mod = runpy.run_path(str(tool))
    assert mod["main"](["--check"]) == 0, "run python tools/foxglove/make_layout.py"
    doc = json.loads(mod["OUT"].read_text())
    # the app's layout file: panels by id, a mosaic tree of those ids
    assert {"configById", "layout", "globalVariables", "userNodes"} <= set(doc)
    panels = doc["configById"]
    leaves: list[str] = []

    def walk(node: object) -> None:
        if isinstance(node, str):
            leaves.append(node)
        else:
            assert isinstance(node, dict) and node["direction"] in ("row", "column")
            assert 0 < node["splitPercentage"] < 100
            walk(node["first"])
            walk(node["second"])

    walk(doc["layout"])
    assert sorted(leaves) == sorted(panels)
    kinds = [pid.partition("!")[0] for pid in leaves]
    assert kinds.count("3D") == 1 and kinds.count("Plot") == 4 and "RawMessages" in kinds
    three = panels[next(p for p in leaves if p.startswith("3D!"))]
    assert {"/map", "/scan", "/pose", "/path"} <= set(three["topics"])
    assert three["topics"]["/map"]["colorMode"] == "rgba-fields"
    series = [s["value"] for p, c in panels.items() if p.startswith("Plot!") for s in c["paths"]]
    assert {v.partition(".")[0] for v in series} <= {"/odom", "/diagnostics", "/can/ODOMETRY"}
    assert "/diagnostics.slam.neff" in series and "/diagnostics.cpu_pct" in series
    assert "/odom.linear_velocity.x" in series and "/odom.angular_velocity.z" in series
    raw = [c for p, c in panels.items() if p.startswith("RawMessages!")]
    assert raw[0]["topicPath"] == "/diagnostics"


def test_foxglove_command(capsys: pytest.CaptureFixture[str]) -> None:
    from carslam.cli import main

    # no daemon there: the bridge waits for one, serves, and stops after --duration
    argv = ["foxglove", "--connect", "tcp://127.0.0.1:1", "--listen", "127.0.0.1:0"]
    assert main([*argv, "--duration", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "ws://127.0.0.1:" in out and "0 poses" in out
    assert main(["foxglove", "--connect", "tcp://127.0.0.1:1", "--listen", "nowhere"]) == 2
    assert "--listen 'nowhere': expected HOST:PORT" in capsys.readouterr().err
    assert main(["foxglove", "--connect", "tcp://127.0.0.1:1", "--server-key", "k"]) == 2
    assert "go together" in capsys.readouterr().err
    assert main(["foxglove", "--connect", "udp://x"]) == 2
    assert "unsupported transport" in capsys.readouterr().err
    assert main(["foxglove", "--connect", "tcp://127.0.0.1:1", "--can", "can0"]) == 2
    assert "expected INTERFACE:CHANNEL" in capsys.readouterr().err
    assert main(["foxglove", "--connect", "tcp://127.0.0.1:1", "--can", "nosuchbus:x"]) == 2
    assert "--can nosuchbus:x" in capsys.readouterr().err
