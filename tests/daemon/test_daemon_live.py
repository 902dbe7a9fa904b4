"""The daemon embedded on a virtual bus with the fake STM32 in real time."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Harness, make_config

from carslam.io.mapfiles import load_map
from carslam.io.trajectory import read_trajectory_csv
from carslam.teleop import TeleopCommand
from firmware_protocol.frames import DriveCmd, HostHeartbeat, HostState
from firmware_protocol.source import CircleSource

pytestmark = pytest.mark.slow


def test_live_run_ready_stats_drive_and_save(tmp_path: Path) -> None:
    async def main() -> None:
        async with Harness(tmp_path) as h:
            await h.run_for(2.5)
            d = h.daemon
            st = d.stats()
            assert d.host_state == HostState.RUNNING, st["degraded"]
            assert st["can"]["scans_complete"] >= 10
            assert st["source"]["odometry_samples"] >= 200
            assert st["daemon"]["scans_to_slam"] >= 10
            assert st["can"]["crc_errors"] == 0 and st["can"]["lost_frames"] == 0
            assert st["stm32"]["state"] == "IDLE"  # the daemon's enable=0 commands woke it
        assert h.notes[0].get("STATUS") == "loading SLAM kernels"
        assert any(n.get("READY") == 1 for n in h.notes)
        assert any(n.get("STOPPING") == 1 for n in h.notes)
        drives = h.drive_frames()
        span = drives[-1].t_mono - drives[0].t_mono
        assert len(drives) / span == pytest.approx(50, rel=0.15)
        assert all(r.frame.enable == 0 and r.frame.throttle == 0 for r in drives)
        hbs = [r.frame for r in h.host_frames if isinstance(r.frame, HostHeartbeat)]
        assert len(hbs) >= 20 and hbs[-1].host_state in (HostState.RUNNING, HostState.STOPPING)
        assert h.emulator.rx_valid["DRIVE_CMD"] == len(drives)  # E2E counters/CRC right
        state = tmp_path / "state"
        occ, meta = load_map(state / "map.yaml")
        assert occ.size > 0 and meta.resolution_m == pytest.approx(0.05)
        t, poses = read_trajectory_csv(state / "trajectory.csv")
        assert len(t) >= 10 and poses.shape[1] == 3
        assert not list(state.glob(".*tmp")) and not list(state.glob(".map-*"))
        final = json.loads((state / "stats.json").read_text())  # every counter of the run
        assert final["can"]["scans_complete"] >= 10 and final["host_state"] == "STOPPING"

    asyncio.run(main())


def test_teleop_drives_and_deadman_stops_within_250_ms(tmp_path: Path) -> None:
    async def main() -> None:
        src = CircleSource(mode="circle", seed=1)
        throttle, steering = src.circle_command()
        async with Harness(tmp_path, source=src) as h:
            loop = asyncio.get_running_loop()
            await h.run_for(0.3)
            h.daemon.take_command(TeleopCommand(seq=0, enable=False))  # arm: enable 0 -> 1
            for seq in range(1, 41):  # a client at 20 Hz for 2 s
                h.daemon.take_command(
                    TeleopCommand(
                        seq=seq, throttle_pct=throttle, steering_pct=steering, enable=True
                    )
                )
                await asyncio.sleep(0.05)
            vanished = loop.time()
            await h.run_for(0.6)
            d = h.daemon
            assert d.gateway.fusion.distance_m > 0.3  # the car drove
            assert d.teleop.counters.deadman_trips == 1
        drives = h.drive_frames()
        # the fake STM32 stamps arrivals on the same monotonic clock as loop.time()
        moving = [r for r in drives if r.frame.throttle != 0]
        assert moving and moving[-1].frame == DriveCmd(
            throttle=throttle,
            steering=steering,
            enable=1,
            estop=0,
            counter=moving[-1].frame.counter,
        )
        last_moving = moving[-1].t_mono
        assert last_moving - vanished < 0.25 + 0.03  # 30 ms scheduling slack for a busy CI
        after = [r for r in drives if r.t_mono > vanished + 0.28]
        assert after and all(r.frame.throttle == 0 and r.frame.enable == 0 for r in after)

    asyncio.run(main())


def test_config_for_tests_is_valid() -> None:
    cfg = make_config(daemon={"save_period_s": 0.0})
    assert cfg.daemon.save_period_s == 0.0 and cfg.can.interface == "virtual"


def test_firmware_deadman_after_a_stall_needs_a_rearm(tmp_path: Path) -> None:
    async def main() -> None:
        src = CircleSource(mode="circle", seed=2)
        throttle, steering = src.circle_command()
        async with Harness(tmp_path, source=src) as h:
            d = h.daemon
            car = h.emulator.source
            assert isinstance(car, CircleSource)
            await h.run_for(0.3)
            await h.client(0.1, throttle, steering, enable=False, period_s=0.05)
            await h.client(0.8, throttle, steering, period_s=0.05)
            assert car.v_m_s > 0  # driving
            real_send = d.tx.send
            # the daemon "stalls": nothing reaches the bus
            d.tx.send = lambda frame: False  # type: ignore[method-assign]
            await h.client(0.4, throttle, steering, period_s=0.05)
            d.tx.send = real_send  # type: ignore[method-assign]
            # the client keeps asking to drive ...
            await h.client(0.6, throttle, steering, period_s=0.05)
            assert d.counters.firmware_deadman_trips == 1
            assert d.teleop.rearm_required
            assert car.v_m_s == 0  # ... but the car stands
            await h.client(0.1, throttle, steering, enable=False, period_s=0.05)  # re-arm
            await h.client(0.6, throttle, steering, period_s=0.05)
            assert car.v_m_s > 0
            assert d.gateway.stm32_state().state_name == "DRIVING"

    asyncio.run(main())


def test_bus_recording_has_both_directions_and_replays(tmp_path: Path) -> None:
    from firmware_protocol.recording import is_host_frame, iter_messages

    cfg = make_config(can={"record_path": "bus.log", "record_max_bytes": 10_000_000})

    async def main() -> None:
        async with Harness(tmp_path, config=cfg) as h:
            await h.run_for(2.0)

    asyncio.run(main())
    logs = sorted((tmp_path / "state").glob("bus*.log"))
    assert logs, list((tmp_path / "state").iterdir())
    msgs = [m for p in logs for m in iter_messages(p)]
    host = [m for m in msgs if is_host_frame(m)]
    assert len(host) >= 80  # DRIVE_CMD 50 Hz + heartbeats, as sent by the daemon
    assert len(msgs) - len(host) >= 1000  # the STM32's frames
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "can.log").write_bytes(logs[0].read_bytes())
    from carslam.cli import main as cli

    assert cli(["replay", str(folder), "--out", str(tmp_path / "replayed"), "--no-progress"]) == 0
