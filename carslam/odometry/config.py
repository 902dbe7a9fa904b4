"""``[odometry]``: car geometry, sensor scales and the gyro-bias / distance fusion parameters.

Defaults are the reference car (docs/reference-car.md, :mod:`carslam.reference_car`):
wheelbase 0.26 m, track 0.16 m, wheel circumference 0.204 m with 10 magnets (0.0204 m per Hall
pulse), MPU-9250 at 131 LSB per deg/s.
"""

from __future__ import annotations

from dataclasses import dataclass

from carslam import reference_car as car
from carslam.config import setting


@dataclass(frozen=True)
class OdometryConfig:
    """How gyro and Hall-encoder samples become a dead-reckoned pose."""

    track_m: float = setting(car.REAR_TRACK_M, min=0.02, max=2.0, doc="rear wheel track, m")
    wheel_circumference_m: float = setting(
        car.WHEEL_CIRCUMFERENCE_M, min=0.01, max=5.0, doc="rolling circumference of a rear wheel, m"
    )
    pulses_per_revolution: int = setting(
        car.MAGNETS_PER_WHEEL, min=1, max=1000, doc="Hall magnets per wheel (pulses per revolution)"
    )
    gyro_scale: float = setting(
        1.0, min=0.5, max=1.5, doc="calibrated gyro scale factor (true = measured / scale)"
    )
    initial_gyro_bias_dps: float = setting(
        0.0, min=-20.0, max=20.0, doc="gyro bias assumed before the first standstill, deg/s"
    )
    standstill_s: float = setting(
        0.5,
        min=0.05,
        max=30.0,
        doc="no pulses and zero wheel speed for this long = standstill: the bias is learnt",
    )
    standstill_max_rate_dps: float = setting(
        3.0,
        min=0.1,
        max=50.0,
        doc="a bias-corrected gyro reading above this is real rotation, not standstill",
    )
    bias_time_constant_s: float = setting(
        2.0,
        min=0.01,
        max=600.0,
        doc="time constant of the standstill bias tracker (exponential average), s",
    )
    max_bias_dps: float = setting(
        10.0, min=0.1, max=50.0, doc="bias estimates beyond this are refused (and counted)"
    )
    zero_rate_at_standstill: bool = setting(
        True,
        doc="at standstill the yaw rate is taken as 0 (a car cannot turn on the spot)",
    )
    distance_source: str = setting(
        "pulses",
        choices=("pulses", "wheel_speed"),
        doc="primary distance: Hall pulse counters, or the firmware's wheel_speed",
    )
    max_speed_m_s: float = setting(
        5.0,
        min=0.1,
        max=50.0,
        doc="pulse deltas implying more than this are implausible: wheel_speed is used instead",
    )
    crosscheck_window_s: float = setting(
        1.0, min=0.1, max=60.0, doc="window over which pulse and wheel_speed distances are compared"
    )
    crosscheck_tolerance: float = setting(
        0.25,
        min=0.01,
        max=10.0,
        doc="relative disagreement (|d_pulses - d_speed| / d_pulses) counted as a mismatch",
    )
    crosscheck_min_distance_m: float = setting(
        0.2, min=0.0, max=100.0, doc="windows shorter than this distance are not cross-checked"
    )
    max_gap_s: float = setting(
        0.5,
        min=0.011,
        max=10.0,
        doc="a gap between samples longer than this is not integrated for yaw (counted)",
    )
    history_s: float = setting(
        10.0, min=0.5, max=600.0, doc="pose history kept for pose_at() lookups, s"
    )
    max_extrapolation_s: float = setting(
        0.2, min=0.0, max=5.0, doc="pose_at() beyond the newest sample extrapolates at most this"
    )

    @property
    def metres_per_pulse(self) -> float:
        return self.wheel_circumference_m / self.pulses_per_revolution
