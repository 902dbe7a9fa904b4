"""CARMEN log and relation file parsing."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from carslam.errors import InputError
from carslam.io.carmen import (
    CarmenOptions,
    CarmenReader,
    CarmenScan,
    classify_ranges,
    count_scans,
    flaser_angles,
    read_carmen,
    read_relations,
)
from carslam.sensor.types import BinStatus


def _flaser(ranges: list[float], pose: tuple[float, float, float], t: str) -> str:
    r = " ".join(f"{v:.2f}" for v in ranges)
    p = " ".join(f"{v:.6f}" for v in pose)
    return f"FLASER {len(ranges)} {r} {p} {p} {t} nohost 0.000000\n"


def _write(tmp_path: Path, text: str, name: str = "log.clf") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_flaser_angles_even_and_odd() -> None:
    a0, inc = flaser_angles(180)
    assert a0 == pytest.approx(-math.pi / 2)
    assert inc == pytest.approx(math.radians(1.0))
    # odd counts span the full 180 deg fan: last beam at +90 deg
    a0, inc = flaser_angles(181)
    assert a0 + 180 * inc == pytest.approx(math.pi / 2)
    a0, inc = flaser_angles(361)
    assert inc == pytest.approx(math.radians(0.5))
    with pytest.raises(ValueError):
        flaser_angles(0)


def test_classify_ranges_no_return_and_missing() -> None:
    r = np.array([1.0, 81.83, 50.0, 49.98, 0.0, -1.0, np.nan, np.inf, 0.05])
    st = classify_ranges(r, no_return_at_m=49.99, min_range_m=0.1)
    assert st.tolist() == [
        BinStatus.HIT,
        BinStatus.NO_RETURN,
        BinStatus.NO_RETURN,
        BinStatus.HIT,
        BinStatus.MISSING,
        BinStatus.MISSING,
        BinStatus.MISSING,
        BinStatus.MISSING,
        BinStatus.MISSING,
    ]


def test_flaser_odom_param_and_comments(tmp_path: Path) -> None:
    text = (
        "# message_name [message contents] ipc_timestamp ipc_hostname logger_timestamp\n"
        "PARAM robot_frontlaser_offset 0.25 nohost 0\n"
        "\n"
        "ODOM 0.000000 0.000000 0.100000 0.200000 0.010000 0.000000 100.000000 nohost 0.1\n"
        + _flaser([1.0, 2.0, 81.83, 3.5], (1.0, 2.0, 0.5), "100.123456")
        + "TRUEPOS 1 2 3 4 5 6 100.2 nohost 0\n"
        + _flaser([4.0, 50.0, 0.0, 1.25], (1.5, 2.5, -0.5), "99.500000")
    )
    scans, reader = read_carmen(_write(tmp_path, text))
    assert len(scans) == 2
    s0, s1 = scans
    assert s0.scan.t_s == 100.123456 and s0.t_text == "100.123456"
    assert s1.scan.t_s == 99.5  # file order kept even when time steps back
    assert [s.scan.source_index for s in scans] == [0, 1]
    assert s0.line_no == 5 and s1.line_no == 7
    assert s0.scan.mount == (0.25, 0.0, 0.0)
    assert (s0.odom.x_m, s0.odom.y_m, s0.odom.yaw_rad) == (1.0, 2.0, 0.5)
    assert s0.scan.ranges_m.tolist() == [1.0, 2.0, 81.83, 3.5]
    assert s0.scan.status.tolist() == [0, 0, 1, 0]
    assert s1.scan.status.tolist() == [0, 1, 2, 0]
    assert s0.scan.angle_min_rad == pytest.approx(-math.pi / 2)
    assert s0.scan.angle_increment_rad == pytest.approx(math.radians(45.0))
    assert reader.params["robot_frontlaser_offset"] == "0.25"
    assert reader.stats["flaser"] == 2
    assert reader.stats["odom"] == 1
    assert reader.stats["param"] == 1
    assert reader.stats["comment_lines"] == 1
    assert reader.stats["blank_lines"] == 1
    assert reader.skipped_messages["TRUEPOS"] == 1
    assert len(reader.odometry) == 1
    o = reader.odometry[0]
    assert (o.t_s, o.yaw_rad, o.v_m_s, o.yaw_rate_rad_s) == (100.0, 0.1, 0.2, 0.01)
    assert count_scans(tmp_path / "log.clf") == 2


def test_max_usable_range_option(tmp_path: Path) -> None:
    p = _write(tmp_path, _flaser([10.0, 30.0, 81.83], (0, 0, 0), "1.0"))
    (s,) = CarmenReader(p, CarmenOptions(max_usable_range_m=25.0)).read_all()
    assert s.scan.status.tolist() == [0, 1, 1]
    assert s.scan.range_max_m == 25.0


def test_robotlaser1(tmp_path: Path) -> None:
    ranges = [1.0, 2.0, 3.0, 8.1, 2.5]
    remissions = [0.1, 0.2]
    laser = (1.0 + 0.2 * math.cos(0.3), 2.0 + 0.2 * math.sin(0.3), 0.3 + 0.1)
    robot = (1.0, 2.0, 0.3)
    line = (
        "ROBOTLASER1 0 -1.570796 3.141593 0.785398 8.0 0.01 0 "
        + f"{len(ranges)} "
        + " ".join(map(str, ranges))
        + f" {len(remissions)} "
        + " ".join(map(str, remissions))
        + " "
        + " ".join(f"{v:.9f}" for v in laser + robot)
        + " 0.5 0.1 0.3 0.2 0.0 1234.567890 host 1234.6\n"
    )
    (s,), reader = read_carmen(_write(tmp_path, line))
    assert reader.stats["robotlaser1"] == 1
    assert s.message == "ROBOTLASER1"
    assert s.scan.angle_min_rad == pytest.approx(-math.pi / 2, abs=1e-6)
    assert s.scan.angle_increment_rad == pytest.approx(math.pi / 4, abs=1e-6)
    # 8.1 >= the message's own max range 8.0 -> NO_RETURN
    assert s.scan.status.tolist() == [0, 0, 0, 1, 0]
    assert s.scan.range_max_m == 8.0
    mx, my, myaw = s.scan.mount
    assert (mx, my, myaw) == pytest.approx((0.2, 0.0, 0.1), abs=1e-9)
    assert (s.odom.x_m, s.odom.y_m, s.odom.yaw_rad) == pytest.approx(robot)
    assert s.odom.v_m_s == 0.5 and s.odom.yaw_rate_rad_s == 0.1
    assert s.t_text == "1234.567890"


BAD_LINES = [
    "FLASER 4 1.0 2.0 3.0\n",  # too short
    "FLASER x 1.0\n",  # bad count
    "FLASER -3 1 2 3\n",  # negative count
    "FLASER 2 1.0 abc 0 0 0 0 0 0 5.0 h 0\n",  # non-number range
    "FLASER 2 1.0 2.0 0 0 0 0 0 0 5.0 h 0 extra more\n",  # too long
    "FLASER 2 1.0 2.0 0 0 nan 0 0 0 5.0 h 0\n",  # non-finite pose
    "ODOM 1 2\n",
    "PARAM robot_frontlaser_offset abc nohost 0\n",
    "ROBOTLASER1 0 -1.57 3.14 0.78 8 0 0 3 1 2\n",
]


@pytest.mark.parametrize("bad", BAD_LINES)
def test_malformed_lines_are_counted_and_skipped(tmp_path: Path, bad: str) -> None:
    good = _flaser([1.0, 2.0], (0, 0, 0), "5.0")
    p = _write(tmp_path, good + bad + good)
    reader = CarmenReader(p)
    scans = reader.read_all()
    assert len(scans) == 2
    assert [s.scan.source_index for s in scans] == [0, 1]
    assert reader.stats["malformed_lines"] == 1
    assert len(reader.problems) == 1
    assert f"{p}:2:" in reader.problems[0]


@pytest.mark.parametrize("bad", BAD_LINES)
def test_malformed_lines_raise_in_strict_mode(tmp_path: Path, bad: str) -> None:
    p = _write(tmp_path, _flaser([1.0, 2.0], (0, 0, 0), "5.0") + bad)
    with pytest.raises(InputError, match=r"log\.clf:2: malformed"):
        CarmenReader(p, CarmenOptions(strict=True)).read_all()


def test_missing_file_is_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read"):
        CarmenReader(tmp_path / "nope.clf").read_all()
    with pytest.raises(InputError, match="cannot read"):
        count_scans(tmp_path / "nope.clf")


def test_read_relations(tmp_path: Path) -> None:
    p = _write(
        tmp_path,
        "# comment\n"
        "976052905.167303 976052911.885496 -0.056990 -0.128430 0 0 0 -1.682210\n"
        "1 2 3\n"
        "10.5 11.5 1.0 2.0 0 0 0 nan\n"
        "10.5 11.5 1.0 2.0 0.0 0.0 0.0 0.5\n",
        "r.relations",
    )
    rel = read_relations(p)
    assert len(rel) == 2
    assert rel.t1_s[0] == 976052905.167303 and rel.t2_s[0] == 976052911.885496
    assert rel.delta.tolist() == [[-0.056990, -0.128430, -1.682210], [1.0, 2.0, 0.5]]
    assert rel.malformed_lines == 2
    assert "r.relations:3:" in rel.problems[0]
    with pytest.raises(InputError, match=r"r\.relations:3:"):
        read_relations(p, strict=True)
    with pytest.raises(InputError, match="no relations"):
        read_relations(_write(tmp_path, "# nothing\n", "empty.relations"))


def _head(reader: CarmenReader, n: int) -> tuple[list[CarmenScan], np.ndarray, np.ndarray]:
    """The first ``n`` scans of ``reader`` (read no further) and their bin statuses and ranges."""
    scans = list(itertools.islice(reader, n))
    st = np.concatenate([s.scan.status for s in scans])
    r = np.concatenate([s.scan.ranges_m for s in scans])
    return scans, st, r


def test_intel_log_head(intel_dataset: tuple[Path, Path]) -> None:
    log_path, rel_path = intel_dataset
    reader = CarmenReader(log_path)
    scans, st, r = _head(reader, 500)
    assert all(s.scan.n_bins == 180 for s in scans)
    assert reader.params["robot_frontlaser_offset"] == "0.0"
    assert reader.stats["malformed_lines"] == 0
    assert np.all(r[st == BinStatus.NO_RETURN] == 81.83)
    assert np.all(r[st == BinStatus.HIT] < 30.0)
    assert scans[0].t_text == "976052857.337530"
    rel = read_relations(rel_path)
    assert len(rel) == 2984 and rel.malformed_lines == 0


def test_aces_log_head(aces_dataset: tuple[Path, Path]) -> None:
    log_path, rel_path = aces_dataset
    reader = CarmenReader(log_path)
    scans, st, r = _head(reader, 500)
    assert np.all(r[st == BinStatus.NO_RETURN] == 50.0)
    assert np.all(r[st == BinStatus.HIT] < 50.0)
    assert reader.params["simulator_num_readings"] == "180"
    assert scans[0].odom.yaw_rad == pytest.approx(-math.pi / 2)
    rel = read_relations(rel_path)
    assert len(rel) == 1279
    # every relation time is the ipc_timestamp of a scan of the log
    times = {s.scan.t_s for s in CarmenReader(log_path)}
    assert set(rel.t1_s.tolist()) <= times and set(rel.t2_s.tolist()) <= times
