"""The daemon opens its bus through firmware_protocol.bus (one bus opener in carslam)."""

from __future__ import annotations

import logging
import socket
import sys
from pathlib import Path
from typing import Any

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import make_config, unique_channel

import firmware_protocol.bus as fbus
from carslam.daemon import DaemonError, open_bus


class _SocketBus:
    """Stands in for a SocketCAN bus: a real socket whose SO_RCVBUF the kernel sets."""

    def __init__(self, **kwargs: Any) -> None:
        self.kwargs = kwargs
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.channel_info = f"fake {kwargs.get('channel')}"
        self.closed = False

    def shutdown(self) -> None:
        self.closed = True
        self.socket.close()


def test_unknown_interface_is_a_daemon_error_with_the_protocol_hint() -> None:
    cfg = make_config()
    with pytest.raises(DaemonError) as info:
        open_bus(cfg.can, interface="nosuch", channel="can7")
    msg = str(info.value)
    assert "can.interface = 'nosuch', can.channel = 'can7'" in msg
    assert "python-can knows:" in msg  # firmware_protocol.bus's message
    assert isinstance(info.value.__cause__, fbus.CanBusError)


def test_virtual_bus_opens_without_config_files_and_without_buffer_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    channel = unique_channel()
    cfg = make_config(can={"channel": channel})
    with caplog.at_level(logging.WARNING):
        a = open_bus(cfg.can)
        b = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        b.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        got = a.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x123
    finally:
        a.shutdown()
        b.shutdown()
    assert "receive_buffer_bytes" not in caplog.text


def test_socket_bus_gets_the_configured_receive_buffer(monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[_SocketBus] = []

    def fake_bus(**kwargs: Any) -> _SocketBus:
        made.append(_SocketBus(**kwargs))
        return made[-1]

    monkeypatch.setattr(fbus.can, "Bus", fake_bus)
    cfg = make_config(can={"interface": "socketcan", "receive_buffer_bytes": 16384})
    bus = open_bus(cfg.can)
    try:
        assert made[0].kwargs["ignore_config"] is True
        assert "bitrate" not in made[0].kwargs  # SocketCAN's bit rate is set by ip link
        got = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert got == 2 * 16384  # Linux reports twice the request (default is far larger)
    finally:
        bus.shutdown()
