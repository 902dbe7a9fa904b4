"""ROUTER = PUB port + 1: computed in carslam.transport.config only, used by every caller."""

from __future__ import annotations

import pytest

from carslam.commands.replay import router_for
from carslam.errors import ConfigError, TransportError
from carslam.transport.client import derive_endpoints
from carslam.transport.config import (
    ROUTER_PORT_OFFSET,
    free_port_pair,
    local_endpoints,
    router_endpoint_for,
)


def test_router_is_the_next_port() -> None:
    assert ROUTER_PORT_OFFSET == 1
    assert router_endpoint_for("tcp://10.0.0.2:7700") == "tcp://10.0.0.2:7701"
    assert derive_endpoints("tcp://car:7700") == ("tcp://car:7700", "tcp://car:7701")
    assert router_for("tcp://0.0.0.0:9000") == "tcp://0.0.0.0:9001"
    port = free_port_pair()
    assert local_endpoints(port) == (f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}")
    assert derive_endpoints("ipc:///tmp/x") == ("ipc:///tmp/x.pub", "ipc:///tmp/x.router")


@pytest.mark.parametrize(
    "bad", ["tcp://host", "tcp://:7700", "udp://h:1", "tcp://h:65535", "tcp://h:x"]
)
def test_bad_endpoints_name_the_option(bad: str) -> None:
    with pytest.raises(ValueError, match="expected tcp://HOST:PORT"):
        router_endpoint_for(bad)
    with pytest.raises(ConfigError, match="--serve"):
        router_for(bad)
    if bad.startswith("tcp://"):
        with pytest.raises(TransportError, match="--connect"):
            derive_endpoints(bad)
