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


#: glibc's mallopt parameter number of M_MMAP_THRESHOLD (malloc.h)
_M_MMAP_THRESHOLD = -3
#: blocks from this size up are mapped on their own and given back when freed
MMAP_THRESHOLD_BYTES = 128 * 1024


def return_freed_blocks() -> bool:
    """Make glibc's malloc give large freed blocks back to the system at once.

    glibc maps a block of 128 kB or more on its own, but after such a block is freed it raises
    that threshold to the block's size (up to 32 MB), so the next ones come from the heap and
    stay there after they are freed: a mapping run's per-step numpy temporaries (tables of
    tile numbers, bincounts) then leave a heap that only grows (ACES: +4.5 MB of heap and
    +4.5 MB of other anonymous memory over the log).  Fixing the threshold (``mallopt``)
    turns that off.  Returns whether it was set (glibc only; a no-op elsewhere).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))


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
