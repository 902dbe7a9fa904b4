"""``carslam viewer``: watch the map, pose, scan and diagnostics of a daemon and drive the car.

    carslam viewer --connect tcp://car.local:7700                  # window + keyboard teleop
    carslam viewer --connect tcp://car.local:7700 \\
        --server-key keys/server.key --client-key keys/viewer.key_secret   # with CURVE
    carslam viewer --headless --out map.png --duration 5          # a PNG, no display needed
    carslam viewer --keygen keys/                                  # server + viewer key pairs

``--connect tcp://HOST:PORT`` means PUB on PORT and ROUTER on PORT + 1 (``ipc://PATH``:
``PATH.pub`` and ``PATH.router``); ``--pub`` / ``--router`` give them one by one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from carslam.errors import TransportError

DEFAULT_CONNECT = "tcp://127.0.0.1:7700"


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "viewer",
        description=(__doc__ or "").replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "keys: arrows/WASD drive, space estop, e enable, l lights, h hazard, b buzzer,"
            " x explore (start / pause)"
        ),
    )
    where = p.add_argument_group("endpoints")
    where.add_argument(
        "--connect",
        metavar="ENDPOINT",
        default=DEFAULT_CONNECT,
        help=f"tcp://HOST:PORT: PUB on PORT, ROUTER on PORT+1 (default {DEFAULT_CONNECT})",
    )
    where.add_argument("--pub", metavar="ENDPOINT", help="PUB endpoint (overrides --connect)")
    where.add_argument("--router", metavar="ENDPOINT", help="ROUTER endpoint (overrides --connect)")
    sec = p.add_argument_group("CurveZMQ")
    sec.add_argument(
        "--server-key", metavar="FILE|Z85", help="the daemon's public key (.key file or Z85 text)"
    )
    sec.add_argument(
        "--client-key", metavar="FILE", help="this viewer's key pair (the .key_secret file)"
    )
    sec.add_argument(
        "--keygen",
        metavar="DIR",
        type=Path,
        help="create CURVE key pairs in DIR (server and viewer, or --key-name) and exit",
    )
    sec.add_argument(
        "--key-name", action="append", metavar="NAME", help="with --keygen: pair(s) to create"
    )
    mode = p.add_argument_group("mode")
    mode.add_argument("--headless", action="store_true", help="no window: write --out and exit")
    mode.add_argument("--out", metavar="FILE.png", type=Path, help="PNG written in headless mode")
    mode.add_argument(
        "--duration",
        metavar="S",
        type=float,
        help="seconds to receive before writing the PNG (default 5) / closing the window",
    )
    mode.add_argument("--view-only", action="store_true", help="no keyboard teleop")
    mode.add_argument(
        "--max-throttle", metavar="PCT", type=int, default=30, help="throttle of a held key (30)"
    )
    mode.add_argument(
        "--max-steering", metavar="PCT", type=int, default=100, help="steering of a held key (100)"
    )
    p.set_defaults(func=_do_viewer)


def _keygen(args: argparse.Namespace) -> int:
    from carslam.transport.curve import generate_keys, load_public_key

    names = args.key_name or ["server", "viewer"]
    pairs = generate_keys(args.keygen, names)
    for public, secret in pairs:
        print(f"{secret}  (secret: keep it private)")
        print(f"{public}  public key {load_public_key(public).decode()}")
    if "server" in names:
        print(
            "\ndaemon config:\n[transport]\n"
            f'curve_server_secret_key_file = "{(args.keygen / "server.key_secret").resolve()}"\n'
            "curve_allowed_client_keys = ["
            + ", ".join(
                f'"{load_public_key(pub).decode()}"' for pub, _ in pairs if pub.stem != "server"
            )
            + "]"
        )
    return 0


def _do_viewer(args: argparse.Namespace) -> int:
    if args.keygen is not None:
        return _keygen(args)
    from carslam.transport.client import StreamClient, derive_endpoints
    from carslam.transport.curve import client_security_from_options
    from carslam.viewer.teleop import KeyboardTeleop

    security = client_security_from_options(args.server_key, args.client_key)
    if args.headless and args.out is None:
        raise TransportError("--headless needs --out FILE.png")
    if args.duration is not None and args.duration <= 0:
        raise TransportError(f"--duration {args.duration} must be > 0 seconds")
    pub, router = derive_endpoints(args.connect)
    pub, router = args.pub or pub, args.router or router
    teleop = None
    if not args.view_only and not args.headless:
        try:
            teleop = KeyboardTeleop(
                max_throttle_pct=args.max_throttle, max_steering_pct=args.max_steering
            )
        except ValueError as exc:
            raise TransportError(f"--max-throttle / --max-steering: {exc}") from None
    with StreamClient(pub, router, security=security) as client:
        if args.headless:
            from carslam.viewer.app import run_headless

            duration = 5.0 if args.duration is None else args.duration
            return run_headless(client, args.out, duration)
        from carslam.viewer.app import run_window

        rc = run_window(client, teleop, duration_s=args.duration)
        if args.out is not None:
            from carslam.viewer.render import render_png

            print(f"wrote {render_png(client, args.out)}", file=sys.stderr)
        return rc
