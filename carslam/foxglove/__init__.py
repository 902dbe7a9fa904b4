"""carslam in Foxglove: the live bridge (``carslam foxglove``) and the MCAP export
(``carslam export``), on one set of converters (docs/foxglove.md).

:mod:`carslam.foxglove.convert` turns carslam's data -- the ZeroMQ stream messages of
:mod:`carslam.transport.schema`, decoded CAN frames, odometry poses, maps, worlds and
trajectories -- into Foxglove's well-known schemas; :mod:`carslam.foxglove.bridge` serves them
live over the Foxglove WebSocket protocol, :mod:`carslam.foxglove.export` writes a recorded
drive as one MCAP file.  Both need the ``foxglove-sdk`` package, the optional extra
``carslam[foxglove]``; the car's install never imports this package.
"""

from __future__ import annotations

from types import ModuleType

from carslam.errors import CarslamError

INSTALL_HINT = "pip install 'carslam[foxglove]'"


class FoxgloveMissingError(CarslamError):
    """The foxglove-sdk package (extra ``carslam[foxglove]``) is not installed."""


def require_sdk() -> ModuleType:
    """The ``foxglove`` module, or a :class:`FoxgloveMissingError` that says how to install it."""
    try:
        import foxglove
        import foxglove.channels
        import foxglove.messages
    except ImportError as exc:
        raise FoxgloveMissingError(
            f"this command needs the Foxglove SDK ({exc}); install it with: {INSTALL_HINT}"
        ) from None
    return foxglove
