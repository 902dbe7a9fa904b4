"""python-can on a real SocketCAN ``vcan0``: runs inside the UML guest (tests/hil/test_hil_vcan.py).

Not collected on the host (the name does not start with ``test_``); on any machine that has a
``vcan0`` up it can also be run directly: ``pytest tests/hil/guest_socketcan.py``.  It checks the
kernel path the daemon uses on the car's ``can0``: AF_CAN raw sockets through python-can's
``socketcan`` interface, kernel-side acceptance filters, and the asyncio ``Notifier`` that
watches the socket with ``loop.add_reader`` (no thread).
"""

from __future__ import annotations

import asyncio
import os
from typing import Any

import can
import pytest

CHANNEL = os.environ.get("CARSLAM_TEST_CHANNEL", "vcan0")
pytestmark = pytest.mark.hil

if not os.path.exists(f"/sys/class/net/{CHANNEL}") and os.environ.get("CARSLAM_UML_GUEST") != "1":
    pytest.skip(
        f"no {CHANNEL} here: run in a guest, python tools/uml/umlcan.py -- pytest {__file__}",
        allow_module_level=True,
    )


def _bus(**kwargs: Any) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True, **kwargs)


@pytest.fixture
def pair():
    a, b = _bus(), _bus()
    yield a, b
    a.shutdown()
    b.shutdown()


def test_standard_and_extended_frames_cross_the_kernel(pair):
    tx, rx = pair
    sent = [
        can.Message(arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE0F, data=b"\xff" * 3, is_extended_id=True),
        can.Message(arbitration_id=0x0A0, is_remote_frame=True, dlc=8, is_extended_id=False),
    ]
    for msg in sent:
        tx.send(msg)
    got = [rx.recv(timeout=2.0) for _ in sent]
    assert all(m is not None for m in got)
    for want, m in zip(sent, got):
        assert m.arbitration_id == want.arbitration_id
        assert m.is_extended_id == want.is_extended_id
        assert m.is_remote_frame == want.is_remote_frame
        assert m.dlc == want.dlc
        if not want.is_remote_frame:
            assert bytes(m.data) == bytes(want.data)
        assert m.channel == CHANNEL
        assert m.timestamp > 0  # kernel receive timestamp
    # timestamps come from the kernel and are ordered
    assert [m.timestamp for m in got] == sorted(m.timestamp for m in got)


def test_sender_does_not_receive_its_own_frames_by_default(pair):
    tx, rx = pair
    tx.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    assert rx.recv(timeout=2.0) is not None
    assert tx.recv(timeout=0.2) is None


def test_receive_own_messages_when_asked():
    bus = _bus(receive_own_messages=True)
    try:
        bus.send(can.Message(arbitration_id=0x321, data=b"\x02", is_extended_id=False))
        m = bus.recv(timeout=2.0)
        assert m is not None and m.arbitration_id == 0x321
    finally:
        bus.shutdown()


def test_kernel_filters_drop_other_identifiers():
    rx = _bus(can_filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    tx = _bus()
    try:
        for ident in (0x0A0, 0x100, 0x200, 0x100):
            tx.send(can.Message(arbitration_id=ident, data=b"\x00" * 8, is_extended_id=False))
        got = []
        while (m := rx.recv(timeout=0.5)) is not None:
            got.append(m.arbitration_id)
        assert got == [0x100, 0x100]
        # filtered in the kernel, not by python-can's software fallback
        assert getattr(rx, "_is_filtered", None) is True
    finally:
        rx.shutdown()
        tx.shutdown()


def test_asyncio_notifier_reads_the_socket_without_a_thread():
    async def scenario() -> list[int]:
        rx, tx = _bus(), _bus()
        reader = can.AsyncBufferedReader()
        notifier = can.Notifier(rx, [reader], loop=asyncio.get_running_loop())
        try:
            for i in range(50):
                tx.send(can.Message(arbitration_id=0x100 + i, data=[i], is_extended_id=False))
            return [
                (await asyncio.wait_for(reader.get_message(), 2.0)).arbitration_id
                for _ in range(50)
            ]
        finally:
            notifier.stop()
            rx.shutdown()
            tx.shutdown()

    assert asyncio.run(scenario()) == [0x100 + i for i in range(50)]


def test_the_channel_is_a_real_socketcan_link():
    # /sys/class/net/<ch>/type is ARPHRD_CAN (280) for can0 and vcan0 alike
    with open(f"/sys/class/net/{CHANNEL}/type", encoding="ascii") as fh:
        assert int(fh.read()) == 280
