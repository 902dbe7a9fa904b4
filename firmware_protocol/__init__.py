"""The STM32 <-> host CAN protocol, version 1 (docs/protocol.md; dbc/carslam.dbc).

This package imports nothing from :mod:`carslam`: the firmware side and test tools can use it
alone.
"""
