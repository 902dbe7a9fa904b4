"""Sample types shared by every stage after the CAN decoder.

A :class:`LaserScan` is what the SLAM core sees, whether it came from the car's RPLIDAR over CAN
(360 bins, 0..359 deg) or from a CARMEN log (180 beams, -90..+89 deg).  Each bin has a status:
``HIT`` (a usable range), ``NO_RETURN`` (the sensor looked and saw nothing within range: the
beam's line is free up to a configurable distance) or ``MISSING`` (no data: the CAN segment was
lost; ignore the bin completely).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt


class BinStatus(IntEnum):
    HIT = 0
    NO_RETURN = 1
    MISSING = 2


@dataclass(frozen=True, eq=False)
class LaserScan:
    """One revolution / sweep of a 2-D laser, in the laser's own frame."""

    t_s: float  #: time of the first bin, seconds (host clock or log clock)
    ranges_m: npt.NDArray[np.float64]  #: (n,) range of each bin; meaningful where status == HIT
    status: npt.NDArray[np.uint8]  #: (n,) BinStatus of each bin
    angle_min_rad: float  #: angle of bin 0, counter-clockwise from the laser's forward axis
    angle_increment_rad: float  #: angle between consecutive bins
    range_min_m: float = 0.0
    range_max_m: float = 12.0
    #: laser pose in the base (rear-axle / robot) frame: x_m, y_m, yaw_rad
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bin_dt_s: float = 0.0  #: time between consecutive bins (0 = instantaneous scan)
    scan_id: int = -1  #: sender's scan number, -1 if unknown
    source_index: int = -1  #: index of this scan in its input (log line order), -1 if unknown
    meta: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.ranges_m.shape != self.status.shape or self.ranges_m.ndim != 1:
            raise ValueError(
                f"ranges_m {self.ranges_m.shape} and status {self.status.shape} must be equal 1-D"
            )

    @property
    def n_bins(self) -> int:
        return int(self.ranges_m.shape[0])

    def angles_rad(self) -> npt.NDArray[np.float64]:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(
            self.n_bins, dtype=np.float64
        )

    def with_index(self, index: int) -> LaserScan:
        """This scan with ``source_index = index`` (a copy only if it differs)."""
        if self.source_index == index:
            return self
        return dataclasses.replace(self, source_index=index)


@dataclass(frozen=True)
class OdometryPose:
    """Dead-reckoned pose of the base (rear-axle centre) in the odometry frame."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    v_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0

    def as_array(self) -> npt.NDArray[np.float64]:
        return np.array([self.x_m, self.y_m, self.yaw_rad])
