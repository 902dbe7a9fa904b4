"""carslam.odometry: gyro + Hall-encoder dead reckoning (the SLAM's motion prior)."""

from carslam.odometry.config import OdometryConfig
from carslam.odometry.fusion import OdometryCounters, OdometryFusion, wrap_angle

__all__ = ["OdometryConfig", "OdometryCounters", "OdometryFusion", "wrap_angle"]
