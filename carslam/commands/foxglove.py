"""``carslam foxglove --connect tcp://HOST:PORT [--server-key F --client-key F] [--listen H:P]``
(``[--can INTERFACE:CHANNEL]``: /can/<FRAME> from a bus this machine sees instead of the
daemon's ``can`` topic).

The live Foxglove bridge (docs/foxglove.md): subscribes to a daemon's ZeroMQ streams like
``carslam viewer`` and serves them over the Foxglove WebSocket protocol; in the Foxglove app,
"Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765".  Needs the extra
``carslam[foxglove]`` (imported only when the command runs).
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
from typing import Any

from carslam.errors import ConfigError


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "foxglove",
        description=(
            "Bridge a daemon's ZeroMQ streams (pose, scan, map, diag, can) to the Foxglove"
            " WebSocket protocol: /map, /tf, /pose, /odom, /path, /scan, /diagnostics,"
            " /can/<FRAME> (docs/foxglove.md)."
            " Open it in Foxglove with Open connection -> Foxglove WebSocket."
        ),
    )
    p.add_argument(
        "--connect",
        required=True,
        metavar="tcp://HOST:PORT",
        help="the daemon's PUB endpoint (its ROUTER is PORT + 1), or ipc://PATH",
    )
    p.add_argument(
        "--server-key", metavar="FILE|Z85", help="the daemon's public key (.key file or Z85 text)"
    )
    p.add_argument("--client-key", metavar="FILE", help="this bridge's key pair (.key_secret)")
    p.add_argument(
        "--listen",
        default="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="where the Foxglove WebSocket server listens (default 127.0.0.1:8765)",
    )
    p.add_argument(
        "--can",
        metavar="INTERFACE:CHANNEL",
        help="take /can/<FRAME> from a CAN bus this machine sees (read only: socketcan:can0,"
        " socketcan:vcan0, virtual:NAME, any python-can interface) instead of the daemon's can"
        " topic (which a daemon older than schema 1.1 does not have)",
    )
    p.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)"
    )
    p.set_defaults(func=_do_foxglove)


def _open_can(spec: str) -> Any:
    from firmware_protocol.bus import CanBusError, open_bus

    interface, _, channel = spec.partition(":")
    if not interface or not channel:
        raise ConfigError(f"--can {spec!r}: expected INTERFACE:CHANNEL, e.g. socketcan:can0")
    try:
        return open_bus(interface, channel)
    except CanBusError as exc:
        raise ConfigError(f"--can {spec}: {exc}") from None


def _do_foxglove(args: argparse.Namespace) -> int:
    from carslam.transport.curve import client_security_from_options

    security = client_security_from_options(args.server_key, args.client_key)
    from carslam.foxglove.bridge import Bridge

    can_bus = _open_can(args.can) if args.can else None
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    try:
        with Bridge(args.connect, listen=args.listen, security=security, can_bus=can_bus) as bridge:
            host = args.listen.rpartition(":")[0] or "127.0.0.1"
            print(
                f"carslam foxglove: {args.connect} -> ws://{host}:{bridge.port}"
                " (Foxglove: Open connection -> Foxglove WebSocket); Ctrl-C stops",
                flush=True,
            )
            t0 = time.monotonic()
            bridge.run(stop)
            s = bridge.stats
            print(
                f"carslam foxglove: {time.monotonic() - t0:.0f} s, {s['poses']} poses,"
                f" {s['scans']} scans, {s['maps_sent']} maps sent,"
                f" {s['daemon_restarts']} daemon restarts"
                + (f", {s['can_messages']} CAN messages" if args.can else "")
            )
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return 0
