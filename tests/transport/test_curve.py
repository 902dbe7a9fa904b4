"""CURVE: only allow-listed clients connect and drive; teleop off-loopback needs CURVE."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from carslam.errors import ConfigError, TransportError
from carslam.transport import curve, schema
from carslam.transport.client import StreamClient, explore_request
from carslam.transport.publisher import StreamPublisher
from carslam.transport.server import CommandServer
from tests.transport.conftest import make_config, wait_for


@pytest.fixture
def keys(tmp_path):
    curve.generate_keys(tmp_path, ["server", "viewer", "intruder"])
    return tmp_path


def _curve_config(keys, **kw):
    viewer_public = curve.load_public_key(keys / "viewer.key")
    return make_config(
        curve_server_secret_key_file=str(keys / "server.key_secret"),
        curve_allowed_client_keys=[viewer_public.decode()],
        teleop_enabled=True,
        **kw,
    )


def _client(pub_endpoint, router_endpoint, ctx, keys, who: str) -> StreamClient:
    sec = curve.client_security(keys / "server.key", keys / f"{who}.key_secret")
    return StreamClient(pub_endpoint, router_endpoint, ctx=ctx, security=sec)


def test_allow_listed_client_drives_and_sees_map(ctx, server_factory, keys) -> None:
    config = _curve_config(keys)
    with StreamPublisher(ctx, config) as pub:
        srv = server_factory(config, pub.map_snapshot)
        pub.publish_map(np.zeros((8, 8), np.int8), (0.0, 0.0), 0.1)
        client = _client(pub.endpoint, srv.endpoint, ctx, keys, "viewer")
        assert wait_for(lambda: client.map.state is not None, step=lambda: client.poll(0.01))
        client.send_command(throttle_pct=15, enable=True)
        assert wait_for(lambda: client.last_ack is not None, step=lambda: client.poll(0.01))
        assert client.last_ack == schema.AckReply(1, True)
        assert wait_for(lambda: len(srv.commands) == 1)
        viewer_key = curve.load_public_key(keys / "viewer.key").decode()
        assert srv.commands[0].client == viewer_key  # the CURVE identity, not a socket id
        client.close()


def test_unlisted_or_plain_client_cannot_drive(ctx, server_factory, keys) -> None:
    config = _curve_config(keys, curve_allowed_clients_dir="")
    with StreamPublisher(ctx, config) as pub:
        srv = server_factory(config, pub.map_snapshot)
        intruder = _client(pub.endpoint, srv.endpoint, ctx, keys, "intruder")
        plain = StreamClient(pub.endpoint, srv.endpoint, ctx=ctx)
        for _ in range(20):
            intruder.send_command(throttle_pct=100, enable=True)
            plain.send_command(throttle_pct=100, enable=True)
            pub.publish_pose(0.0, 0.0, 0.0, 0.0)
            intruder.poll(0.02)
            plain.poll(0.02)
        assert srv.commands == []
        assert intruder.last_ack is None and plain.last_ack is None
        assert intruder.pose is None and plain.pose is None  # cannot subscribe either
        assert curve.AUTHENTICATORS.stats["curve_denied"] >= 1
        intruder.close()
        plain.close()


def test_keys_from_a_directory(ctx, server_factory, keys, tmp_path_factory) -> None:
    clients = tmp_path_factory.mktemp("clients")
    (clients / "viewer.key").write_bytes((keys / "viewer.key").read_bytes())
    config = make_config(
        curve_server_secret_key_file=str(keys / "server.key_secret"),
        curve_allowed_clients_dir=str(clients),
        teleop_enabled=True,
    )
    assert curve.allowed_client_keys(config) == {curve.load_public_key(keys / "viewer.key")}
    srv = server_factory(config)
    client = _client("tcp://127.0.0.1:1", srv.endpoint, ctx, keys, "viewer")
    client.ping()
    assert wait_for(lambda: client.pong is not None, step=lambda: client.poll(0.01))
    client.close()


@pytest.mark.parametrize(
    "endpoint", ["tcp://0.0.0.0:7701", "tcp://*:7701", "tcp://eth0:7701", "tcp://192.168.1.5:7701"]
)
def test_teleop_on_network_without_curve_refused(ctx, endpoint) -> None:
    config = make_config(router_endpoint=endpoint, teleop_enabled=True)
    with pytest.raises(curve.TransportSecurityError, match="requires CURVE") as info:
        CommandServer(ctx, config)
    assert isinstance(info.value, ConfigError)
    # view-only on the network is allowed (with a warning)
    assert curve.check_security(make_config(router_endpoint=endpoint)) is None


def test_loopback_rule() -> None:
    for ep in ("tcp://127.0.0.1:1", "tcp://127.3.0.1:1", "tcp://[::1]:1", "tcp://localhost:1",
               "ipc:///tmp/x", "inproc://x"):  # fmt: skip
        assert curve.is_loopback(ep), ep
    for ep in ("tcp://0.0.0.0:1", "tcp://*:1", "tcp://10.0.0.2:1", "tcp://car.local:1"):
        assert not curve.is_loopback(ep), ep


def test_bad_key_configuration_is_clear(keys) -> None:
    with pytest.raises(curve.TransportSecurityError, match=r"curve_allowed_client_keys\[0\]"):
        curve.check_security(_curve_config(keys, curve_allowed_clients_dir="").__class__(
            curve_server_secret_key_file=str(keys / "server.key_secret"),
            curve_allowed_client_keys=("too-short",),
        ))  # fmt: skip
    with pytest.raises(curve.TransportSecurityError, match="no secret-key"):
        curve.check_security(make_config(curve_server_secret_key_file=str(keys / "server.key")))
    with pytest.raises(curve.TransportSecurityError, match="no client is allowed"):
        curve.check_security(
            make_config(curve_server_secret_key_file=str(keys / "server.key_secret"))
        )
    with pytest.raises(curve.TransportSecurityError, match="curve_server_secret_key_file is"):
        curve.check_security(make_config(curve_allowed_client_keys=["x" * 40]))
    with pytest.raises(curve.TransportSecurityError, match="exists"):
        curve.generate_keys(keys, ["viewer"])


def test_authenticator_is_shared_and_released(ctx, keys) -> None:
    config = _curve_config(keys)
    pub = StreamPublisher(ctx, config)
    srv = CommandServer(ctx, config)  # its sockets live in an asyncio shadow: close it
    try:
        assert ctx.underlying in curve.AUTHENTICATORS._auth
        pub.close()
        assert ctx.underlying in curve.AUTHENTICATORS._auth
    finally:
        srv.close()
    assert ctx.underlying not in curve.AUTHENTICATORS._auth
    with StreamPublisher(ctx, config):  # the ZAP endpoint can be bound again
        assert ctx.underlying in curve.AUTHENTICATORS._auth


def test_an_authenticator_that_could_not_start_is_collected_without_blocking(ctx) -> None:
    """The ZAP endpoint taken (a socket closed just before is unbound asynchronously): the
    start fails; the failed authenticator must then be collectable. pyzmq < 25 bound its
    control pipe first, and its ``__del__`` blocked for ever sending into that pipe."""
    import gc
    import threading

    import zmq

    holder = ctx.socket(zmq.REP)
    holder.bind("inproc://zeromq.zap.01")
    try:
        with pytest.raises(curve.TransportSecurityError, match="authenticator"):
            curve.AUTHENTICATORS._start(ctx)
    finally:
        holder.close(0)
    collector = threading.Thread(target=gc.collect, daemon=True)
    collector.start()
    collector.join(10.0)
    assert not collector.is_alive(), "collecting the failed authenticator blocked"


def test_a_failed_bind_closes_the_socket_and_releases_the_authenticator(ctx, keys) -> None:
    config = _curve_config(keys)
    with StreamPublisher(ctx, config) as pub:
        for cls, key in ((StreamPublisher, "pub_endpoint"), (CommandServer, "router_endpoint")):
            taken = dataclasses.replace(config, **{key: pub.endpoint})
            with pytest.raises(TransportError, match=f"transport.{key} .*cannot bind"):
                cls(ctx, taken)
        assert ctx.underlying in curve.AUTHENTICATORS._auth
    assert ctx.underlying not in curve.AUTHENTICATORS._auth


def test_keys_from_systemd_credentials(tmp_path, monkeypatch) -> None:
    """Under DynamicUser=yes the unit's LoadCredential= copies make the keys readable."""
    from carslam.config import build
    from carslam.transport.config import TransportConfig
    from carslam.transport.curve import generate_keys, server_security

    keys = tmp_path / "keys"
    generate_keys(keys, ["server", "good"])
    creds = tmp_path / "creds"
    creds.mkdir()
    (creds / "server.key_secret").write_bytes((keys / "server.key_secret").read_bytes())
    (creds / "clients_good.key").write_bytes((keys / "good.key").read_bytes())
    (keys / "server.key_secret").unlink()  # unreadable for the unit's user: as if absent
    cfg = build(
        TransportConfig,
        {
            "curve_server_secret_key_file": str(keys / "server.key_secret"),
            "curve_allowed_clients_dir": str(tmp_path / "etc" / "clients"),
        },
        "transport",
    )
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    sec = server_security(cfg)
    assert sec is not None and len(sec.allowed) == 1


def test_explore_requests_need_an_allowed_curve_key(ctx, server_factory, keys, capsys) -> None:
    """``carslam explore`` with CURVE keys: the allowed key's request reaches the explorer with
    its public key as the client; an unlisted key, or none, gets no answer at all."""
    from carslam.cli import main

    calls: list[tuple[str, str]] = []

    def hook(action: str, client: str):
        calls.append((action, client))
        return True, "", "exploring" if action == "start" else "idle", {}

    config = _curve_config(keys)
    with StreamPublisher(ctx, config):
        srv = server_factory(config)
        srv.server.handler.explore = hook
        curve_args = ["--server-key", str(keys / "server.key"), "--client-key"]
        base = ["explore", "--router", srv.endpoint, "--timeout", "1"]
        assert main([*base, *curve_args, str(keys / "viewer.key_secret"), "start"]) == 0
        assert "explore start: accepted; the explorer is exploring" in capsys.readouterr().out
        viewer_key = curve.load_public_key(keys / "viewer.key").decode()
        assert calls == [("start", viewer_key)]
        assert main([*base, *curve_args, str(keys / "intruder.key_secret"), "stop"]) == 2
        assert main([*base, "stop"]) == 2  # no CURVE at all
        assert "no answer from" in capsys.readouterr().err
        assert calls == [("start", viewer_key)]
        sec = curve.client_security(keys / "server.key", keys / "intruder.key_secret")
        with pytest.raises(TransportError, match="no answer"):
            explore_request(srv.endpoint, "status", security=sec, timeout_s=0.5, ctx=ctx)
