"""Ingest benchmark: decode + E2E + scan reassembly of a recorded drive, frames/s on one core.

The drive is built in-process (deterministic, seeded) by
:func:`firmware_protocol.stm32.emulate_drive`: the fake STM32 on its CircleSource (ODOMETRY
at 100 Hz, a 360-bin lidar revolution at 5.5 Hz as header + 120 segments spread over the
revolution + trailer, STATUS at 10 Hz) and a host it obeys (DRIVE_CMD at 50 Hz,
HOST_HEARTBEAT at 10 Hz, AUX_CMD at 2 Hz): ~840 frames/s, like the car.  ``--source
synthetic`` (the former separate generator) is an alias of ``--source emulator``; ``--log``
measures a recorded drive instead.  The whole drive is fed through one
:class:`firmware_protocol.receiver.FrameReceiver` -- exactly the daemon's ingest path --
and the best of ``--repeat`` runs is reported.  For scale, cantools' generic
``Database.decode_message`` is timed on the same frames.

Target: >= 50,000 frames/s (the bus carries ~840/s: 1.7 % of a core at the target).

    python -m bench.ingest [--seconds 60] [--repeat 3] [--source emulator|synthetic] [--seed N]
    python -m bench.ingest --log RECORDING_DIR_OR_LOG
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from pathlib import Path

import can
import numpy as np

from bench._report import table, write_json
from firmware_protocol import codec
from firmware_protocol.frames import (
    AuxCmd,
    DriveCmd,
    Frame,
    HostHeartbeat,
    HostState,
    Odometry,
    Stm32State,
    Stm32Status,
)
from firmware_protocol.receiver import FrameReceiver
from firmware_protocol.scan import ScanSegmenter
from firmware_protocol.stm32 import emulate_drive

TARGET_FRAMES_PER_S = 50_000.0


def emulator_drive(seconds: float = 60.0, seed: int = 0) -> list[can.Message]:
    """``seconds`` of the car's bus traffic: :func:`firmware_protocol.stm32.emulate_drive`."""
    return emulate_drive(seconds, seed)


#: ``--source synthetic`` was a separate traffic generator; it is the emulator now
SOURCES = {"emulator": emulator_drive, "synthetic": emulator_drive}


def _read_log(path: Path) -> list[can.Message]:
    """Every message of a recording (a folder with can.log, or a log file)."""
    from firmware_protocol.recording import iter_messages

    if path.is_dir():
        path = path / "can.log"
    return list(iter_messages(path))


def _time_receiver(msgs: Sequence[can.Message]) -> tuple[float, FrameReceiver, int]:
    rx = FrameReceiver()
    feed = rx.feed
    n_events = 0
    start = time.perf_counter()
    for msg in msgs:
        n_events += len(feed(msg))
    n_events += len(rx.flush())
    return time.perf_counter() - start, rx, n_events


def _time_cantools(msgs: Sequence[can.Message]) -> float:
    db = codec.database()
    dec = db.decode_message
    start = time.perf_counter()
    for msg in msgs:
        dec(msg.arbitration_id, msg.data, scaling=False, decode_choices=False)
    return (time.perf_counter() - start) / max(1, len(msgs))


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.ingest", description=__doc__)
    parser.add_argument("--seconds", type=float, default=60.0, help="length of the drive")
    parser.add_argument("--repeat", type=int, default=3, help="runs; the best is reported")
    parser.add_argument(
        "--source",
        choices=tuple(SOURCES),
        default="emulator",
        help="the drive: the fake STM32 and a host (synthetic: an alias of emulator)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--log", type=Path, help="a recorded drive (folder with can.log, or a log) instead"
    )
    args = parser.parse_args(argv)

    if args.log is not None:
        try:
            msgs = _read_log(args.log)
        except (OSError, ValueError) as exc:  # RecordingError names the file and line
            print(f"bench.ingest: {exc}")
            return 2
        args.source = str(args.log)
        span = msgs[-1].timestamp - msgs[0].timestamp if msgs else 0.0
        args.seconds = span if span > 0 else 1.0
    else:
        msgs = SOURCES[args.source](args.seconds, args.seed)
    if not msgs:
        print("no frames to ingest")
        return 1
    by_kind = {
        "all": msgs,
        "segments only": [m for m in msgs if m.arbitration_id == 0x201],
        "odometry only": [m for m in msgs if m.arbitration_id == 0x100],
    }
    rows = []
    result: dict[str, object] = {}
    rx_all: FrameReceiver | None = None
    for name, sub in by_kind.items():
        best = math.inf
        for _ in range(max(1, args.repeat)):
            elapsed, rx, _ = _time_receiver(sub)
            best = min(best, elapsed)
            if name == "all":
                rx_all = rx
        fps = len(sub) / best
        rows.append(
            {
                "stream": name,
                "frames": len(sub),
                "seconds": best,
                "frames_per_s": fps,
                "us_per_frame": 1e6 * best / len(sub),
            }
        )
    cantools_us = 1e6 * _time_cantools(msgs[: min(len(msgs), 20_000)])
    rows.append(
        {
            "stream": "cantools decode_message (reference)",
            "frames": min(len(msgs), 20_000),
            "us_per_frame": cantools_us,
            "frames_per_s": 1e6 / cantools_us,
        }
    )
    print(table(rows, ["stream", "frames", "seconds", "frames_per_s", "us_per_frame"]))
    assert rx_all is not None
    stats = rx_all.stats.as_dict()
    fps_all = float(rows[0]["frames_per_s"])  # type: ignore[arg-type]
    ok = fps_all >= TARGET_FRAMES_PER_S
    print(
        f"target >= {TARGET_FRAMES_PER_S:.0f} frames/s: {'met' if ok else 'NOT met'} "
        f"({fps_all:.0f} frames/s; scans complete {stats['scans_complete']})"
    )
    result.update(
        {
            "source": args.source,
            "drive_s": args.seconds,
            "frames": len(msgs),
            "frames_per_s": fps_all,
            "us_per_frame": 1e6 / fps_all,
            "target_frames_per_s": TARGET_FRAMES_PER_S,
            "meets_target": ok,
            "bus_frames_per_s": len(msgs) / args.seconds,
            "cpu_fraction_at_bus_rate": len(msgs) / args.seconds / fps_all,
            "cantools_us_per_frame": cantools_us,
            "rows": rows,
            "receive_stats": stats,
        }
    )
    path = write_json("ingest", result)
    print(f"wrote {path}")
    return 0 if ok else 1


# ---------------------------------------------------------------------------------------------
# DEPRECATED -- not used by the benchmark.  The former traffic generator, kept only until the
# protocol tests that still import it build their drives with firmware_protocol.stm32's
# EmulatedDrive / emulate_drive (tests must not depend on bench/); then this section goes.
# It differs from the emulator in one way tests rely on: its STM32 reports BOOT for 0.15 s
# after a (re)boot whatever the host sends (the emulator, like the firmware, leaves BOOT at
# the host's first enable = 0 command).

N_BINS = 360
PERIOD_10US = 18182  # 5.5 Hz


class SyntheticCar:
    """Both ends of the bus as a timeline of encoded messages (no physics: a room echo).

    ``messages(t_end_s)`` returns every frame due up to ``t_end_s`` (seconds since boot),
    timestamps ``t0 + t``; ``reset(t_s)`` restarts the STM32 side like the firmware (BOOT
    status first, counters, tick, scan_id and pulse counters restarted).
    """

    def __init__(self, seed: int = 0, t0: float = 1_700_000_000.0) -> None:
        self.rng = np.random.default_rng(seed)
        self.t0 = t0
        self.segmenter = ScanSegmenter()
        self.counters: dict[int, int] = {}
        self.boot_s = 0.0
        self.t_s = 0.0
        self._next = {"status": 0.0, "odo": 0.0, "scan": 0.0, "drive": 0.0, "hb": 0.0, "aux": 0.0}
        self.scan_id = 0
        self.pulses = 0.0
        self._pending: list[tuple[float, int, can.Message]] = []
        self._seq = 0

    def _counter(self, frame_id: int) -> int:
        c = self.counters.get(frame_id, 0)
        self.counters[frame_id] = (c + 1) & 0xF
        return c

    def _tick(self, t: float) -> int:
        return int((t - self.boot_s) * 1000.0 + 1e-9) % 2048

    def _push(self, t: float, msg: can.Message) -> None:
        self._pending.append((t, self._seq, msg))
        self._seq += 1

    def reset(self, t_s: float) -> None:
        """STM32 reset at ``t_s``: drop the revolution in progress, restart everything."""
        self._pending = [p for p in self._pending if p[0] <= t_s]
        self.boot_s = t_s
        for fid in (Stm32Status.FRAME_ID, Odometry.FRAME_ID):
            self.counters.pop(fid, None)
        self.segmenter.reset()
        self.scan_id = 0
        self.pulses = 0.0
        for key in ("status", "odo", "scan"):
            self._next[key] = t_s

    def _ranges(self, t: float) -> np.ndarray:
        ang = np.arange(N_BINS) * (2 * math.pi / N_BINS) + 0.3 * t
        c, s = np.abs(np.cos(ang)) + 1e-6, np.abs(np.sin(ang)) + 1e-6
        r = np.minimum(2.0 / c, 1.5 / s) * 1000.0
        r += self.rng.normal(0.0, 10.0, N_BINS)
        r[self.rng.random(N_BINS) < 0.01] = 0.0
        return np.clip(r, 0, 12000).astype(np.uint16)

    def _emit_due(self, t_end: float) -> None:
        nx = self._next
        while True:
            key = min(nx, key=nx.__getitem__)
            t = nx[key]
            if t > t_end:
                return
            ts = self.t0 + t
            frame: Frame
            if key == "status":
                state = Stm32State.BOOT if t - self.boot_s < 0.15 else Stm32State.DRIVING
                frame = Stm32Status(
                    state=state,
                    battery_mv=7400,
                    imu_temp=31,
                    counter=self._counter(Stm32Status.FRAME_ID),
                )
                self._push(t, codec.encode(frame, ts))
                nx[key] = t + 0.1
            elif key == "odo":
                self.pulses += 0.5
                p = int(self.pulses) & 0xFF
                frame = Odometry(
                    gyro_z=int(self.rng.normal(0, 300)),
                    wheel_speed=100,
                    pulses_left=p,
                    pulses_right=p,
                    tick_ms=self._tick(t),
                    counter=self._counter(Odometry.FRAME_ID),
                )
                self._push(t, codec.encode(frame, ts))
                nx[key] = t + 0.01
            elif key == "scan":
                period_s = PERIOD_10US * 1e-5
                header, segments, trailer = self.segmenter.frames(
                    self.scan_id, self._ranges(t), self._tick(t), PERIOD_10US, 2
                )
                self.scan_id = (self.scan_id + 1) & 0xFF
                self._push(t, codec.encode(header, ts))
                for seg in segments:
                    ti = t + (3 * seg.segment + 2) * period_s / N_BINS
                    self._push(ti, codec.encode(seg, self.t0 + ti))
                tt = t + period_s * (N_BINS - 0.5) / N_BINS
                self._push(tt, codec.encode(trailer, self.t0 + tt))
                nx[key] = t + period_s
            elif key == "drive":
                frame = DriveCmd(throttle=20, steering=-5, enable=1, counter=self._counter(0x080))
                self._push(t, codec.encode(frame, ts))
                nx[key] = t + 0.02
            elif key == "hb":
                frame = HostHeartbeat(
                    host_state=HostState.RUNNING,
                    cpu_load=350,
                    particles=30,
                    counter=self._counter(0x090),
                )
                self._push(t, codec.encode(frame, ts))
                nx[key] = t + 0.1
            else:
                self._push(t, codec.encode(AuxCmd(headlights=1, counter=self._counter(0x081)), ts))
                nx[key] = t + 0.5

    def messages(self, t_end_s: float) -> list[can.Message]:
        """Every frame due up to ``t_end_s`` in time order."""
        self._emit_due(t_end_s)
        due = sorted(p for p in self._pending if p[0] <= t_end_s)
        self._pending = [p for p in self._pending if p[0] > t_end_s]
        return [m for _, _, m in due]


def synthetic_drive(seconds: float = 60.0, seed: int = 0) -> list[can.Message]:
    """Deprecated (see :class:`SyntheticCar`)."""
    return SyntheticCar(seed).messages(seconds)


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
