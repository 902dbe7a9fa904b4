"""A scripted teleop client: drives a route through the daemon's ROUTER, as the viewer would.

:class:`ScriptedPilot` connects a :class:`carslam.transport.client.StreamClient`, and every
``period_s`` (20 Hz) asks its ``drive`` (anything with ``command(t_s, pose)`` and
``finished(t_s)``, e.g. :func:`carslam.sim.drives.load_drive`'s) for the command at the car's
current time and pose (``state()``: ``(t_s, (x, y, yaw))``, e.g. the simulator's truth) and
sends it.  When the daemon's ``diag`` says ``teleop.rearm_required`` (after an STM32 restart or
a deadman trip) it sends one enable = 0 command first, the re-arm the firmware wants.  It ends
after ``duration_s`` or at the route's end, and stands the car (enable = 0) before it leaves.
Runs on its own thread; ``errors`` holds what stopped it.  ``carslam demo`` uses it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

#: one command every 50 ms (the viewer's keyboard rate)
PILOT_PERIOD_S = 0.05

Pose = tuple[float, float, float]


class RouteDrive(Protocol):
    """What the pilot asks for commands (:class:`carslam.sim.drives.Drive`)."""

    def command(self, t_s: float, pose: Pose) -> Any: ...

    def finished(self, t_s: float) -> bool: ...


class ScriptedPilot:
    """See the module docstring."""

    def __init__(
        self,
        pub: str,
        router: str,
        drive: RouteDrive,
        state: Callable[[], tuple[float, Pose]],
        duration_s: float,
        *,
        period_s: float = PILOT_PERIOD_S,
    ) -> None:
        self.pub, self.router = pub, router
        self.drive = drive
        self.state = state
        self.duration_s = duration_s
        self.period_s = period_s
        self.stop = threading.Event()
        self.done = threading.Event()
        self.commands = 0
        self.rearms = 0
        self._rearmed_at = -1
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, name="pilot", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        from carslam.transport.client import StreamClient

        try:
            with StreamClient(self.pub, self.router) as client:
                t0, _ = self.state()
                next_s = time.monotonic()
                while not self.stop.is_set():
                    t_now, pose = self.state()
                    t = t_now - t0
                    if t >= self.duration_s or self.drive.finished(t):
                        break
                    cmd = self.drive.command(t, pose)
                    enable = bool(cmd.enable) and not self._rearm_asked(client)
                    client.send_command(
                        throttle_pct=int(cmd.throttle_pct) if enable else 0,
                        steering_pct=int(cmd.steering_pct) if enable else 0,
                        enable=enable,
                    )
                    self.commands += 1
                    next_s += self.period_s
                    while (wait := next_s - time.monotonic()) > 0:
                        client.poll(wait)
                for _ in range(5):  # stand: enable 0 (the deadman would do it in 250 ms)
                    client.send_command(enable=False)
                    client.poll(0.02)
        except BaseException as exc:  # reported by the thread that started the pilot
            self.errors.append(exc)
        finally:
            self.done.set()

    def _rearm_asked(self, client: Any) -> bool:
        """The daemon wants enable 0 then 1 (after an STM32 restart or its deadman)."""
        diag = client.diag
        if diag is None or diag.seq == self._rearmed_at:
            return False
        teleop = diag.data.get("teleop", {})
        if teleop.get("rearm_required"):
            self._rearmed_at = diag.seq
            self.rearms += 1
            return True
        return False
