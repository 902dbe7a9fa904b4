"""The exception tree of :mod:`firmware_protocol`.

Every error this package raises on purpose derives from :class:`ProtocolError`, so a caller
can catch one type.  The receive pipeline (:class:`firmware_protocol.receiver.FrameReceiver`)
never lets these escape for bad input from the bus: it counts them in
:class:`firmware_protocol.stats.ReceiveStats` instead.
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Base class of every error :mod:`firmware_protocol` raises on purpose."""


class UnknownFrameError(ProtocolError, KeyError):
    """A CAN identifier (or an extended/remote/FD frame) that the contract does not define."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "unknown frame"


class MalformedFrameError(ProtocolError, ValueError):
    """A frame with a known identifier whose length or content violates the contract."""


class E2EError(MalformedFrameError):
    """A frame whose end-to-end CRC does not match its content."""


class EncodeRangeError(ProtocolError, ValueError):
    """A frame field is outside the range its DBC signal can carry (the message names it)."""


class DbcError(ProtocolError):
    """The DBC file cannot be loaded or does not describe the frames the code expects."""
