"""``carslam explore``: start, pause or stop the daemon's explorer, or ask for its state.

    carslam explore --connect tcp://car.local:7700 start     # the car explores by itself
    carslam explore --connect tcp://car.local:7700 status    # state and counters
    carslam explore --connect tcp://car.local:7700 pause     # stand, keep the goal
    carslam explore --connect tcp://car.local:7700 stop      # stand, drop the goal
    carslam explore --connect tcp://car.local:7700 \\
        --server-key keys/server.key --client-key keys/viewer.key_secret start   # with CURVE

``--connect tcp://HOST:PORT`` means the ROUTER on PORT + 1 (``ipc://PATH``: ``PATH.router``),
as for ``carslam viewer``; ``--router`` gives it directly.  Exit status 0 when the daemon
accepted the request, 1 when it refused it (the reason is printed: ``teleop_disabled``,
``not_in_control``, ``estop_latched``, ``explore_unavailable`` -- the daemon runs no explorer,
``[explore] enabled = false``, the default ...), 2 when it did not answer.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from carslam.errors import TransportError
from carslam.transport.schema import EXPLORE_ACTIONS

DEFAULT_CONNECT = "tcp://127.0.0.1:7700"


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "explore",
        description=(__doc__ or "").replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("action", choices=EXPLORE_ACTIONS, help="what the explorer should do")
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        default=DEFAULT_CONNECT,
        help=f"tcp://HOST:PORT: the ROUTER is on PORT+1 (default {DEFAULT_CONNECT})",
    )
    p.add_argument("--router", metavar="ENDPOINT", help="ROUTER endpoint (overrides --connect)")
    p.add_argument(
        "--server-key", metavar="FILE|Z85", help="the daemon's public key (.key file or Z85 text)"
    )
    p.add_argument("--client-key", metavar="FILE", help="this client's key pair (.key_secret)")
    p.add_argument(
        "--timeout", metavar="S", type=float, default=3.0, help="wait this long for the answer"
    )
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    p.set_defaults(func=_do_explore)


def _do_explore(args: argparse.Namespace) -> int:
    from carslam.transport.client import derive_endpoints, explore_request
    from carslam.transport.curve import client_security_from_options

    security = client_security_from_options(args.server_key, args.client_key)
    if not args.timeout > 0:
        raise TransportError(f"--timeout {args.timeout} must be > 0 seconds")
    router = args.router or derive_endpoints(args.connect)[1]
    reply = explore_request(router, args.action, security=security, timeout_s=args.timeout)
    if args.json:
        out = {"accepted": reply.accepted, "reason": reply.reason, "state": reply.state}
        print(json.dumps({**out, "counters": reply.counters}, sort_keys=True))
    else:
        verdict = "accepted" if reply.accepted else f"REFUSED: {reply.reason}"
        print(f"explore {args.action}: {verdict}; the explorer is {reply.state}")
        for key in sorted(reply.counters):
            if key != "state":
                print(f"  {key}: {reply.counters[key]}")
    if not reply.accepted:
        print(f"carslam explore: refused ({reply.reason})", file=sys.stderr)
    return 0 if reply.accepted else 1
