"""carslam: real-time 2-D SLAM for a small RC car.

The data path is the package layout: CAN frames -> :mod:`firmware_protocol` ->
:mod:`carslam.sensor` (typed samples, time-ordered) -> :mod:`carslam.odometry` ->
:mod:`carslam.mapping` -> :mod:`carslam.transport` -> :mod:`carslam.viewer`.
"""

__version__ = "0.1.0"
