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

from bench._report import table, write_json
from firmware_protocol import codec
from firmware_protocol.receiver import FrameReceiver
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


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
