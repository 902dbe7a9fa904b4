"""``carslam replay``: a recorded drive through the daemon on a virtual bus."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from recorded import make_recording

from carslam.cli import main
from carslam.io.mapfiles import load_map
from carslam.io.trajectory import read_trajectory_csv

pytestmark = pytest.mark.slow

MAP_KEYS = (
    "scans",
    "processed_scans",
    "particles",
    "cpu_s_total",
    "cpu_ms_per_processed_scan",
    "peak_rss_mb",
    "resamplings",
)
CAN_KEYS = (
    "frames",
    "crc_errors",
    "dlc_errors",
    "duplicates",
    "counter_values_missing",
    "lost_frames",
    "unknown_ids",
    "error_frames",
    "stm32_resets",
    "scans_complete",
    "scans_partial",
    "scans_dropped",
    "checksum_mismatches",
)


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("drive")
    make_recording(folder, 12.0, seed=2)
    return folder


def _config(tmp: Path) -> Path:
    f = tmp / "c.toml"
    # replay runs what the daemon runs (no pose graph): carslam map is compared without it
    f.write_text(
        "[slam]\nparticles = 8\nparticles_min = 2\nparticles_max = 16\npose_graph = false\n"
    )
    return f


def test_replay_writes_what_map_writes_and_is_deterministic(drive: Path, tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    out1, out2 = tmp_path / "a", tmp_path / "b"
    assert (
        main(["replay", str(drive), "--out", str(out1), "--config", str(cfg), "--no-progress"]) == 0
    )
    for name in ("trajectory.csv", "online.csv", "map.pgm", "map.yaml", "map.png", "stats.json"):
        assert (out1 / name).is_file(), name
    stats = json.loads((out1 / "stats.json").read_text())
    for key in MAP_KEYS:
        assert key in stats, key
    for key in CAN_KEYS:
        assert key in stats["can"], key
    c = stats["can"]
    assert c["crc_errors"] == c["lost_frames"] == c["scans_dropped"] == 0
    assert c["scans_complete"] >= 60 and stats["scans"] == c["scans_complete"]
    assert stats["daemon"]["scans_dropped_queue"] == 0
    assert stats["daemon"]["frames_sent"] == 0  # read-only
    assert stats["gateway"]["host_frames_seen"] > 500  # the recorded DRIVE_CMDs
    t, _traj = read_trajectory_csv(out1 / "trajectory.csv")
    assert len(t) == stats["scans"] and np.all(np.diff(t) > 0)
    occ, _meta = load_map(out1 / "map.yaml")
    assert (occ == 100).sum() > 50  # the room's walls
    # accuracy against the simulator's truth: a 1 m circle at 0.36 m/s
    assert stats["truth"]["ate_rmse_m"] < 0.15, stats["truth"]
    # same input, same output
    assert (
        main(
            [
                "replay",
                str(drive),
                "--out",
                str(out2),
                "--config",
                str(cfg),
                "--fast",
                "--no-progress",
            ]
        )
        == 0
    )
    assert (out1 / "trajectory.csv").read_bytes() == (out2 / "trajectory.csv").read_bytes()
    assert (out1 / "map.pgm").read_bytes() == (out2 / "map.pgm").read_bytes()


def test_replay_counts_injected_faults(tmp_path: Path) -> None:
    folder = tmp_path / "faulty"
    spec = "drop=0.05,crc=0.02,dup=0.02,dlc=0.01,unknown=0.01,reorder=0.02"
    info = make_recording(folder, 6.0, faults=spec, seed=5)
    out = tmp_path / "out"
    assert (
        main(
            [
                "replay",
                str(folder),
                "--out",
                str(out),
                "--config",
                str(_config(tmp_path)),
                "--no-progress",
            ]
        )
        == 0
    )
    stats = json.loads((out / "stats.json").read_text())
    expected = info["faults"]["expected"]  # type: ignore[index]
    for key in ("crc_errors", "dlc_errors", "duplicates", "unknown_ids", "stm32_resets"):
        assert stats["can"][key] == expected[key], key
    if info["faults"]["ambiguous_gaps"] == 0:  # type: ignore[index]
        assert stats["can"]["lost_frames"] == expected["lost_frames"]
        assert stats["can"]["counter_values_missing"] == expected["counter_values_missing"]


def test_replay_bad_input_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "no such recording folder" in capsys.readouterr().err


def test_replay_equals_carslam_map_on_the_same_drive(drive: Path, tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    a, b = tmp_path / "map", tmp_path / "replay"
    assert main(["map", str(drive), "--out", str(a), "--config", str(cfg), "--no-progress"]) == 0
    assert main(["replay", str(drive), "--out", str(b), "--config", str(cfg), "--no-progress"]) == 0
    for name in ("trajectory.csv", "online.csv", "map.pgm", "map.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    sa = json.loads((a / "stats.json").read_text())
    sb = json.loads((b / "stats.json").read_text())
    assert set(sa) <= set(sb)
    for key in ("scans", "processed_scans", "particles", "resamplings"):
        assert sa[key] == sb[key], key


def test_replay_serves_the_live_streams(drive: Path, tmp_path: Path) -> None:
    import asyncio
    import time

    from carslam.commands.replay import replay_drive
    from carslam.config import load_config
    from carslam.transport.client import StreamClient
    from carslam.transport.config import free_port_pair

    port = free_port_pair()
    pub = f"tcp://127.0.0.1:{port}"

    def watch() -> StreamClient:
        client = StreamClient(pub, f"tcp://127.0.0.1:{port + 1}")
        t_end = time.monotonic() + 6.0
        while time.monotonic() < t_end and client.stats["received_scan"] < 20:
            client.poll(0.05)
        client.close()
        return client

    async def main() -> tuple[dict[str, object], StreamClient]:
        loop = asyncio.get_running_loop()
        watcher = loop.run_in_executor(None, watch)
        doc = await replay_drive(
            drive, tmp_path / "out", load_config(_config(tmp_path)), speed=2.0, serve=pub
        )
        return doc, await watcher

    doc, client = asyncio.run(main())
    assert doc["replay"] == {"speed": 2.0, "served": pub}
    assert client.stats["received_scan"] >= 10 and client.stats["received_pose"] >= 10
