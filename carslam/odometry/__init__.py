"""carslam.odometry: gyro + Hall-encoder dead reckoning (the SLAM's motion prior).

The fusion's names are imported on first use (PEP 562 module ``__getattr__``): reading a config
file imports :mod:`carslam.odometry.config` and so this package, and must not pull in the CAN
stack that :mod:`carslam.odometry.fusion` needs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from carslam.odometry.config import OdometryConfig

if TYPE_CHECKING:
    from carslam.odometry.fusion import OdometryCounters, OdometryFusion, wrap_angle

__all__ = ["OdometryConfig", "OdometryCounters", "OdometryFusion", "wrap_angle"]

_LAZY = {"OdometryCounters", "OdometryFusion", "wrap_angle"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from carslam.odometry import fusion

        return getattr(fusion, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
