"""The SocketCAN receive buffer decides whether a burst is lost: runs inside the UML guest.

A CAN_RAW socket queues received frames in its socket receive buffer until the reader takes
them; when the buffer (``SO_RCVBUF``, default ``net.core.rmem_default`` = 212992 bytes, about
278 frames because each queued skb is charged its ~760-byte truesize) is full, the kernel drops
the frame and counts it in the socket's overflow counter (``SO_RXQ_OVFL`` reports it as
ancillary data on every ``recvmsg``).  A reader that stalls -- a numba compile, a GC pause, a
slow SLAM update on the i.MX6 -- while the STM32 keeps sending therefore loses frames unless the
buffer covers the stall.  That is what the daemon's configurable ``SO_RCVBUF`` is for, and why
the car needs ``net.core.rmem_max`` raised (the kernel caps ``SO_RCVBUF`` requests at it; see
docs/deployment.md).

Each test sends an unpaced burst while the receiver does not read (the worst case of a stalled
reader), then drains the socket and checks the frames received plus the kernel's drop count
against what was sent.  Reference: Documentation/networking/can.rst; socket(7) SO_RCVBUF,
SO_RXQ_OVFL.
"""

from __future__ import annotations

import errno
import os
import socket
import struct
import time

import pytest

CHANNEL = os.environ.get("CARSLAM_TEST_CHANNEL", "vcan0")
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: id, dlc, pad, data[8]
MARKER_ID = 0x7F0  # sent after the burst to read the final drop count
pytestmark = pytest.mark.hil

if not os.path.exists(f"/sys/class/net/{CHANNEL}") and os.environ.get("CARSLAM_UML_GUEST") != "1":
    pytest.skip(
        f"no {CHANNEL} here: run in a guest, python tools/uml/umlcan.py -- pytest {__file__}",
        allow_module_level=True,
    )


def _rmem(name: str) -> int:
    with open(f"/proc/sys/net/core/{name}", encoding="ascii") as fh:
        return int(fh.read())


def _receiver(rcvbuf_bytes: int | None) -> socket.socket:
    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    if rcvbuf_bytes is not None:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
    rx.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    rx.bind((CHANNEL,))
    return rx


def _send_burst(n_frames: int, ident: int = 0x201) -> None:
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    tx.bind((CHANNEL,))
    try:
        for seq in range(n_frames):
            frame = CAN_FRAME.pack(ident, 8, seq.to_bytes(8, "little"))
            while True:
                try:
                    tx.send(frame)
                    break
                except OSError as exc:  # a full tx queue is back-pressure, not loss
                    if exc.errno != errno.ENOBUFS:
                        raise
                    time.sleep(0.0005)
    finally:
        tx.close()


def _overflow_count(ancdata: list[tuple[int, int, bytes]]) -> int:
    for level, kind, value in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL:
            return int(struct.unpack("=I", value[:4])[0])
    return 0


def _drain(rx: socket.socket) -> tuple[list[int], int]:
    """(sequence numbers received, the kernel's drop count) after the burst.

    The kernel stamps each queued frame with the socket's drop counter *at enqueue time*, so the
    frames queued before the overflow carry 0.  After draining, one marker frame is sent; it is
    queued after every drop and carries the total.
    """
    rx.setblocking(False)
    seqs: list[int] = []
    cmsg_space = socket.CMSG_SPACE(4)
    while True:
        try:
            data, _anc, _flags, _addr = rx.recvmsg(CAN_FRAME.size, cmsg_space)
        except BlockingIOError:
            break
        seqs.append(int.from_bytes(CAN_FRAME.unpack(data)[2], "little"))
    _send_burst(1, ident=MARKER_ID)
    rx.settimeout(2.0)
    data, ancdata, _flags, _addr = rx.recvmsg(CAN_FRAME.size, cmsg_space)
    assert CAN_FRAME.unpack(data)[0] == MARKER_ID
    # the kernel attaches the count only when it is non-zero
    return seqs, _overflow_count(ancdata)


def _burst(n_frames: int, rcvbuf_bytes: int | None) -> tuple[list[int], int, int]:
    rx = _receiver(rcvbuf_bytes)
    try:
        effective = rx.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        _send_burst(n_frames)
        seqs, dropped = _drain(rx)
    finally:
        rx.close()
    return seqs, dropped, effective


def test_small_receive_buffer_loses_an_unpaced_burst():
    n = 2000
    seqs, dropped, effective = _burst(n, 8192)
    assert effective <= 2 * 8192  # the kernel doubles the request for bookkeeping
    assert len(seqs) < n // 4, f"a {effective}-byte buffer kept {len(seqs)} of {n} frames"
    assert dropped > 0
    assert len(seqs) + dropped == n  # every frame is either received or counted as dropped
    assert seqs == list(range(len(seqs)))  # what survives is the head of the burst, in order


def test_default_receive_buffer_loses_a_long_burst():
    n = 10_000
    seqs, dropped, effective = _burst(n, None)
    assert effective == _rmem("rmem_default")
    assert 0 < len(seqs) < n
    assert len(seqs) + dropped == n


def test_large_receive_buffer_keeps_the_whole_burst():
    n = 10_000
    request = 8 * 1024 * 1024
    if _rmem("rmem_max") < request:
        pytest.fail(
            f"net.core.rmem_max = {_rmem('rmem_max')} < {request}: boot the guest with "
            "a larger --rmem-max"
        )
    seqs, dropped, effective = _burst(n, request)
    assert effective == 2 * request
    assert dropped == 0
    assert seqs == list(range(n))


def test_rcvbuf_requests_are_capped_at_rmem_max():
    # why the car needs net.core.rmem_max raised: an unprivileged SO_RCVBUF cannot exceed it
    rmem_max = _rmem("rmem_max")
    rx = _receiver(4 * rmem_max)
    try:
        assert rx.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == 2 * rmem_max
    finally:
        rx.close()
