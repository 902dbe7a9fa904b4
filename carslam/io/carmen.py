"""Reader for CARMEN laser logs (``*.clf``) and Kümmerle relation files (``*.relations``).

A CARMEN log holds one message per line, ``NAME field ... ipc_timestamp ipc_hostname
logger_timestamp`` (CARMEN robotics toolkit, ``carmen/src/logger``; the formats the Freiburg
SLAM-evaluation logs use are listed in each log's own ``#`` header):

``FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp host logger_timestamp``
    The old front-laser message.  Ranges in metres; beam ``i`` points at
    ``-90 deg + i * res`` counter-clockwise with ``res = 180/n`` deg for even ``n`` and
    ``180/(n-1)`` deg for odd ``n`` (a 180 deg fan).  ``x y theta`` is the laser pose, ``odom_*``
    the robot's odometry pose at the scan time; this reader uses the odometry pose.  The laser
    mount comes from ``PARAM robot_frontlaser_offset`` (metres forward of the robot centre).
``ROBOTLASER1 type start_angle fov res max_range accuracy remission_mode n r_1 .. r_n m
e_1 .. e_m laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv forward_safety
side_safety turn_axis ipc_timestamp host logger_timestamp``
    The newer message with its own geometry header (angles in radians).  The mount is the
    laser pose expressed in the robot pose's frame, per message.
``ODOM x y theta tv rv accel ipc_timestamp host logger_timestamp``
    Wheel odometry between scans.
``PARAM name value ...``
    Parameters; ``#`` lines are comments.  Other message types (``RLASER``, ``TRUEPOS``,
    ``SYNC``, ``NMEA-*``...) are counted per type and skipped.

Range mapping.  A reading ``>=`` the usable maximum (``CarmenOptions.max_usable_range_m``, and
for ROBOTLASER1 also ``>=`` the message's own maximum range) is the laser's "no return" value
(81.83 m on the Intel log, 50.0 m on ACES) and becomes :attr:`BinStatus.NO_RETURN`; a reading
``<= 0``, below ``min_range_m`` or not finite becomes :attr:`BinStatus.MISSING`.

Time.  ``t_s`` is the message's ``ipc_timestamp``.  Scans are yielded in file order, which is
*not* time order on every log (the Intel log steps back in time 631 times).  The timestamp text
is kept (:attr:`CarmenScan.t_text`) because the relation files name scans by that exact value.

Malformed input.  A line that cannot be parsed (wrong field count, a non-number, a negative beam
count) is *skipped and counted* (``stats["malformed_lines"]``) and described, with file and line
number, in :attr:`CarmenReader.problems` (the first :data:`MAX_PROBLEMS`) and in a logged
warning; with ``CarmenOptions(strict=True)`` it raises :class:`~carslam.errors.InputError`
instead.  A file that cannot be read at all always raises :class:`InputError`.

Relation files (Kümmerle et al., "On measuring the accuracy of SLAM algorithms", Autonomous
Robots 27(4):387-407, 2009) hold ``t1 t2 x y z roll pitch yaw`` per line: the pose of the robot
at ``t2`` expressed in its frame at ``t1``; :func:`read_relations` reads them.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from carslam.config import setting
from carslam.errors import InputError
from carslam.sensor.types import BinStatus, LaserScan, OdometryPose
from carslam.transform import between_pose

log = logging.getLogger(__name__)

#: how many problem descriptions a reader keeps (all are counted)
MAX_PROBLEMS = 50

SCAN_MESSAGES = ("FLASER", "ROBOTLASER1")


@dataclass(frozen=True)
class CarmenOptions:
    """How a CARMEN log is turned into :class:`LaserScan` s."""

    max_usable_range_m: float = setting(
        49.99,
        min=0.1,
        doc="readings >= this are 'no return' (Intel's 81.83 m and ACES's 50.0 m are both above)",
    )
    min_range_m: float = setting(0.0, min=0.0, doc="readings below this are MISSING")
    strict: bool = setting(False, doc="raise InputError on a malformed line instead of skipping")


@dataclass(frozen=True, eq=False)
class CarmenScan:
    """One laser message with the odometry pose the log gives for it."""

    scan: LaserScan  #: ranges, status, angles, mount, t_s = ipc_timestamp
    odom: OdometryPose  #: the robot's odometry pose at the scan (odom_x.. / robot_x..)
    laser_pose: tuple[float, float, float]  #: the laser pose as logged (x, y, theta)
    t_text: str  #: the ipc_timestamp exactly as written in the log
    line_no: int  #: 1-based line number in the file
    message: str  #: "FLASER" or "ROBOTLASER1"


def flaser_angles(n: int) -> tuple[float, float]:
    """``(angle_min_rad, angle_increment_rad)`` of an ``n``-beam FLASER fan."""
    if n <= 0:
        raise ValueError(f"beam count must be positive, got {n}")
    res_deg = 180.0 / n if n % 2 == 0 or n == 1 else 180.0 / (n - 1)
    return -math.pi / 2.0, math.radians(res_deg)


def classify_ranges(
    ranges_m: npt.NDArray[np.float64], no_return_at_m: float, min_range_m: float
) -> npt.NDArray[np.uint8]:
    """Per-beam :class:`BinStatus`: NO_RETURN at/above ``no_return_at_m``, MISSING if invalid."""
    status = np.full(ranges_m.shape, BinStatus.HIT, dtype=np.uint8)
    with np.errstate(invalid="ignore"):
        status[ranges_m >= no_return_at_m] = BinStatus.NO_RETURN
        bad = ~np.isfinite(ranges_m) | (ranges_m <= 0.0) | (ranges_m < min_range_m)
    status[bad] = BinStatus.MISSING
    return status


class _MalformedLineError(Exception):
    pass


def _floats(tokens: list[str], what: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise _MalformedLineError(f"{what}: {bad!r} is not a number") from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _count(tokens: list[str], i: int, what: str) -> int:
    if i >= len(tokens):
        raise _MalformedLineError(f"line ends before the {what}")
    try:
        n = int(tokens[i])
    except ValueError:
        raise _MalformedLineError(f"{what} {tokens[i]!r} is not an integer") from None
    if n < 0:
        raise _MalformedLineError(f"{what} {n} is negative")
    return n


class CarmenReader:
    """Iterate the laser messages of a CARMEN log as :class:`CarmenScan` s, in file order.

    ``for s in CarmenReader(path): slam.process(s.scan, s.odom)``.  After (or during) the
    iteration, :attr:`stats` counts every line kind, :attr:`params` holds the PARAM lines seen,
    :attr:`odometry` the ODOM messages (only with ``keep_odometry=True``) and :attr:`problems`
    describes malformed lines.  The file is streamed: memory stays flat on long logs.
    """

    def __init__(
        self,
        path: str | Path,
        options: CarmenOptions | None = None,
        *,
        keep_odometry: bool = False,
    ) -> None:
        self.path = Path(path)
        self.options = options or CarmenOptions()
        self.keep_odometry = keep_odometry
        self.stats: Counter[str] = Counter()
        self.skipped_messages: Counter[str] = Counter()
        self.params: dict[str, str] = {}
        self.odometry: list[OdometryPose] = []
        self.problems: list[str] = []
        self._front_offset_m = 0.0

    # -- iteration -------------------------------------------------------------------------

    def __iter__(self) -> Iterator[CarmenScan]:
        index = 0
        try:
            fh = self.path.open("r", encoding="utf-8", errors="replace")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot read the CARMEN log: {exc}") from None
        with fh:
            for line_no, line in enumerate(fh, start=1):
                self.stats["lines"] += 1
                tokens = line.split()
                if not tokens:
                    self.stats["blank_lines"] += 1
                    continue
                if tokens[0].startswith("#"):
                    self.stats["comment_lines"] += 1
                    continue
                try:
                    scan = self._parse(tokens, line_no, index)
                except _MalformedLineError as exc:
                    self._problem(line_no, tokens[0], str(exc))
                    continue
                if scan is not None:
                    index += 1
                    yield scan

    def read_all(self) -> list[CarmenScan]:
        """Every scan of the log in a list (convenience for tests and short logs)."""
        return list(self)

    def _problem(self, line_no: int, name: str, why: str) -> None:
        text = f"{self.path}:{line_no}: malformed {name} line: {why}"
        if self.options.strict:
            raise InputError(text)
        self.stats["malformed_lines"] += 1
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(text)
            log.warning("%s (skipped)", text)

    # -- messages --------------------------------------------------------------------------

    def _parse(self, tokens: list[str], line_no: int, index: int) -> CarmenScan | None:
        name = tokens[0]
        if name == "FLASER":
            scan = self._flaser(tokens, line_no, index)
            self.stats["flaser"] += 1
            return scan
        if name == "ROBOTLASER1":
            scan = self._robotlaser1(tokens, line_no, index)
            self.stats["robotlaser1"] += 1
            return scan
        if name == "ODOM":
            self._odom(tokens)
            self.stats["odom"] += 1
            return None
        if name == "PARAM":
            self._param(tokens)
            self.stats["param"] += 1
            return None
        self.stats["other_messages"] += 1
        self.skipped_messages[name] += 1
        return None

    def _param(self, tokens: list[str]) -> None:
        if len(tokens) < 3:
            raise _MalformedLineError("expected PARAM name value")
        name, value = tokens[1], tokens[2]
        if name == "robot_frontlaser_offset":
            (offset,) = _floats([value], "robot_frontlaser_offset")
            if not math.isfinite(offset):
                raise _MalformedLineError(f"robot_frontlaser_offset {value!r} is not finite")
            self._front_offset_m = offset
        self.params[name] = value

    def _odom(self, tokens: list[str]) -> None:
        if len(tokens) < 8:
            raise _MalformedLineError(f"expected at least 8 fields, got {len(tokens)}")
        x, y, th, tv, rv, _acc, t = _floats(tokens[1:8], "ODOM")
        if self.keep_odometry:
            self.odometry.append(
                OdometryPose(t_s=t, x_m=x, y_m=y, yaw_rad=th, v_m_s=tv, yaw_rate_rad_s=rv)
            )

    def _flaser(self, tokens: list[str], line_no: int, index: int) -> CarmenScan:
        n = _count(tokens, 1, "beam count")
        if n == 0:
            raise _MalformedLineError("beam count is 0")
        need = 2 + n + 6 + 1  # name, n, ranges, laser pose, odom pose, ipc_timestamp
        if len(tokens) < need:
            raise _MalformedLineError(f"{n} beams need at least {need} fields, got {len(tokens)}")
        if len(tokens) > need + 2:
            raise _MalformedLineError(
                f"{n} beams need at most {need + 2} fields, got {len(tokens)}"
            )
        ranges = np.array(_floats(tokens[2 : 2 + n], "range"), dtype=np.float64)
        lx, ly, lth, ox, oy, oth, t = _floats(tokens[2 + n : 2 + n + 7], "pose/timestamp")
        self._check_finite(lx, ly, lth, ox, oy, oth, t)
        angle_min, angle_inc = flaser_angles(n)
        opts = self.options
        scan = LaserScan(
            t_s=t,
            ranges_m=ranges,
            status=classify_ranges(ranges, opts.max_usable_range_m, opts.min_range_m),
            angle_min_rad=angle_min,
            angle_increment_rad=angle_inc,
            range_min_m=opts.min_range_m,
            range_max_m=opts.max_usable_range_m,
            mount=(self._front_offset_m, 0.0, 0.0),
            source_index=index,
        )
        return CarmenScan(
            scan=scan,
            odom=OdometryPose(t_s=t, x_m=ox, y_m=oy, yaw_rad=oth),
            laser_pose=(lx, ly, lth),
            t_text=tokens[2 + n + 6],
            line_no=line_no,
            message="FLASER",
        )

    def _robotlaser1(self, tokens: list[str], line_no: int, index: int) -> CarmenScan:
        if len(tokens) < 9:
            raise _MalformedLineError(f"header needs 9 fields, got {len(tokens)}")
        start, fov, res, max_range, _accuracy, _mode = _floats(tokens[2:8], "header")
        n = _count(tokens, 8, "beam count")
        if n == 0:
            raise _MalformedLineError("beam count is 0")
        m = _count(tokens, 9 + n, "remission count")
        tail = 10 + n + m
        need = tail + 12  # laser pose 3, robot pose 3, tv rv fwd side turn 5, ipc_timestamp 1
        if len(tokens) < need or len(tokens) > need + 2:
            raise _MalformedLineError(f"{n} beams, {m} remissions need {need}..{need + 2} fields")
        ranges = np.array(_floats(tokens[9 : 9 + n], "range"), dtype=np.float64)
        vals = _floats(tokens[tail : tail + 12], "pose/timestamp")
        lx, ly, lth, rx, ry, rth, tv, rv = vals[:8]
        t = vals[11]
        self._check_finite(start, fov, res, max_range, lx, ly, lth, rx, ry, rth, t)
        if res <= 0.0:
            raise _MalformedLineError(f"angular resolution {res} must be positive")
        # mount = robot pose^-1 (+) laser pose
        mount = between_pose((rx, ry, rth), (lx, ly, lth))
        opts = self.options
        no_return_at = opts.max_usable_range_m
        if max_range > 0.0:
            no_return_at = min(no_return_at, max_range)
        scan = LaserScan(
            t_s=t,
            ranges_m=ranges,
            status=classify_ranges(ranges, no_return_at, opts.min_range_m),
            angle_min_rad=start,
            angle_increment_rad=res,
            range_min_m=opts.min_range_m,
            range_max_m=no_return_at,
            mount=mount,
            source_index=index,
        )
        return CarmenScan(
            scan=scan,
            odom=OdometryPose(t_s=t, x_m=rx, y_m=ry, yaw_rad=rth, v_m_s=tv, yaw_rate_rad_s=rv),
            laser_pose=(lx, ly, lth),
            t_text=tokens[tail + 11],
            line_no=line_no,
            message="ROBOTLASER1",
        )

    @staticmethod
    def _check_finite(*values: float) -> None:
        if not all(math.isfinite(v) for v in values):
            raise _MalformedLineError("a pose, timestamp or header value is not finite")


def read_carmen(
    path: str | Path, options: CarmenOptions | None = None
) -> tuple[list[CarmenScan], CarmenReader]:
    """Read a whole log: ``(scans, reader)``; the reader carries stats, params and problems."""
    reader = CarmenReader(path, options, keep_odometry=True)
    return reader.read_all(), reader


def count_scans(path: str | Path) -> int:
    """Number of FLASER / ROBOTLASER1 lines (cheap pre-pass for a progress bar)."""
    prefixes = tuple(f"{m} ".encode() for m in SCAN_MESSAGES)
    try:
        with Path(path).open("rb") as fh:
            return sum(1 for line in fh if line.startswith(prefixes))
    except OSError as exc:
        raise InputError(f"{path}: cannot read the CARMEN log: {exc}") from None


# -- relations -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Relations:
    """Relative-pose relations ``t1 t2 dx dy dyaw`` (robot at t2 in the robot frame at t1)."""

    t1_s: npt.NDArray[np.float64]
    t2_s: npt.NDArray[np.float64]
    #: (n, 3) x_m, y_m, yaw_rad of each relation
    delta: npt.NDArray[np.float64]
    path: Path | None = None
    malformed_lines: int = 0
    problems: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.t1_s.shape[0])


def read_relations(path: str | Path, *, strict: bool = False) -> Relations:
    """Read a Kümmerle ``*.relations`` file (``t1 t2 x y z roll pitch yaw`` per line).

    ``#`` and blank lines are ignored.  A malformed line (not 8 numbers, or not finite) is
    skipped and counted, or raises :class:`InputError` naming file and line with ``strict``.
    A file with no relations at all raises :class:`InputError`.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{p}: cannot read the relations file: {exc}") from None
    t1: list[float] = []
    t2: list[float] = []
    delta: list[tuple[float, float, float]] = []
    problems: list[str] = []
    bad = 0
    for line_no, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        why = ""
        if len(tokens) != 8:
            why = f"expected 8 fields (t1 t2 x y z roll pitch yaw), got {len(tokens)}"
        else:
            try:
                vals = [float(v) for v in tokens]
            except ValueError:
                why = "a field is not a number"
            else:
                if not all(math.isfinite(v) for v in vals):
                    why = "a field is not finite"
        if why:
            msg = f"{p}:{line_no}: malformed relation: {why}"
            if strict:
                raise InputError(msg)
            bad += 1
            if len(problems) < MAX_PROBLEMS:
                problems.append(msg)
                log.warning("%s (skipped)", msg)
            continue
        t1.append(vals[0])
        t2.append(vals[1])
        delta.append((vals[2], vals[3], vals[7]))
    if not t1:
        raise InputError(f"{p}: no relations found ({bad} malformed lines)")
    return Relations(
        t1_s=np.array(t1),
        t2_s=np.array(t2),
        delta=np.array(delta, dtype=np.float64).reshape(-1, 3),
        path=p,
        malformed_lines=bad,
        problems=problems,
    )
