"""Trajectory CSV files: ``trajectory.csv`` / ``online.csv`` written by ``carslam map`` and the
simulator's ``truth.csv``.

Format: a header line naming the columns, then one row per pose, comma separated.  The columns
``t,x,y,yaw`` (seconds, metres, metres, radians; REP-103 axes) are required, in any order;
others are ignored by :func:`read_trajectory_csv`.  ``t`` is written so that reading it back
gives the *same* float (six decimals when that is exact, e.g. CARMEN ``ipc_timestamp`` s,
otherwise the shortest round-trip form), because the relations metric matches times exactly.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from carslam.errors import InputError

COLUMNS = ("t", "x", "y", "yaw")
#: rows formatted at a time by :func:`write_trajectory_csv`
_BLOCK_ROWS = 4096


def format_time(t_s: float) -> str:
    """``t_s`` with six decimals if that round-trips exactly, else ``repr``."""
    text = f"{t_s:.6f}"
    return text if float(text) == t_s else repr(float(t_s))


def write_trajectory_csv(
    path: str | Path,
    t_s: Sequence[float] | npt.NDArray[np.float64],
    poses: npt.NDArray[np.float64],
) -> Path:
    """Write ``t,x,y,yaw`` rows; ``poses`` is (n, 3)."""
    p = Path(path)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if len(t_s) != poses.shape[0]:
        raise ValueError(f"{len(t_s)} times but {poses.shape[0]} poses")
    with p.open("w", encoding="utf-8", newline="\n") as f:
        f.write(",".join(COLUMNS) + "\n")
        # in blocks of rows: no list of Python floats and strings for a whole long log
        for lo in range(0, poses.shape[0], _BLOCK_ROWS):
            block = poses[lo : lo + _BLOCK_ROWS].tolist()
            times = _floats(t_s[lo : lo + _BLOCK_ROWS])
            f.write(
                "".join(
                    f"{format_time(t)},{x:.6f},{y:.6f},{yaw:.7f}\n"
                    for t, (x, y, yaw) in zip(times, block)
                )
            )
    return p


def _floats(values: Iterable[float]) -> Iterable[float]:
    return (float(v) for v in values)


def read_trajectory_csv(
    path: str | Path,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(t_s (n,), poses (n, 3))`` from a CSV with a ``t,x,y,yaw`` header.

    Raises :class:`InputError` naming the file and line for a missing file or column, a
    malformed or non-finite value, or an empty file.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot read the trajectory: {exc}") from None
    lines = text.splitlines()
    if not lines:
        raise InputError(f"{p}: empty file, expected a 't,x,y,yaw' header")
    header = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise InputError(
            f"{p}:1: header {lines[0]!r} lacks column(s) {', '.join(missing)} (need t,x,y,yaw)"
        )
    cols = [header.index(c) for c in COLUMNS]
    t: list[float] = []
    rows: list[tuple[float, float, float]] = []
    for line_no, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != len(header):
            raise InputError(f"{p}:{line_no}: {len(fields)} fields, header has {len(header)}")
        try:
            vals = [float(fields[c]) for c in cols]
        except ValueError:
            raise InputError(f"{p}:{line_no}: a t/x/y/yaw value is not a number") from None
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"{p}:{line_no}: a t/x/y/yaw value is not finite")
        t.append(vals[0])
        rows.append((vals[1], vals[2], vals[3]))
    if not t:
        raise InputError(f"{p}: no poses after the header")
    return np.array(t, dtype=np.float64), np.array(rows, dtype=np.float64).reshape(-1, 3)
