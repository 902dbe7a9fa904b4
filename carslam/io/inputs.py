"""Offline SLAM inputs: one interface over CARMEN logs and recorded drive folders.

``carslam map`` and the benchmarks do not care where scans come from: :func:`open_input`
returns a :class:`MapInput` whose iteration yields ``(LaserScan, OdometryPose)`` pairs in input
order, each scan's ``source_index`` set to its position, plus a cheap :meth:`count` for a
progress bar and :meth:`stats` describing what was read and skipped.

- a *file* is a CARMEN log (:mod:`carslam.io.carmen`);
- a *folder* is a recorded drive (``can.log`` + optional ``meta.json``/``truth.csv``), decoded
  through the same pipeline the daemon uses (:mod:`carslam.io.drive`);
- the bare names of the public data sets (``intel``, ``aces``) resolve through
  :mod:`carslam.datasets`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from carslam.datasets import dataset_files
from carslam.errors import InputError
from carslam.io.carmen import CarmenOptions, CarmenReader, count_scans
from carslam.sensor.types import LaserScan, OdometryPose

if TYPE_CHECKING:
    from carslam.config import CarslamConfig

DATASET_NAMES = ("intel", "aces")


class MapInput(Protocol):
    """What ``carslam map`` reads."""

    path: Path
    kind: str  #: "carmen" or "drive"

    def count(self) -> int:
        """Number of scans the input holds (an upper bound if lines may be malformed)."""
        ...

    def __iter__(self) -> Iterator[tuple[LaserScan, OdometryPose]]: ...

    def stats(self) -> dict[str, Any]:
        """Counters of what was read, skipped and why (JSON-ready)."""
        ...


class CarmenInput:
    """A CARMEN log as a :class:`MapInput`."""

    kind = "carmen"

    def __init__(self, path: Path, options: CarmenOptions | None = None) -> None:
        self.path = path
        self.reader = CarmenReader(path, options)

    def count(self) -> int:
        return count_scans(self.path)

    def __iter__(self) -> Iterator[tuple[LaserScan, OdometryPose]]:
        for s in self.reader:
            yield s.scan, s.odom

    def stats(self) -> dict[str, Any]:
        return {
            "format": "carmen",
            **dict(self.reader.stats),
            "skipped_messages": dict(self.reader.skipped_messages),
            "problems": list(self.reader.problems),
            "params": dict(self.reader.params),
        }


def resolve_input_path(spec: str | Path) -> Path:
    """``spec`` as a path; a bare data-set name (``intel``) becomes that data set's log."""
    p = Path(spec)
    if not p.exists() and str(spec) in DATASET_NAMES:
        return dataset_files(str(spec))[0]
    if not p.exists():
        raise InputError(f"{p}: no such file or folder (a CARMEN log or a recorded drive)")
    return p


def open_input(
    spec: str | Path,
    *,
    carmen: CarmenOptions | None = None,
    drive_config: CarslamConfig | None = None,
) -> MapInput:
    """Open a CARMEN log, a recorded drive folder or a data-set name for mapping.

    ``drive_config`` is the :class:`carslam.config.CarslamConfig` whose ``can`` and
    ``odometry`` sections decode a drive (defaults when None).
    """
    p = resolve_input_path(spec)
    if p.is_dir():
        try:  # the CAN stack is only needed for drives
            from carslam.io.drive import DriveInput
        except ImportError as exc:
            raise InputError(f"{p}: reading recorded drives is unavailable here: {exc}") from None
        return DriveInput(p, drive_config)
    return CarmenInput(p, carmen)
