"""Open a python-can bus the one way carslam does: :func:`open_bus`.

* ``ignore_config=True`` always: python-can would otherwise merge ``~/.canrc``,
  ``can.ini`` and ``CAN_*`` environment variables into the arguments, so the same command
  line would open different buses on different machines.
* The errors users actually hit become one :class:`CanBusError` whose message says what to
  do: an interface python-can does not know, a kernel without SocketCAN (``socket(PF_CAN)``
  fails with EAFNOSUPPORT, errno 97 -- e.g. WSL, containers, some CI runners), and a channel
  that does not exist (``bind`` fails with ENODEV, errno 19).
* ``receive_buffer_bytes`` sets ``SO_RCVBUF`` on a SocketCAN socket.  A CAN_RAW socket queues
  received frames in its receive buffer until the reader takes them; a full buffer drops
  frames (socket(7), Documentation/networking/can.rst), so a reader that stalls for a GC pause
  or a numba compile needs a buffer that covers the stall.  Linux doubles the requested value
  (bookkeeping overhead) and caps the request at ``net.core.rmem_max`` first;
  :func:`set_receive_buffer` returns the size the kernel reports and warns when the request
  was capped.

Reference: python-can ``can.Bus`` / ``can.interfaces.socketcan``; socket(7) ``SO_RCVBUF``.
"""

from __future__ import annotations

import errno
import logging
import socket
from pathlib import Path
from typing import Any

import can

from firmware_protocol.errors import ProtocolError

log = logging.getLogger(__name__)

#: where Linux publishes the cap on SO_RCVBUF requests
RMEM_MAX_PATH = Path("/proc/sys/net/core/rmem_max")


class CanBusError(ProtocolError):
    """A CAN bus cannot be opened or configured; the message names interface and channel."""


def open_bus(
    interface: str,
    channel: str,
    *,
    bitrate: int | None = None,
    receive_buffer_bytes: int | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """A python-can bus on ``interface``/``channel`` (``ignore_config=True``).

    ``bitrate`` is passed only when given (SocketCAN and virtual buses ignore it; a real
    adapter needs it).  ``receive_buffer_bytes`` sets ``SO_RCVBUF`` on a SocketCAN bus (see
    :func:`set_receive_buffer`); on an interface without a socket it is ignored with a
    warning.  Other keyword arguments go to :func:`can.Bus` unchanged.  Raises
    :class:`CanBusError` with a hint when the bus cannot be opened.
    """
    if receive_buffer_bytes is not None and receive_buffer_bytes <= 0:
        raise CanBusError(f"receive_buffer_bytes must be positive, got {receive_buffer_bytes}")
    where = f"{interface} channel {channel!r}"
    if bitrate is not None:
        kwargs["bitrate"] = bitrate
    try:
        bus = can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs)
    except NotImplementedError as exc:  # also can.CanInterfaceNotImplementedError
        known = ", ".join(sorted(getattr(can, "VALID_INTERFACES", ())))
        raise CanBusError(
            f"cannot open {where}: python-can has no usable interface {interface!r} ({exc}; "
            f"python-can knows: {known})"
        ) from exc
    except OSError as exc:
        raise CanBusError(f"cannot open {where}: {exc}{_os_hint(exc, channel)}") from exc
    except (can.CanError, ValueError, ImportError) as exc:
        raise CanBusError(f"cannot open {where}: {exc}") from exc
    if receive_buffer_bytes is not None:
        try:
            set_receive_buffer(bus, receive_buffer_bytes)
        except CanBusError:
            bus.shutdown()
            raise
    return bus


def _os_hint(exc: OSError, channel: str) -> str:
    if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
        return (
            " -- this kernel has no SocketCAN; use --interface virtual or a vcan under "
            "User-Mode Linux (docs/hil.md)"
        )
    if exc.errno == errno.ENODEV:
        return (
            f" -- there is no CAN device {channel!r}; for a virtual one: "
            f"`sudo ip link add dev {channel} type vcan && sudo ip link set up {channel}`"
        )
    return ""


def set_receive_buffer(bus: can.BusABC, nbytes: int) -> int | None:
    """Set ``SO_RCVBUF`` on a SocketCAN bus; return the size the kernel reports (None: n/a).

    Linux stores twice the (capped) request and reports that, so a granted size below
    ``2 * nbytes`` means ``net.core.rmem_max`` capped it: that is logged as a warning naming
    the sysctl.  An interface without a socket (virtual, adapters) is left alone with a
    warning; a failing ``setsockopt`` raises :class:`CanBusError`.
    """
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        log.warning(
            "receive_buffer_bytes = %d ignored: %s has no socket receive buffer",
            nbytes,
            type(bus).__name__,
        )
        return None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
        granted = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError as exc:
        raise CanBusError(f"SO_RCVBUF = {nbytes} on {bus.channel_info}: {exc}") from exc
    if granted < 2 * nbytes:
        rmem_max = _read_rmem_max()
        log.warning(
            "receive_buffer_bytes = %d capped: the kernel grants %d (net.core.rmem_max = %s; "
            "raise it, e.g. `sysctl -w net.core.rmem_max=%d`)",
            nbytes,
            granted,
            "?" if rmem_max is None else rmem_max,
            nbytes,
        )
    else:
        log.info(
            "receive_buffer_bytes = %d: the kernel reports SO_RCVBUF %d (Linux doubles it)",
            nbytes,
            granted,
        )
    return granted


def receive_buffer_size(bus: can.BusABC) -> int | None:
    """The ``SO_RCVBUF`` the kernel reports for a SocketCAN bus (None: no socket)."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def _read_rmem_max() -> int | None:
    try:
        return int(RMEM_MAX_PATH.read_text(encoding="ascii"))
    except (OSError, ValueError):
        return None
