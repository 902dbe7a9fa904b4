"""The daemon's receive side: opening the configured bus, and the python-can notifier.

- **No reader thread on SocketCAN**: ``can.Notifier(bus, ..., loop=loop)`` uses
  ``loop.add_reader(bus.fileno())``; buses without a file descriptor (``virtual``) get
  python-can's thread, which hands each message to the loop.
- **A wake-up takes what is queued** (:class:`DrainingNotifier`): python-can's notifier reads
  one frame per readiness callback, so every frame cost a turn of the event loop (an
  ``epoll_wait`` more); a loop that fell behind then caught up slowly and saw the STM32 late (a
  reset's BOOT status 1.4 s late in the one-CPU test guest).  Here a callback reads up to
  :data:`MAX_FRAMES_PER_WAKEUP` frames, then yields to the loop's other work (teleop ticks,
  commands) -- a bus flood cannot hold the loop longer than that.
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


#: frames one readiness callback reads before it gives the loop back (at ~50 us a frame on
#: the car, ~2 ms: well under one 20 ms DRIVE_CMD period)
MAX_FRAMES_PER_WAKEUP = 40


class DrainingNotifier(can.Notifier):
    """``can.Notifier`` whose loop callback reads every queued frame, up to
    :data:`MAX_FRAMES_PER_WAKEUP`, instead of one (threads: unchanged)."""

    def _on_message_available(self, bus: can.BusABC) -> None:
        for _ in range(MAX_FRAMES_PER_WAKEUP):
            msg = bus.recv(0)
            if msg is None:
                return
            self._on_message_received(msg)


def has_socket(bus: can.BusABC) -> bool:
    """The bus reads from a file descriptor (SocketCAN): its frames carry the kernel's receive
    time, so ``now - msg.timestamp`` is how long a frame waited to be read."""
    try:
        return bus.fileno() >= 0
    except NotImplementedError:
        return False


def discard_queued(bus: can.BusABC, limit: int = 100_000) -> int:
    """Read and drop what queued in the bus's socket (a bus with a file descriptor only);
    the number dropped.  The daemon opens the bus before its transport and recorder, so the
    frames of that time wait in the socket: by READY=1 they are stale, and reading them all
    at once held the loop up (0.1-0.4 s in the one-CPU test guest, DRIVE_CMD meanwhile late)."""
    if not has_socket(bus):
        return 0
    n = 0
    while n < limit and bus.recv(0) is not None:
        n += 1
    return n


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
        return DrainingNotifier(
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
