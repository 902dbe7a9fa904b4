"""TickClock: wrap, jitter, bursts, gaps and STM32 restarts."""

from __future__ import annotations

import numpy as np
import pytest

from carslam.sensor.can_source import TickClock


def _ticks(t_stm_s: np.ndarray) -> np.ndarray:
    return np.floor(t_stm_s * 1000.0).astype(np.int64) % 2048


def test_unwraps_across_many_wraps_with_jitter() -> None:
    rng = np.random.default_rng(1)
    clock = TickClock(window_s=5.0)
    t_stm = np.arange(0, 30.0, 0.01)
    offset = 1000.0  # host clock = STM32 clock + 1000 s + latency
    latency = 0.0005 + rng.exponential(0.002, t_stm.size)
    host_rx = t_stm + offset + latency
    out = [clock.observe(int(k), float(h)) for k, h in zip(_ticks(t_stm), host_rx)]
    stm = np.array([o.stm_s for o in out])
    host = np.array([o.host_s for o in out])
    # unwrapped STM32 time is exact to the millisecond floor, across ~14 wraps
    assert np.all(np.diff(stm) > 0)
    np.testing.assert_allclose(stm - stm[0], np.floor(t_stm * 1000) / 1000, atol=1e-9)
    # host times track the truth within the minimum latency + tick quantisation after warm-up
    err = host - (np.floor(t_stm * 1000) / 1000 + offset)
    assert np.all(np.abs(err[200:]) < 0.002)
    assert clock.resyncs == 0 and len({o.epoch for o in out}) == 1


def test_burst_does_not_move_the_estimate() -> None:
    clock = TickClock(window_s=2.0, resync_s=0.25, resync_hold_s=0.5)
    t_stm = np.arange(0, 4.0, 0.01)
    host = t_stm + 5.0 + 0.001
    # frames 200..219 are held for 150 ms and then delivered in a burst
    host_rx = host.copy()
    host_rx[200:220] = host[220] + 0.15
    res = [clock.observe(int(k), float(h)) for k, h in zip(_ticks(t_stm), host_rx)]
    err = np.array([r.host_s for r in res]) - (np.floor(t_stm * 1000) / 1000 + 5.0)
    assert np.max(np.abs(err)) < 0.002
    assert clock.resyncs == 0


def test_long_gap_keeps_the_wrap_count() -> None:
    clock = TickClock()
    clock.observe(100, 10.100)
    clock.observe(110, 10.110)
    # 7.3 s of silence (more than three wraps): tick 7410 % 2048 = 1266
    tt = clock.observe(7410 % 2048, 17.410)
    assert tt.stm_s == pytest.approx(7.410)
    assert tt.host_s == pytest.approx(17.410)


def test_restart_detected_early_frame_resyncs_at_once() -> None:
    clock = TickClock(resync_s=0.25)
    for i in range(150):  # 1.5 s, tick 0..1490 ms
        clock.observe((i * 10) % 2048, 100.0 + i * 0.01)
    epoch = clock.epoch
    # STM32 restarted at host 101.5: tick 0 unwraps to 2.048 s, ~0.55 s before it was sent
    tt = clock.observe(0, 101.5)
    assert clock.resyncs == 1 and tt.epoch == epoch + 1
    assert tt.host_s == pytest.approx(101.5)
    tt2 = clock.observe(10, 101.51)
    assert tt2.host_s == pytest.approx(101.51) and tt2.epoch == tt.epoch


def test_restart_that_looks_late_resyncs_after_hold() -> None:
    clock = TickClock(resync_s=0.1, resync_hold_s=0.3)
    for i in range(200):
        clock.observe((i * 10) % 2048, 50.0 + i * 0.01)
    # restart whose new ticks look 0.5 s late: (2000 - 1500) ms
    hosts = 52.0 + np.arange(50) * 0.01
    ticks = (1500 + np.arange(50) * 10) % 2048
    res = [clock.observe(int(k), float(h)) for k, h in zip(ticks, hosts)]
    assert clock.resyncs == 1
    # after the resync the host times are right again
    assert res[-1].host_s == pytest.approx(hosts[-1], abs=1e-9)


def test_explicit_reset_starts_new_epoch() -> None:
    clock = TickClock()
    a = clock.observe(5, 1.0)
    clock.reset()
    assert not clock.synced
    b = clock.observe(1000, 1.5)
    assert b.epoch == a.epoch + 1 and b.host_s == pytest.approx(1.5)
    assert clock.resets == 1


def test_convert_does_not_refine() -> None:
    clock = TickClock()
    clock.observe(0, 10.0)
    off = clock.offset_s
    tt = clock.convert(0, 10.2)  # a late frame carrying tick 0
    assert tt.host_s == pytest.approx(10.0)
    assert clock.offset_s == off
