"""What the users of the SLAM filter rely on: :class:`FilterLike`, and the full trajectory.

``carslam map`` and the daemon accept any object with this shape (tests pass small stand-ins);
:class:`carslam.mapping.filter.SlamFilter` is the real one.  Importing this module imports no
kernel (it stays cheap for a configuration check).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError
from carslam.mapping.config import SlamConfig
from carslam.transform import between, compose

if TYPE_CHECKING:
    from carslam.sensor.types import LaserScan, OdometryPose

FloatArray = npt.NDArray[np.float64]


class UpdateLike(Protocol):
    """What one ``process`` call reports (:class:`carslam.mapping.filter.SlamUpdate`)."""

    @property
    def processed(self) -> bool: ...
    @property
    def pose(self) -> Any: ...
    @property
    def n_particles(self) -> int: ...
    @property
    def neff(self) -> float: ...
    @property
    def resampled(self) -> bool: ...
    @property
    def cpu_s(self) -> float: ...


class GridLike(Protocol):
    """The best particle's map (:class:`carslam.mapping.grid.OccupancyGrid`)."""

    @property
    def resolution_m(self) -> float: ...
    @property
    def origin_xy_m(self) -> Any: ...
    def to_occupancy_int8(self) -> npt.NDArray[np.int8]: ...


class FilterLike(Protocol):
    """The part of ``SlamFilter`` that ``carslam map`` and the daemon use (docs/architecture.md).

    ``process`` returns an :class:`UpdateLike`; ``on_pose``, when given, is called once per
    processed scan with the early pose (the daemon's scan-to-pose latency); ``best_map`` a
    :class:`GridLike`; ``set_cpu_budget(cores)`` changes ``[slam] cpu_budget_cores`` for the
    next scans (the daemon gives the filter what its own loop leaves; read back as
    ``cpu_budget_cores``); ``close()`` ends the filter's kernel threads.
    """

    def process(
        self,
        scan: LaserScan,
        odom: OdometryPose,
        on_pose: Callable[[FloatArray], None] | None = None,
    ) -> UpdateLike: ...

    def best_trajectory(self) -> Sequence[tuple[int, Any]]: ...

    def best_map(self) -> GridLike: ...

    def stats(self) -> dict[str, Any]: ...

    @property
    def cpu_budget_cores(self) -> float: ...

    def set_cpu_budget(self, cores: float) -> float | None: ...

    def close(self) -> None: ...


FilterFactory = Callable[[SlamConfig, int], FilterLike]


def default_filter_factory(config: SlamConfig, seed: int) -> FilterLike:
    """:class:`carslam.mapping.filter.SlamFilter` ``(config, seed=seed)`` (imports the kernels)."""
    from carslam.mapping.filter import SlamFilter

    return SlamFilter(config, seed=seed)


def fill_trajectory(
    odom: FloatArray, best: Sequence[tuple[int, Any]], n: int
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Full (n, 3) trajectory from the processed scans' poses, odometry carried between them.

    ``best`` is ``[(source_index, pose)]``; returns ``(poses, is_processed)``.  Without any
    processed scan the odometry itself (relative to the first scan) is returned.
    """
    odom = np.asarray(odom, dtype=np.float64).reshape(-1, 3)
    known = np.zeros(n, dtype=bool)
    poses = np.zeros((n, 3))
    for idx, pose in best:
        i = int(idx)
        if not 0 <= i < n:
            raise InputError(f"the filter reported a pose for scan {i}, but there are {n} scans")
        poses[i] = np.asarray(pose, dtype=np.float64).reshape(3)
        known[i] = True
    rows = np.flatnonzero(known)
    if rows.size == 0:
        return between(np.repeat(odom[:1], n, axis=0), odom), known
    k = np.searchsorted(rows, np.arange(n), side="right") - 1
    anchor = rows[np.maximum(k, 0)]
    out = compose(poses[anchor], between(odom[anchor], odom))
    out[known] = poses[known]
    return out, known
