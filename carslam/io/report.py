"""What ``carslam map`` and ``carslam replay`` write into stats.json: JSON-ready values, RSS.

Shared by the commands that write the same file (a command module imports no other one).
"""

from __future__ import annotations

import dataclasses
import math
import resource
import sys
from pathlib import Path
from typing import Any

import numpy as np

#: the SLAM kernels' module (``kernel_backend`` in stats.json: :func:`carslam.jit.backend`)
KERNELS_MODULE = "carslam.mapping.kernels"


def peak_rss_mb() -> float:
    """Peak resident set size of this process, MiB (ru_maxrss is KiB on Linux)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if sys.platform == "darwin":  # bytes there
        kib //= 1024
    return float(kib) / 1024.0


def jsonable(value: Any, *, nonfinite_as_none: bool = False) -> Any:
    """``value`` as JSON-ready data (stats.json of ``carslam map`` and ``carslam replay``).

    Dataclasses and ``as_dict()`` objects become dicts, tuples lists, numpy scalars and arrays
    Python numbers and lists, paths strings; anything else unknown is written as ``str()``.
    With ``nonfinite_as_none`` a non-finite Python float becomes ``None`` (strict JSON).
    """

    def conv(v: Any) -> Any:
        return jsonable(v, nonfinite_as_none=nonfinite_as_none)

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {k: conv(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, dict):
        return {str(k): conv(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [conv(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if nonfinite_as_none and isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if hasattr(value, "as_dict"):
        return conv(value.as_dict())
    return str(value)
