"""Where the real laser logs live.

The Intel Research Lab and ACES logs (CARMEN format) with their Kümmerle relation files are the
Freiburg SLAM-evaluation data sets (Creative Commons Attribution), published at
http://ais.informatik.uni-freiburg.de/slamevaluation/datasets.php.  carslam finds them through
one setting: the environment variable ``CARSLAM_DATASETS`` (a folder with ``intel/intel.clf``,
``intel/intel.relations``, ``aces/aces.clf``, ``aces/aces.relations``).  Without it, the folder
``../shared/datasets`` next to the source checkout is used.
"""

from __future__ import annotations

import os
from pathlib import Path

from carslam.errors import DatasetMissingError

ENV_VAR = "CARSLAM_DATASETS"
WHERE_TO_GET = (
    "the Freiburg SLAM-evaluation data sets (CC BY), "
    "http://ais.informatik.uni-freiburg.de/slamevaluation/datasets.php; "
    f"point {ENV_VAR} at a folder holding <name>/<name>.clf and <name>/<name>.relations"
)


def datasets_dir() -> Path:
    """The folder the dataset setting points at (it may not exist)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    return (Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets").resolve()


def dataset_files(name: str) -> tuple[Path, Path]:
    """``(log, relations)`` for the data set ``name`` ("intel", "aces"), or DatasetMissingError."""
    base = datasets_dir() / name
    log, rel = base / f"{name}.clf", base / f"{name}.relations"
    missing = [p for p in (log, rel) if not p.is_file()]
    if missing:
        raise DatasetMissingError(
            f"{', '.join(str(p) for p in missing)} not found; get {WHERE_TO_GET}"
        )
    return log, rel
