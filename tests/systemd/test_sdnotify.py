"""carslam.sdnotify against real AF_UNIX datagram sockets (path and abstract namespace)."""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from carslam import sdnotify
from carslam.sdnotify import Notifier


@pytest.fixture
def path_socket() -> Iterator[tuple[str, socket.socket]]:
    # sun_path is 108 bytes: pytest's tmp_path can be longer, so use a short directory
    with tempfile.TemporaryDirectory(prefix="sdn.", dir="/tmp") as d:
        path = str(Path(d) / "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(2.0)
        yield path, sock
        sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[str, socket.socket]]:
    name = f"carslam-test-{os.getpid()}-{id(object())}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    yield "@" + name, sock
    sock.close()


def test_ready_status_watchdog_stopping_on_a_path_socket(path_socket):
    path, sock = path_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled()
    assert n.ready(status="waiting for the STM32")
    assert sock.recv(4096) == b"READY=1\nSTATUS=waiting for the STM32"
    assert n.status("mapping\n30 particles")
    assert sock.recv(4096) == b"STATUS=mapping 30 particles"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    assert n.sent == 4 and n.send_errors == 0


def test_abstract_namespace_address(abstract_socket):
    address, sock = abstract_socket
    n = Notifier({"NOTIFY_SOCKET": address})
    assert n.notify(status="x", errno=5, ready=True)
    assert sock.recv(4096) == b"STATUS=x\nERRNO=5\nREADY=1"


def test_module_functions_read_the_environment_at_call_time(monkeypatch, abstract_socket):
    address, sock = abstract_socket
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sdnotify.ready() is False  # no-op outside systemd
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    assert sdnotify.ready() is True
    assert sock.recv(4096) == b"READY=1"
    assert sdnotify.watchdog() and sock.recv(4096) == b"WATCHDOG=1"


def test_no_notify_socket_is_a_silent_no_op():
    n = Notifier({})
    assert not n.enabled()
    assert n.ready() is False and n.watchdog() is False
    assert n.sent == 0 and n.send_errors == 0


def test_a_vanished_socket_is_counted_not_raised(caplog):
    n = Notifier({"NOTIFY_SOCKET": "/nonexistent-dir/notify"})
    assert n.ready() is False
    assert n.watchdog() is False
    assert n.send_errors == 2
    warned = [r for r in caplog.records if "/nonexistent-dir/notify failed" in r.message]
    assert len(warned) == 1  # logged once, then only counted


def test_unsupported_address_is_counted():
    n = Notifier({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert n.ready() is False
    assert n.send_errors == 1


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"status": "a\nb"}, "newline"),
        ({"bad-key": 1}, "names are"),
        ({"status": [1]}, "not a str"),
        ({}, "no fields"),
    ],
)
def test_malformed_fields_raise_a_clear_error(fields, match):
    with pytest.raises(ValueError, match=match):
        Notifier({"NOTIFY_SOCKET": "@x"}).notify(**fields)


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "10000000"}, 10.0),
        ({"WATCHDOG_USEC": "2500000", "WATCHDOG_PID": str(os.getpid())}, 2.5),
        ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "ten"}, None),
        ({"WATCHDOG_USEC": "-5"}, None),
    ],
)
def test_watchdog_interval(env, expected):
    assert Notifier(env).watchdog_interval_s() == expected
