"""A teleop client of ``carslam run`` in a process of its own (used by tests/hil/guest_daemon.py).

::

    python tests/hil/daemon_client.py --pub tcp://127.0.0.1:PORT --log FILE.jsonl
        [--throttle 15] [--steering 40] [--shuttle-s 2.0]

It connects a :class:`carslam.transport.client.StreamClient` and every 50 ms (the viewer's
keyboard rate, :data:`carslam.transport.pilot.PILOT_PERIOD_S`) sends a drive command: the car
shuttles, ``--shuttle-s`` forward then as long in reverse with the same steering, so it stays
within a metre of where it started.  Like :class:`carslam.transport.pilot.ScriptedPilot` it
sends one enable = 0 command whenever a new ``diag`` says ``teleop.rearm_required`` (a daemon
that has just started, an STM32 reset).  Signals: SIGUSR1 presses the e-stop (``estop = true``
on every command from then on), SIGUSR2 goes back to driving; SIGTERM ends it.  ``--paused``:
start (imports done) but connect only at the first SIGUSR2.  ``--idle`` (a laptop watching
the explorer drive, used by tests/hil/guest_explore.py): connect and send nothing -- no drive
command, no re-arm, which would pause the explorer -- until SIGUSR1 presses the e-stop (every
50 ms as above); SIGUSR2 then sends one release (``estop = false, enable = false``: the
client that pressed it may release it) and it is idle again.

Everything goes to ``--log`` as JSON lines, each flushed at once so that a SIGKILL leaves a
complete log up to the kill: ``cmd`` (wall time *after* the send, so a last command is never
later than logged), ``pose`` (every new pose with its ``t_s`` stamp), ``map`` (the assembled
map's size and known cells, once a second), ``diag`` (the daemon's ``diag`` as received) and
``stats`` (the client's counters, at the end).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from carslam.transport.client import StreamClient, derive_endpoints
from carslam.transport.pilot import PILOT_PERIOD_S


class Log:
    def __init__(self, fh: TextIO) -> None:
        self.fh = fh

    def __call__(self, kind: str, **fields: Any) -> None:
        fields["k"] = kind
        fields.setdefault("wall", time.time())
        self.fh.write(json.dumps(fields, default=str) + "\n")
        self.fh.flush()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--pub", required=True, help="the daemon's PUB endpoint (ROUTER = port + 1)")
    p.add_argument("--log", type=Path, required=True)
    p.add_argument("--throttle", type=int, default=15)
    p.add_argument("--steering", type=int, default=40)
    p.add_argument("--shuttle-s", type=float, default=2.0)
    p.add_argument("--paused", action="store_true", help="connect only at the first SIGUSR2")
    p.add_argument("--idle", action="store_true", help="send only the e-stop and its release")
    args = p.parse_args(argv)

    state = {"estop": False, "stop": False, "paused": args.paused, "release": False}

    def on_signal(signum: int, _frame: Any) -> None:
        if signum == signal.SIGUSR1:
            state["estop"] = True
        elif signum == signal.SIGUSR2:
            state["release"] = args.idle and state["estop"]
            state["estop"] = state["paused"] = False
        else:
            state["stop"] = True

    for sig in (signal.SIGUSR1, signal.SIGUSR2, signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    pub, router = derive_endpoints(args.pub)
    while state["paused"] and not state["stop"]:  # imported and ready: start at once when told
        time.sleep(0.01)
    with args.log.open("a", encoding="utf-8") as fh, StreamClient(pub, router) as client:
        log = Log(fh)
        log("start", pub=pub, router=router)
        rearmed_at: tuple[int, int] | None = None
        last_pose: tuple[int, int] | None = None
        last_diag: tuple[int, int] | None = None
        next_map_s = 0.0
        t0 = next_s = time.monotonic()
        while not state["stop"]:
            diag = client.diag
            rearm = False
            if diag is not None and (diag.stream, diag.seq) != last_diag:
                last_diag = (diag.stream, diag.seq)
                log("diag", stream=diag.stream, seq=diag.seq, data=diag.data)
                teleop = diag.data.get("teleop", {})
                if teleop.get("rearm_required") and rearmed_at != last_diag:
                    rearmed_at, rearm = last_diag, True
            if state["estop"]:
                cmd = client.send_command(estop=True)
                log("cmd", seq=cmd.seq, enable=False, estop=True, throttle=0)
            elif state["release"]:
                state["release"] = False
                cmd = client.send_command(estop=False, enable=False)
                log("cmd", seq=cmd.seq, enable=False, estop=False, throttle=0, release=True)
            elif args.idle:
                pass
            elif rearm:
                cmd = client.send_command(enable=False)
                log("cmd", seq=cmd.seq, enable=False, estop=False, throttle=0)
            else:
                forward = int((time.monotonic() - t0) / args.shuttle_s) % 2 == 0
                throttle = args.throttle if forward else -args.throttle
                cmd = client.send_command(
                    throttle_pct=throttle, steering_pct=args.steering, enable=True
                )
                log("cmd", seq=cmd.seq, enable=True, estop=False, throttle=throttle)
            next_s += PILOT_PERIOD_S
            while (wait := next_s - time.monotonic()) > 0 and not state["stop"]:
                client.poll(wait)
                pose = client.pose
                if pose is not None and (pose.stream, pose.seq // 5) != last_pose:
                    last_pose = (pose.stream, pose.seq // 5)  # 10 of the 50 poses a second
                    log("pose", stream=pose.stream, t_s=pose.t_s, x=pose.x_m, y=pose.y_m,
                        yaw=pose.yaw_rad)  # fmt: skip
            if time.monotonic() >= next_map_s and client.map.state is not None:
                next_map_s = time.monotonic() + 1.0
                grid = client.map.state.grid
                log("map", stream=client.map.state.stream, shape=list(grid.shape),
                    known=int(np.count_nonzero(grid >= 0)),
                    occupied=int(np.count_nonzero(grid > 50)))  # fmt: skip
        log("stats", stats=dict(client.stats), map=dict(client.map.stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
