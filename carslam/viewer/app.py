"""The viewer's two modes: a matplotlib window with keyboard teleop, or a headless PNG.

Window: a 25 Hz matplotlib timer polls the :class:`~carslam.transport.client.StreamClient`
(non-blocking), sends the teleop command that is due (:class:`KeyboardTeleop`), and refreshes
the artists; focus loss and closing the window release every key (the car stops: the last
command is a stop and the daemon's deadman trips without further commands).

Headless: poll for ``duration_s`` (the map arrives by snapshot at once, then deltas), then write
the PNG.  The exit status says whether a map was received, so scripts and tests can rely on it.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from carslam.errors import CarslamError
from carslam.transport.client import StreamClient
from carslam.viewer.render import MapView, render_png, status_lines
from carslam.viewer.teleop import HELP, KeyboardTeleop

TIMER_PERIOD_S = 0.04


class NoDisplayError(CarslamError):
    """An interactive window was asked for where there is no display."""


def run_headless(
    client: StreamClient,
    out: str | Path,
    duration_s: float,
    *,
    stream: TextIO | None = None,
) -> int:
    """Receive for ``duration_s``, write ``out``; 0 if a map was received, 1 if not."""
    log = stream if stream is not None else sys.stdout
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        client.poll(min(0.05, max(0.0, end - time.monotonic())))
    path = render_png(client, out, title=f"carslam  {client.pub_endpoint}")
    for line in status_lines(client):
        print(line, file=log)
    print(f"wrote {path}", file=log)
    if client.map.state is None:
        print(
            f"carslam viewer: no map received from {client.pub_endpoint} / "
            f"{client.router_endpoint} within {duration_s:g} s (daemon running? endpoints and "
            f"CURVE keys right?)",
            file=sys.stderr,
        )
        return 1
    return 0


#: the reply to the viewer's own explore request is the explorer's state this long; then diag's
EXPLORE_REPLY_S = 2.0


def explore_state(client: StreamClient, reply_fresh: bool) -> str | None:
    """The daemon's explorer state as the viewer knows it: the answer to its last request while
    fresh, else the 1 Hz ``diag`` (``explore.state``), else None."""
    if reply_fresh and client.explore_status is not None:
        return client.explore_status.state
    if client.diag is not None:
        explore = client.diag.data.get("explore")
        if isinstance(explore, dict) and isinstance(explore.get("state"), str):
            return str(explore["state"])
    return None


class WindowController:
    """What the window's events do, without the window (the tests drive it directly)."""

    def __init__(self, client: StreamClient, teleop: KeyboardTeleop | None, view: MapView) -> None:
        self.client = client
        self.teleop = teleop
        self.view = view
        self._explore_sent_s = -1e300

    def send_due(self, now_s: float) -> None:
        if self.teleop is None:
            return
        fields = self.teleop.tick(now_s)
        if fields is not None:
            self.client.send_command(**fields)

    def on_timer(self, now_s: float) -> None:
        """Every TIMER_PERIOD_S: send the due command first, then receive and redraw."""
        self.send_due(now_s)
        self.client.poll(0.0)
        self.view.update(self.client, self.teleop)

    def on_key(self, key: str | None, pressed: bool, now_s: float) -> None:
        if self.teleop is None:
            return
        if pressed:
            self.teleop.press(key)
        else:
            self.teleop.release(key)
        fresh = now_s - self._explore_sent_s < EXPLORE_REPLY_S
        action = self.teleop.explore_action(explore_state(self.client, fresh))
        if action is not None:
            self.client.explore(action)
            self._explore_sent_s = now_s
        self.send_due(now_s)

    def on_leave(self, now_s: float) -> None:
        """Focus lost or window closed: release every key (one stop command, then silence)."""
        if self.teleop is not None:
            self.teleop.release_all()
            self.send_due(now_s)


def has_display() -> bool:
    if sys.platform.startswith(("win", "darwin")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run_window(
    client: StreamClient, teleop: KeyboardTeleop | None, *, duration_s: float | None = None
) -> int:
    """Open the window and run until it is closed (or ``duration_s`` passed)."""
    if not has_display():
        raise NoDisplayError(
            "no display (DISPLAY / WAYLAND_DISPLAY unset): use --headless --out FILE.png"
        )
    import matplotlib.pyplot as plt

    if plt.get_backend().lower() in ("agg", "pdf", "svg", "ps", "cairo", "template"):
        raise NoDisplayError(
            f"matplotlib backend {plt.get_backend()!r} cannot open a window: set MPLBACKEND "
            f"(e.g. TkAgg, QtAgg) or use --headless --out FILE.png"
        )
    fig, (ax, text_ax) = plt.subplots(
        2, 1, figsize=(9, 10.5), gridspec_kw={"height_ratios": (5, 1), "hspace": 0.08}
    )
    title = f"carslam viewer  {client.pub_endpoint}"
    if fig.canvas.manager is not None:
        fig.canvas.manager.set_window_title(title)
    ax.set_title(HELP if teleop is not None else "view only", fontsize=8)
    controller = WindowController(client, teleop, MapView(ax, text_ax=text_ax))
    t_end = None if duration_s is None else time.monotonic() + duration_s
    failure: list[BaseException] = []

    def on_timer() -> None:
        try:
            controller.on_timer(time.monotonic())
            fig.canvas.draw_idle()
        except BaseException as exc:  # surfaced after the window closes
            failure.append(exc)
            plt.close(fig)
        if t_end is not None and time.monotonic() > t_end:
            plt.close(fig)

    def on_press(event: Any) -> None:
        controller.on_key(event.key, True, time.monotonic())

    def on_release(event: Any) -> None:
        controller.on_key(event.key, False, time.monotonic())

    def on_leave(_event: Any) -> None:
        controller.on_leave(time.monotonic())

    if teleop is not None:
        # the default key bindings (s = save, l = log scale...) would fight the driving keys
        for name in list(plt.rcParams):
            if name.startswith("keymap."):
                plt.rcParams[name] = []
    fig.canvas.mpl_connect("key_press_event", on_press)
    fig.canvas.mpl_connect("key_release_event", on_release)
    fig.canvas.mpl_connect("figure_leave_event", on_leave)
    fig.canvas.mpl_connect("close_event", on_leave)
    timer = fig.canvas.new_timer(interval=int(TIMER_PERIOD_S * 1000))
    timer.add_callback(on_timer)
    timer.start()
    try:
        plt.show()
    finally:
        timer.stop()
        controller.on_leave(time.monotonic())
    if failure:
        raise failure[0]
    return 0
