"""The daemon's receive side: opening the configured bus, and the python-can notifier.

- **No reader thread on SocketCAN**: ``can.Notifier(bus, ..., loop=loop)`` uses
  ``loop.add_reader(bus.fileno())``; buses without a file descriptor (``virtual``) get
  python-can's thread, which hands each message to the loop.
- A receive error that kills the notifier is counted (``receive_errors``) and
  :class:`NotifierSupervisor` re-creates the notifier (``notifier_restarts``).

Every frame then goes to :class:`carslam.odometry.gateway.Gateway`, the one receive path.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import can

from carslam.errors import DaemonError
from firmware_protocol.bus import CanBusError
from firmware_protocol.bus import open_bus as protocol_open_bus

if TYPE_CHECKING:
    from carslam.sensor.config import CanConfig

log = logging.getLogger(__name__)


def open_bus(
    can_cfg: CanConfig, *, channel: str | None = None, interface: str | None = None
) -> can.BusABC:
    """Open the configured bus with :func:`firmware_protocol.bus.open_bus`, set SO_RCVBUF.

    ``ignore_config=True``, the hints for a missing SocketCAN or channel, and the warning that
    names ``net.core.rmem_max`` when the kernel capped ``can.receive_buffer_bytes`` come from
    there; its :class:`~firmware_protocol.bus.CanBusError` becomes a :class:`DaemonError`
    naming the config keys.  ``bitrate`` is passed only to adapters (SocketCAN's is set by
    ``ip link``); the receive buffer only to interfaces that have a socket (not ``virtual``).
    """
    iface = interface or can_cfg.interface
    chan = channel or can_cfg.channel
    nbytes = int(can_cfg.receive_buffer_bytes)
    try:
        return protocol_open_bus(
            iface,
            chan,
            bitrate=None if iface in ("socketcan", "virtual") else int(can_cfg.bitrate),
            receive_buffer_bytes=nbytes if nbytes > 0 and iface != "virtual" else None,
        )
    except CanBusError as exc:
        raise DaemonError(
            f"can.interface = {iface!r}, can.channel = {chan!r}: cannot open the bus: {exc}"
        ) from exc


class CallbackListener(can.Listener):
    """python-can listener handing every message (and a receive error) to two callables."""

    def __init__(
        self,
        on_message: Callable[[can.Message], None],
        on_error: Callable[[Exception], None],
    ) -> None:
        self._on_message = on_message
        self._on_error = on_error

    def on_message_received(self, msg: can.Message) -> None:
        self._on_message(msg)

    def on_error(self, exc: Exception) -> None:
        self._on_error(exc)


class NotifierSupervisor:
    """Owns the ``can.Notifier`` on the running loop; :meth:`restart` re-creates it when a
    receive error killed it (:meth:`dead`)."""

    def __init__(self, bus: can.BusABC, listeners: Sequence[can.Listener]) -> None:
        self.bus = bus
        self.listeners = list(listeners)
        self._notifier: can.Notifier | None = None

    def start(self) -> None:
        self._notifier = self._make()

    def _make(self) -> can.Notifier:
        return can.Notifier(
            self.bus, list(self.listeners), timeout=0.1, loop=asyncio.get_running_loop()
        )

    def dead(self) -> bool:
        """The notifier stopped on a receive error."""
        n = self._notifier
        return n is not None and getattr(n, "exception", None) is not None

    def restart(self) -> None:
        old = self._notifier
        if old is None:
            return
        with contextlib.suppress(Exception):
            old.stop(timeout=0.1)
        self._notifier = None
        try:
            self._notifier = self._make()
        except Exception as exc:
            log.error("cannot restart the CAN notifier: %s", exc)

    def stop(self, timeout_s: float = 0.5) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout_s)

    def stop_quietly(self, timeout_s: float = 0.5) -> None:
        """Stop, ignoring errors (the first step of the shutdown: no more input)."""
        if self._notifier is not None:
            with contextlib.suppress(Exception):
                self._notifier.stop(timeout_s)
