"""Minimal systemd notification client: sd_notify(3) without libsystemd.

With ``Type=notify`` (systemd/carslam.service) systemd starts the daemon with ``NOTIFY_SOCKET``
set to the address of a datagram socket and waits for ``READY=1`` before it counts the service
as started; with ``WatchdogSec=`` it also sets ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``) and
restarts the service when no ``WATCHDOG=1`` arrives within that interval.  The protocol
(sd_notify(3), "Notes"): one ``AF_UNIX``/``SOCK_DGRAM`` datagram per call to the address in
``NOTIFY_SOCKET`` -- a file-system path, or an abstract-namespace name when it starts with
``@`` (the ``@`` stands for a leading NUL byte) -- holding newline-separated ``KEY=VALUE``
assignments, e.g. ``READY=1\\nSTATUS=mapping, 30 particles``.

Without ``NOTIFY_SOCKET`` (run from a shell, in tests) every call is a no-op that returns False,
so the daemon calls these unconditionally.  A send that fails (systemd gone, socket full) is
logged once and counted in :attr:`Notifier.send_errors`; it never raises into the daemon.

    from carslam import sdnotify
    sdnotify.ready(status="waiting for the STM32")
    interval_s = sdnotify.watchdog_interval_s()   # None: no watchdog; ping at half of it
    sdnotify.watchdog()
    sdnotify.stopping()

References: sd_notify(3), sd_watchdog_enabled(3), systemd.service(5) ``Type=notify``,
``NotifyAccess=``, ``WatchdogSec=``.
"""

from __future__ import annotations

import logging
import os
import re
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)

_KEY = re.compile(r"^[A-Z][A-Z0-9_]*$")


def _format(fields: Mapping[str, object]) -> bytes:
    """``{"ready": True, "status": "x"}`` -> ``b"READY=1\\nSTATUS=x"``; rejects bad keys/values."""
    lines = []
    for key, value in fields.items():
        name = key.upper()
        if not _KEY.match(name):
            raise ValueError(f"sd_notify field {key!r}: names are A-Z, 0-9 and _")
        if isinstance(value, bool):
            text = "1" if value else "0"
        elif isinstance(value, int | float | str):
            text = str(value)
        else:
            raise ValueError(f"sd_notify field {name}: {type(value).__name__} is not a str or int")
        if "\n" in text or "\0" in text:
            raise ValueError(f"sd_notify field {name}: value must not contain a newline or NUL")
        lines.append(f"{name}={text}")
    if not lines:
        raise ValueError("sd_notify: no fields given")
    return "\n".join(lines).encode("utf-8")


def _address(value: str) -> str | bytes | None:
    if value.startswith("@"):
        return b"\0" + value[1:].encode("utf-8")
    if value.startswith("/"):
        return value
    return None  # vsock: and others are not supported by this minimal client


class Notifier:
    """Sends notifications to the address in ``environ["NOTIFY_SOCKET"]`` (read per call)."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        self._environ = environ
        self.sent = 0
        self.send_errors = 0
        self._warned = False

    @property
    def environ(self) -> Mapping[str, str]:
        return os.environ if self._environ is None else self._environ

    def enabled(self) -> bool:
        """True when systemd asked for notifications."""
        return bool(self.environ.get("NOTIFY_SOCKET"))

    def notify(self, **fields: object) -> bool:
        """Send one datagram of ``KEY=VALUE`` lines; True when it was sent."""
        payload = _format(fields)
        target = self.environ.get("NOTIFY_SOCKET", "")
        if not target:
            return False
        address = _address(target)
        if address is None:
            self._fail(f"NOTIFY_SOCKET={target!r} is neither a path nor @abstract; ignored")
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
                sock.sendto(payload, address)
        except OSError as exc:
            self._fail(f"sd_notify to {target} failed: {exc}")
            return False
        self.sent += 1
        return True

    def _fail(self, message: str) -> None:
        self.send_errors += 1
        if not self._warned:
            log.warning("%s (further failures are only counted)", message)
            self._warned = True

    def ready(self, status: str | None = None) -> bool:
        """Startup finished: systemd now counts the service as started."""
        if status is None:
            return self.notify(ready=1)
        return self.notify(ready=1, status=_one_line(status))

    def status(self, text: str) -> bool:
        """Free-form status shown by ``systemctl status`` (newlines become spaces)."""
        return self.notify(status=_one_line(text))

    def watchdog(self) -> bool:
        """Keep-alive ping; send it at least every :meth:`watchdog_interval_s` / 2."""
        return self.notify(watchdog=1)

    def stopping(self) -> bool:
        """The service is shutting down."""
        return self.notify(stopping=1)

    def watchdog_interval_s(self) -> float | None:
        """The watchdog interval systemd expects pings within, or None when it set none.

        As sd_watchdog_enabled(3): ``WATCHDOG_USEC`` must be a positive integer, and when
        ``WATCHDOG_PID`` is set it must be this process's pid.
        """
        usec = self.environ.get("WATCHDOG_USEC", "")
        if not usec:
            return None
        pid = self.environ.get("WATCHDOG_PID", "")
        if pid and pid != str(os.getpid()):
            return None
        if not usec.isdigit() or int(usec) == 0:
            log.warning("ignoring WATCHDOG_USEC=%r: not a positive integer", usec)
            return None
        return int(usec) / 1e6


def _one_line(text: str) -> str:
    return " ".join(text.replace("\0", " ").splitlines())


#: the process-wide notifier the functions below use (reads os.environ at each call)
default = Notifier()


def notify(**fields: object) -> bool:
    """Send ``KEY=VALUE`` fields (keys are upper-cased): ``notify(status="x", errno=5)``."""
    return default.notify(**fields)


def ready(status: str | None = None) -> bool:
    return default.ready(status)


def status(text: str) -> bool:
    return default.status(text)


def watchdog() -> bool:
    return default.watchdog()


def stopping() -> bool:
    return default.stopping()


def watchdog_interval_s() -> float | None:
    return default.watchdog_interval_s()
