"""firmware_protocol.bus.open_bus: virtual buses, clear errors, SO_RCVBUF.

The SocketCAN tests at the end run where ``CARSLAM_TEST_INTERFACE=socketcan`` -- the UML
guest of tests/hil/test_hil_vcan.py runs every tests/stm32/test_bus_*.py module there, on a
real vcan0.  Elsewhere SO_RCVBUF is exercised on an ordinary datagram socket, which the kernel
sizes by the same rules (socket(7)).
"""

from __future__ import annotations

import errno
import logging
import socket
from collections.abc import Iterator

import can
import pytest
from stm32_helpers import CHANNEL, INTERFACE, unique_channel

from carslam.cli import main as cli_main
from firmware_protocol import bus as busmod
from firmware_protocol.bus import CanBusError, open_bus, receive_buffer_size, set_receive_buffer
from firmware_protocol.errors import ProtocolError


def _can_socket_error() -> OSError | None:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return exc if isinstance(exc, OSError) else OSError(errno.EAFNOSUPPORT, str(exc))
    return None


def test_virtual_buses_see_each_other_and_ignore_config(monkeypatch) -> None:
    # a python-can config in the environment must not change what open_bus opens
    monkeypatch.setenv("CAN_INTERFACE", "nosuchinterface")
    monkeypatch.setenv("CAN_CHANNEL", "elsewhere")
    channel = f"t-open-{unique_channel()}"
    a, b = open_bus("virtual", channel), open_bus("virtual", channel)
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
        assert b.channel_info.endswith(repr(channel)) or channel in b.channel_info
    finally:
        a.shutdown()
        b.shutdown()


def test_unknown_interface_is_a_clear_error() -> None:
    with pytest.raises(CanBusError, match="no usable interface 'nosuch'") as info:
        open_bus("nosuch", "can0")
    assert isinstance(info.value, ProtocolError)
    assert "nosuch channel 'can0'" in str(info.value)


@pytest.mark.parametrize(
    ("err", "hint"),
    [
        (errno.EAFNOSUPPORT, "this kernel has no SocketCAN; use --interface virtual or a vcan"),
        (errno.ENODEV, "ip link add dev vcan7 type vcan && sudo ip link set up vcan7"),
    ],
)
def test_os_errors_get_a_hint(monkeypatch, err: int, hint: str) -> None:
    def refuse(**_kwargs: object) -> can.BusABC:
        raise OSError(err, "refused")

    monkeypatch.setattr(busmod.can, "Bus", refuse)
    with pytest.raises(CanBusError, match="socketcan channel 'vcan7'") as info:
        open_bus("socketcan", "vcan7")
    assert hint in str(info.value)
    assert isinstance(info.value.__cause__, OSError) and info.value.__cause__.errno == err


@pytest.mark.without_socketcan
def test_socketcan_on_this_machine_opens_or_explains() -> None:
    exc = _can_socket_error()
    if exc is None:
        pytest.skip("this kernel has SocketCAN: the HIL tests cover it")
    with pytest.raises(CanBusError) as info:
        open_bus("socketcan", "vcan0")
    if exc.errno == errno.EAFNOSUPPORT:
        assert "this kernel has no SocketCAN" in str(info.value)


def test_a_bus_that_cannot_open_is_a_clear_command_line_error(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # no SocketCAN in this kernel, or no such interface: either way firmware_protocol's
    # CanBusError, printed by the command line like every carslam error
    assert cli_main(["fake-stm32", "--interface", "socketcan", "--channel", "nosuchcan7"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("carslam: error: cannot open socketcan channel 'nosuchcan7'")


def test_receive_buffer_must_be_positive() -> None:
    with pytest.raises(CanBusError, match="receive_buffer_bytes must be positive, got 0"):
        open_bus("virtual", unique_channel(), receive_buffer_bytes=0)


def test_receive_buffer_on_a_virtual_bus_is_ignored_with_a_warning(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="firmware_protocol.bus"):
        bus = open_bus("virtual", unique_channel(), receive_buffer_bytes=65536)
    try:
        assert receive_buffer_size(bus) is None
        assert "receive_buffer_bytes = 65536 ignored" in caplog.text
    finally:
        bus.shutdown()


@pytest.fixture
def socket_bus() -> Iterator[can.BusABC]:
    """A virtual bus carrying an ordinary UDP socket as its ``socket``."""
    bus = can.Bus(interface="virtual", channel=unique_channel(), ignore_config=True)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus.socket = udp  # type: ignore[attr-defined]
    try:
        yield bus
    finally:
        udp.close()
        bus.shutdown()


def _rmem_max() -> int:
    value = busmod._read_rmem_max()
    if value is None:
        pytest.skip("no /proc/sys/net/core/rmem_max")
    return value


def test_receive_buffer_reports_the_doubled_size(socket_bus: can.BusABC, caplog) -> None:
    want = min(_rmem_max(), 1 << 20) // 2
    with caplog.at_level(logging.INFO, logger="firmware_protocol.bus"):
        granted = set_receive_buffer(socket_bus, want)
    assert granted == 2 * want == receive_buffer_size(socket_bus)
    assert "Linux doubles it" in caplog.text and "capped" not in caplog.text


def test_receive_buffer_capped_by_rmem_max_warns(socket_bus: can.BusABC, caplog) -> None:
    rmem_max = _rmem_max()
    with caplog.at_level(logging.WARNING, logger="firmware_protocol.bus"):
        granted = set_receive_buffer(socket_bus, 4 * rmem_max)
    assert granted is not None and granted < 8 * rmem_max
    assert f"net.core.rmem_max = {rmem_max}" in caplog.text
    assert f"receive_buffer_bytes = {4 * rmem_max} capped" in caplog.text


@pytest.mark.without_socketcan
def test_fake_stm32_without_socketcan_says_what_to_do(capsys) -> None:
    exc = _can_socket_error()
    if exc is None or exc.errno != errno.EAFNOSUPPORT:
        pytest.skip("this kernel has SocketCAN")
    from carslam.cli import main

    rc = main(["fake-stm32", "--interface", "socketcan", "--channel", "vcan0", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "cannot open socketcan channel 'vcan0'" in err
    assert "use --interface virtual or a vcan under User-Mode Linux" in err


socketcan_only = pytest.mark.skipif(
    INTERFACE != "socketcan", reason="needs CARSLAM_TEST_INTERFACE=socketcan (the HIL guest)"
)


@socketcan_only
def test_socketcan_buses_see_each_other() -> None:
    a, b = open_bus("socketcan", CHANNEL), open_bus("socketcan", CHANNEL)
    try:
        a.send(can.Message(arbitration_id=0x124, data=b"\x05", is_extended_id=False))
        got = b.recv(timeout=2.0)
        assert got is not None and got.arbitration_id == 0x124 and got.channel == CHANNEL
    finally:
        a.shutdown()
        b.shutdown()


@socketcan_only
def test_socketcan_receive_buffer_is_set_and_reported(caplog) -> None:
    want = min(_rmem_max(), 1 << 20) // 2
    with caplog.at_level(logging.INFO, logger="firmware_protocol.bus"):
        bus = open_bus("socketcan", CHANNEL, receive_buffer_bytes=want)
    try:
        assert receive_buffer_size(bus) == 2 * want
        assert f"receive_buffer_bytes = {want}: the kernel reports SO_RCVBUF {2 * want}" in (
            caplog.text
        )
    finally:
        bus.shutdown()


@socketcan_only
def test_socketcan_receive_buffer_capped_by_rmem_max(caplog) -> None:
    rmem_max = _rmem_max()
    with caplog.at_level(logging.WARNING, logger="firmware_protocol.bus"):
        bus = open_bus("socketcan", CHANNEL, receive_buffer_bytes=4 * rmem_max)
    try:
        granted = receive_buffer_size(bus)
        assert granted is not None and granted < 8 * rmem_max
        assert f"net.core.rmem_max = {rmem_max}" in caplog.text
    finally:
        bus.shutdown()


@socketcan_only
def test_socketcan_missing_channel_says_how_to_create_it() -> None:
    with pytest.raises(CanBusError) as info:
        open_bus("socketcan", "nosuchcan7")
    assert "ip link add dev nosuchcan7 type vcan && sudo ip link set up nosuchcan7" in str(
        info.value
    )
