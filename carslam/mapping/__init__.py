"""carslam.mapping: the SLAM core (GMapping-class Rao-Blackwellized particle filter).

``SlamFilter(SlamConfig(...), seed=0).process(scan, odom)``; see docs/slam.md.  The heavy
modules (numba kernels) are imported on first use, so reading a configuration stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["OccupancyGrid", "SlamConfig", "SlamFilter", "SlamUpdate"]

_WHERE = {
    "SlamConfig": "carslam.mapping.config",
    "SlamFilter": "carslam.mapping.filter",
    "SlamUpdate": "carslam.mapping.filter",
    "OccupancyGrid": "carslam.mapping.grid",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'carslam.mapping' has no attribute {name!r}")
