"""Configuration of the ZeroMQ transport: the ``[transport]`` section.

    [transport]
    pub_endpoint = "tcp://0.0.0.0:7700"          # PUB: pose, scan, map, diag, can
    router_endpoint = "tcp://0.0.0.0:7701"       # ROUTER: map snapshots and teleop
    curve_server_secret_key_file = "/etc/carslam/keys/server.key_secret"
    curve_allowed_clients_dir = "/etc/carslam/keys/clients"   # *.key files (zmq.auth)
    curve_allowed_client_keys = ["rq:rM>}U?@Lns47E1%kR.o@n%FcmmsL/@{H8]yf7"]
    teleop_enabled = true

A relative key path in a config file is taken relative to that file's directory
(:func:`carslam.config.load_config`).  With teleop enabled on a non-loopback address, CURVE is
required: :func:`carslam.transport.curve.check_security` refuses to start otherwise.  The port
convention (ROUTER = PUB port + 1) is what ``carslam viewer --connect`` assumes; see
docs/transport.md.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

from carslam.config import setting


@dataclass(frozen=True)
class TransportConfig:
    """ZeroMQ endpoints, limits, rates and CURVE keys of the daemon's streams."""

    pub_endpoint: str = setting(
        "tcp://127.0.0.1:7700", doc="PUB socket (pose, scan, map, diag, can); bind address"
    )
    router_endpoint: str = setting(
        "tcp://127.0.0.1:7701", doc="ROUTER socket (map snapshots, teleop); bind address"
    )
    curve_server_secret_key_file: str = setting(
        "",
        doc="zmq.auth secret key file (.key_secret) of the server; empty = CURVE off"
        " (relative = to the config file)",
        path=True,
    )
    curve_allowed_client_keys: tuple[str, ...] = setting(
        [], doc="Z85 public keys (40 characters) of the clients allowed to connect"
    )
    curve_allowed_clients_dir: str = setting(
        "",
        doc="directory of client public key files (*.key, as zmq.auth writes them;"
        " relative = to the config file)",
        path=True,
    )
    max_message_bytes: int = setting(
        1 << 20,
        min=1024,
        max=1 << 28,
        doc="largest message accepted from a peer; map deltas are split to stay under it",
    )
    send_hwm: int = setting(
        100, min=1, max=100_000, doc="PUB high-water mark per subscriber, messages"
    )
    map_keyframe_period_s: float = setting(
        5.0, min=0.1, max=3600.0, doc="a full map keyframe at least this often"
    )
    map_tile_cells: int = setting(32, min=4, max=1024, doc="side of a map delta tile, cells")
    map_compression: str = setting(
        "zlib", choices=("zlib", "none"), doc="compression of map cells on the wire"
    )
    pose_rate_hz: float = setting(
        50.0, min=0.1, max=1000.0, doc="pose messages per second at most (extra calls dropped)"
    )
    teleop_enabled: bool = setting(False, doc="accept teleop commands on the ROUTER socket")
    teleop_lease_s: float = setting(
        0.5,
        min=0.05,
        max=10.0,
        doc="a client driving holds control until silent this long (estop is always accepted)",
    )


#: the port convention: the ROUTER listens on the PUB socket's port + this
ROUTER_PORT_OFFSET = 1


def router_endpoint_for(pub_endpoint: str) -> str:
    """``tcp://HOST:PORT`` (the PUB socket) -> ``tcp://HOST:PORT+1`` (its ROUTER).

    Raises ValueError for anything else (the caller names the option in its error)."""
    head, sep, port = pub_endpoint.rpartition(":")
    if not sep or not head.startswith("tcp://") or len(head) <= len("tcp://"):
        raise ValueError("expected tcp://HOST:PORT")
    if not port.isdigit() or not 0 < int(port) < 65536 - ROUTER_PORT_OFFSET:
        raise ValueError(f"expected tcp://HOST:PORT (PORT < {65536 - ROUTER_PORT_OFFSET})")
    return f"{head}:{int(port) + ROUTER_PORT_OFFSET}"


def local_endpoints(port: int) -> tuple[str, str]:
    """(PUB, ROUTER) endpoints on 127.0.0.1 for ``port`` (e.g. :func:`free_port_pair`'s)."""
    pub = f"tcp://127.0.0.1:{port}"
    return pub, router_endpoint_for(pub)


def free_port_pair() -> int:
    """A TCP port p on 127.0.0.1 with p + 1 free too (PUB and ROUTER, the port convention above).

    Both ports are only probed (bound and closed again), so another process may still take them
    before the caller binds; for local demos, benchmarks and tests.
    """
    while True:
        with socket.socket() as a:
            a.bind(("127.0.0.1", 0))
            port = int(a.getsockname()[1])
        with socket.socket() as b:
            try:
                b.bind(("127.0.0.1", port + ROUTER_PORT_OFFSET))
            except OSError:
                continue
        return port
