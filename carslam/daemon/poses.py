"""The 50 Hz pose stream in the map frame: odometry re-anchored on the filter's newest pose.

The filter reports a map pose per scan (5.5 Hz, and an early one before its full update);
between two, the pose stream moves the last map pose by the odometry travelled since that
scan: ``map_pose = anchor_map (+) (anchor_odom^-1 (+) odom)`` (:mod:`carslam.transform`).
Before the first scan the odometry itself is the map pose.  Loop thread only.
"""

from __future__ import annotations

from carslam.sensor.types import OdometryPose
from carslam.transform import Pose, between_pose, compose_pose


class PoseAnchor:
    """Turns odometry poses into map poses; :meth:`anchor` moves the map frame's anchor."""

    def __init__(self) -> None:
        self._anchor_map: Pose | None = None
        self._anchor_odom: OdometryPose | None = None
        #: the newest map pose :meth:`to_map` gave
        self.last_pose_map: Pose = (0.0, 0.0, 0.0)

    def anchor(self, pose_map: Pose, odom: OdometryPose) -> None:
        """The filter put the robot at ``pose_map`` when the odometry read ``odom``."""
        self._anchor_map = pose_map
        self._anchor_odom = odom

    def to_map(self, pose: OdometryPose) -> Pose:
        """``pose`` in the map frame (also kept as :attr:`last_pose_map`)."""
        if self._anchor_map is not None and self._anchor_odom is not None:
            a = self._anchor_odom
            rel = between_pose((a.x_m, a.y_m, a.yaw_rad), (pose.x_m, pose.y_m, pose.yaw_rad))
            self.last_pose_map = compose_pose(self._anchor_map, rel)
        else:
            self.last_pose_map = (pose.x_m, pose.y_m, pose.yaw_rad)
        return self.last_pose_map
