"""Keyboard teleop for the viewer: held keys -> TeleopCommand fields, at a steady rate.

Keys (matplotlib key names): arrows or WASD drive (up/w forward, down/s reverse, left/a steer
left, right/d steer right; opposite keys cancel), ``space`` emergency stop, ``e`` toggles
enable, ``l`` headlights, ``h`` hazard lights, ``b`` buzzer (beep / off), ``x`` toggles the
daemon's explorer (start, or pause while it explores: :meth:`KeyboardTeleop.explore_action`;
it sends no teleop command, and any drive key afterwards pauses the explorer -- a human wins).

Safety model: commands are sent only while a drive key is held, every ``send_period_s``
(default 40 ms = 25 Hz, above the 20 Hz the daemon expects).  Releasing the last key sends one
stop command and then nothing, so the daemon's 250 ms deadman trips; the same happens when the
window loses focus (:meth:`KeyboardTeleop.release_all`) or closes.  ``space`` sends
``estop`` (repeated for a few periods) and clears enable; the protocol's FAILSAFE is left by
``e`` (enable 0 -> 1).  The class is pure (no window, no socket), so the tests drive it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: key -> (throttle sign, steering sign); steering positive = left (docs/protocol.md)
DRIVE_KEYS: dict[str, tuple[int, int]] = {
    "up": (1, 0),
    "w": (1, 0),
    "down": (-1, 0),
    "s": (-1, 0),
    "left": (0, 1),
    "a": (0, 1),
    "right": (0, -1),
    "d": (0, -1),
}
#: extra periods an estop is repeated for (a lost message must not lose the stop)
ESTOP_REPEATS = 5

HELP = (
    "arrows/WASD drive  space estop  e enable  l lights  h hazard  b buzzer  x explore"
    "  (release = stop)"
)
#: explorer states in which ``x`` pauses (otherwise it starts)
EXPLORE_ACTIVE = ("exploring", "returning", "starting")


@dataclass
class KeyboardTeleop:
    max_throttle_pct: int = 30
    max_steering_pct: int = 100
    send_period_s: float = 0.04
    enabled: bool = False
    headlights: bool = False
    hazard: bool = False
    buzzer: int = 0

    def __post_init__(self) -> None:
        for name in ("max_throttle_pct", "max_steering_pct"):
            value = getattr(self, name)
            if not 0 <= value <= 100:
                raise ValueError(f"{name} = {value} is outside 0..100")
        self.held: set[str] = set()
        self._estop_left = 0
        self._stop_pending = False
        self._urgent = False
        self._last_send_s = -1e300
        self._explore_pending = False

    # ------------------------------------------------------------------ events

    def press(self, key: str | None) -> None:
        k = (key or "").lower()
        if k in DRIVE_KEYS:
            self.held.add(k)
            self._urgent = self._urgent or len(self.held) == 1
        elif k in (" ", "space"):
            self.enabled = False
            self._estop_left = ESTOP_REPEATS
            self._urgent = True
        elif k == "e":
            self.enabled = not self.enabled
            self._estop_left = 0
            self._urgent = True
        elif k == "l":
            self.headlights = not self.headlights
            self._urgent = True
        elif k == "h":
            self.hazard = not self.hazard
            self._urgent = True
        elif k == "b":
            self.buzzer = 0 if self.buzzer else 2
            self._urgent = True
        elif k == "x":
            self._explore_pending = True

    def explore_action(self, state: str | None) -> str | None:
        """After ``x``: the explore request to send for the explorer's known ``state`` (pause
        while it explores, else start), once; None when ``x`` was not pressed."""
        if not self._explore_pending:
            return None
        self._explore_pending = False
        return "pause" if state in EXPLORE_ACTIVE else "start"

    def release(self, key: str | None) -> None:
        k = (key or "").lower()
        if k in self.held:
            self.held.discard(k)
            if not self.held:
                self._stop_pending = True

    def release_all(self) -> None:
        """Focus lost or window closing: behave as if every key was released."""
        if self.held:
            self.held.clear()
            self._stop_pending = True

    # ------------------------------------------------------------------ output

    def drive(self) -> tuple[int, int]:
        """(throttle_pct, steering_pct) of the keys held now."""
        t = sum(DRIVE_KEYS[k][0] for k in self.held)
        s = sum(DRIVE_KEYS[k][1] for k in self.held)
        t = max(-1, min(1, t))
        s = max(-1, min(1, s))
        return t * self.max_throttle_pct, s * self.max_steering_pct

    def fields(self) -> dict[str, Any]:
        throttle, steering = self.drive()
        estop = self._estop_left > 0
        return {
            "throttle_pct": 0 if estop else throttle,
            "steering_pct": 0 if estop else steering,
            "enable": self.enabled and not estop,
            "estop": estop,
            "headlights": self.headlights,
            "brake_light": throttle <= 0,
            "indicator_left": steering > 0 and not self.hazard,
            "indicator_right": steering < 0 and not self.hazard,
            "hazard": self.hazard,
            "buzzer": self.buzzer,
        }

    def tick(self, now_s: float) -> dict[str, Any] | None:
        """Fields of the command to send now, or None (nothing due / nothing held)."""
        due = now_s - self._last_send_s >= self.send_period_s * 0.95
        active = bool(self.held) or self._estop_left > 0
        if not (self._urgent or self._stop_pending or (active and due)):
            return None
        out = self.fields()
        self._urgent = False
        self._stop_pending = False
        if self._estop_left > 0:
            self._estop_left -= 1
        self._last_send_s = now_s
        return out

    def status(self) -> str:
        throttle, steering = self.drive()
        flags = [
            "ENABLED" if self.enabled else "disabled",
            "ESTOP" if self._estop_left else "",
            "lights" if self.headlights else "",
            "hazard" if self.hazard else "",
            "buzzer" if self.buzzer else "",
        ]
        return f"teleop {' '.join(f for f in flags if f)}  thr {throttle:+d}%  steer {steering:+d}%"
