"""Keyboard teleop: rate while held, one stop on release, estop, toggles."""

from __future__ import annotations

import itertools

import pytest

from carslam.viewer.teleop import ESTOP_REPEATS, KeyboardTeleop


def _run(t: KeyboardTeleop, start_s: float, end_s: float, dt_s: float = 0.01) -> list[dict]:
    out = []
    now = start_s
    while now < end_s - 1e-9:
        f = t.tick(now)
        if f is not None:
            out.append({**f, "t": now})
        now += dt_s
    return out


def test_held_key_sends_at_least_20_hz_and_release_stops() -> None:
    t = KeyboardTeleop(max_throttle_pct=40)
    assert _run(t, 0.0, 1.0) == []  # nothing held: silence (the deadman keeps the car still)
    t.press("up")
    sent = _run(t, 1.0, 2.0)
    assert len(sent) >= 20
    gaps = [b["t"] - a["t"] for a, b in itertools.pairwise(sent)]
    assert max(gaps) <= 0.05 + 1e-9
    assert all(f["throttle_pct"] == 40 and f["steering_pct"] == 0 for f in sent)
    t.release("up")
    after = _run(t, 2.0, 3.0)
    assert len(after) == 1 and after[0]["throttle_pct"] == 0 and after[0]["steering_pct"] == 0


def test_keys_combine_and_cancel() -> None:
    t = KeyboardTeleop(max_throttle_pct=30, max_steering_pct=80)
    t.press("w")
    t.press("a")
    assert t.drive() == (30, 80)  # forward, steering left is positive
    t.press("d")
    assert t.drive() == (30, 0)
    t.press("down")
    assert t.drive() == (0, 0)
    t.release("w")
    t.release("a")
    assert t.drive() == (-30, -80)
    f = t.fields()
    assert f["indicator_right"] and not f["indicator_left"] and f["brake_light"]


def test_focus_loss_releases_everything() -> None:
    t = KeyboardTeleop()
    t.press("left")
    assert t.tick(0.0) is not None
    t.release_all()
    f = t.tick(0.001)
    assert f is not None and f["steering_pct"] == 0
    assert _run(t, 0.1, 1.0) == []


def test_estop_repeats_then_disables_and_enable_toggles() -> None:
    t = KeyboardTeleop()
    t.press("e")
    f = t.tick(0.0)
    assert f is not None and f["enable"] and not f["estop"]
    t.press("up")
    t.press(" ")
    sent = _run(t, 0.1, 1.0)
    estops = [f for f in sent if f["estop"]]
    assert len(estops) == ESTOP_REPEATS
    assert all(f["throttle_pct"] == 0 and not f["enable"] for f in estops)
    assert not any(f["enable"] for f in sent)  # still disabled while up is held
    t.press("e")
    f = t.tick(1.0)
    assert f is not None and f["enable"] and f["throttle_pct"] == 30


def test_aux_toggles_send_immediately() -> None:
    t = KeyboardTeleop()
    for key, field, value in (("l", "headlights", True), ("h", "hazard", True), ("b", "buzzer", 2)):
        t.press(key)
        f = t.tick(0.0)
        assert f is not None and f[field] == value
        assert t.tick(0.001) is None  # a single command, nothing held
    t.press("unknown-key")
    assert t.tick(1.0) is None


def test_limits_validated() -> None:
    with pytest.raises(ValueError, match="max_throttle_pct"):
        KeyboardTeleop(max_throttle_pct=150)


def test_x_toggles_the_explorer_and_sends_no_teleop_command() -> None:
    t = KeyboardTeleop()
    assert t.explore_action("idle") is None  # x not pressed
    t.press("x")
    assert _run(t, 0.0, 0.5) == []  # no teleop command (it would pause the explorer)
    assert t.explore_action("idle") == "start"
    assert t.explore_action("idle") is None  # once per press
    for state, action in (("exploring", "pause"), ("returning", "pause"), ("starting", "pause"),
                          ("paused", "start"), ("stopped", "start"), (None, "start")):  # fmt: skip
        t.press("x")
        assert t.explore_action(state) == action, state
