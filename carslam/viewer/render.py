"""Drawing the assembled map, pose, trajectory, scan and diagnostics with matplotlib.

The map is drawn like rviz / map_server images: free white, occupied black, unknown grey,
row 0 at the bottom (``origin="lower"``), axes in metres of the map frame.  The scan's HIT
bins are drawn as red points at their map-frame end points (pose at scan time + laser mount).
matplotlib is imported lazily, only by the functions that draw, so the rest of carslam works
without it; headless PNGs use the Agg canvas directly (no pyplot, no global figure state).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from carslam.transport.client import StreamClient
from carslam.viewer.teleop import KeyboardTeleop

#: grey level of unknown cells (free = 1 white, occupied = 0 black)
UNKNOWN_GREY = 0.62
HEADING_LENGTH_M = 0.35


def map_image(grid: npt.NDArray[np.int8]) -> npt.NDArray[np.float32]:
    """Grey levels of an occupancy grid: 1 - p/100, unknown (-1) -> UNKNOWN_GREY."""
    img = 1.0 - np.clip(grid.astype(np.float32), 0.0, 100.0) / 100.0
    img[grid < 0] = UNKNOWN_GREY
    return img


def _flat(prefix: str, value: Any, out: list[str], depth: int = 0) -> None:
    if isinstance(value, dict) and depth < 2:
        for k, v in value.items():
            _flat(f"{prefix}.{k}" if prefix else str(k), v, out, depth + 1)
    elif isinstance(value, float):
        out.append(f"{prefix}={value:.3g}")
    elif isinstance(value, bool | int | str):
        out.append(f"{prefix}={value}")


def status_lines(client: StreamClient, teleop: KeyboardTeleop | None = None) -> list[str]:
    """The text panel: pose, map, link counters, teleop state and a digest of diag."""
    lines = []
    p = client.pose
    if p is not None:
        lines.append(
            f"pose x {p.x_m:7.2f} m  y {p.y_m:7.2f} m  yaw {math.degrees(p.yaw_rad):6.1f} deg"
            f"  v {p.v_m_s:4.2f} m/s"
        )
    else:
        lines.append("pose: waiting")
    st = client.map.state
    if st is not None:
        h, w = st.grid.shape
        lines.append(f"map {w}x{h} @ {st.resolution_m:.3f} m  seq {st.seq}")
    else:
        lines.append("map: waiting for snapshot / keyframe")
    s = client.stats
    missed = sum(v for k, v in s.items() if k.startswith("missed_"))
    rejected = sum(v for k, v in s.items() if k.startswith("rejected_"))
    lines.append(
        f"link scans {s['received_scan']}  map gaps {client.map.stats['gaps']}"
        f"  missed {missed}  rejected {rejected}"
    )
    if teleop is not None:
        ack = client.last_ack
        verdict = "" if ack is None else ("  ok" if ack.accepted else f"  REFUSED {ack.reason}")
        lines.append(teleop.status() + verdict)
        ex = client.explore_status
        if ex is not None:
            verdict = "" if ex.accepted else f"  REFUSED {ex.reason}"
            lines.append(f"explore {ex.state}{verdict}  (x: start / pause)")
    if client.diag is not None:
        digest: list[str] = []
        data = {k: v for k, v in client.diag.data.items() if k != "transport"}
        _flat("", data, digest)
        for i in range(0, min(len(digest), 12), 3):
            lines.append("  ".join(digest[i : i + 3]))
    return lines


class MapView:
    """The artists of one viewer axes; :meth:`update` refreshes them from a client.

    ``text_ax``: an axes of its own for the status text (below the map, so it never hides the
    map); without one the text is drawn over the map's top-left corner.
    """

    def __init__(self, ax: Any, text_ax: Any = None) -> None:
        self.ax = ax
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_facecolor((UNKNOWN_GREY,) * 3)
        self.image: Any = None
        self._map_version = -1
        self._extent: tuple[float, float, float, float] | None = None
        (self.traj_line,) = ax.plot([], [], "-", color="tab:blue", lw=1.0, alpha=0.7)
        (self.scan_points,) = ax.plot([], [], ".", color="red", ms=2.5)
        (self.heading,) = ax.plot([], [], "-", color="tab:green", lw=2.5)
        (self.robot,) = ax.plot([], [], "o", color="tab:green", ms=7)
        if text_ax is not None:
            text_ax.set_axis_off()
        host = ax if text_ax is None else text_ax
        self.text = host.text(
            0.01,
            0.99,
            "",
            transform=host.transAxes,
            va="top",
            ha="left",
            family="monospace",
            fontsize=7,
            bbox=None
            if text_ax is not None
            else {"facecolor": "white", "alpha": 0.75, "edgecolor": "none"},
        )
        self._last_pose_seq = -1

    def update(self, client: StreamClient, teleop: KeyboardTeleop | None = None) -> bool:
        """Refresh from ``client``; True if the map extent changed (limits were reset)."""
        reset = False
        st = client.map.state
        if st is not None and client.map.version != self._map_version:
            self._map_version = client.map.version
            h, w = st.grid.shape
            ox, oy = st.origin_xy_m
            extent = (ox, ox + w * st.resolution_m, oy, oy + h * st.resolution_m)
            img = map_image(st.grid)
            if self.image is None:
                self.image = self.ax.imshow(
                    img,
                    cmap="gray",
                    vmin=0.0,
                    vmax=1.0,
                    origin="lower",
                    extent=extent,
                    interpolation="nearest",
                    zorder=0,
                )
            else:
                self.image.set_data(img)
                self.image.set_extent(extent)
            if extent != self._extent:
                self._extent = extent
                self.ax.set_xlim(extent[0], extent[1])
                self.ax.set_ylim(extent[2], extent[3])
                reset = True
        p = client.pose
        if p is not None and p.seq != self._last_pose_seq:
            self._last_pose_seq = p.seq
            if client.trajectory:
                xs, ys = zip(*client.trajectory)
                self.traj_line.set_data(xs, ys)
            self.robot.set_data([p.x_m], [p.y_m])
            self.heading.set_data(
                [p.x_m, p.x_m + HEADING_LENGTH_M * math.cos(p.yaw_rad)],
                [p.y_m, p.y_m + HEADING_LENGTH_M * math.sin(p.yaw_rad)],
            )
        if client.scan is not None:
            pts = client.scan.points_xy_m()
            self.scan_points.set_data(pts[:, 0], pts[:, 1])
        self.text.set_text("\n".join(status_lines(client, teleop)))
        return reset


def render_png(client: StreamClient, out: str | Path, *, title: str = "carslam") -> Path:
    """Write the assembled map with pose, trajectory, scan and status to a PNG file."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 9.6), dpi=110)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 1, height_ratios=(5, 1), hspace=0.08)
    ax = fig.add_subplot(grid[0])
    view = MapView(ax, text_ax=fig.add_subplot(grid[1]))
    view.update(client)
    ax.set_title(title, fontsize=9)
    path = Path(out)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path
