"""numba kernels against their pure-Python twins, on random inputs and edge cases."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from carslam.sim import kernels


def _cast(fn: Any, ox: Any, oy: Any, ang: Any, walls: Any) -> tuple[np.ndarray, np.ndarray]:
    r = np.empty(ang.size)
    w = np.empty(ang.size, dtype=np.int64)
    fn(ox, oy, ang, walls, r, w)
    return r, w


def test_cast_rays_matches_twin_on_random_scenes() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        walls = rng.uniform(-5, 5, (rng.integers(1, 30), 4))
        n = int(rng.integers(1, 50))
        ox, oy = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)
        ang = rng.uniform(-10, 10, n)
        r1, w1 = _cast(kernels.cast_rays, ox, oy, ang, walls)
        r2, w2 = _cast(kernels.cast_rays_py, ox, oy, ang, walls)
        np.testing.assert_array_equal(w1, w2)
        np.testing.assert_allclose(r1, r2, rtol=1e-12, atol=0)


def test_cast_rays_box_is_analytic() -> None:
    walls = np.array([[0, 0, 4, 0], [4, 0, 4, 3], [4, 3, 0, 3], [0, 3, 0, 0]], dtype=float)
    ang = np.linspace(0, 2 * math.pi, 360, endpoint=False)
    ox, oy = np.full(360, 1.0), np.full(360, 1.0)
    r, w = _cast(kernels.cast_rays, ox, oy, ang, walls)
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (4 - 1) / c, np.where(c < 0, -1 / c, np.inf))
        ty = np.where(s > 0, (3 - 1) / s, np.where(s < 0, -1 / s, np.inf))
    np.testing.assert_allclose(r, np.minimum(tx, ty), rtol=1e-12)
    assert w[0] == 1 and w[90] == 2 and w[180] == 3 and w[270] == 0


def test_cast_rays_edge_cases() -> None:
    walls = np.array([[1.0, -1.0, 1.0, 1.0]])
    one = np.zeros(1)
    # parallel to the wall: no hit
    r, w = _cast(kernels.cast_rays, one, one, np.array([math.pi / 2]), walls)
    assert math.isinf(r[0]) and w[0] == -1
    # pointing away: no hit
    r, w = _cast(kernels.cast_rays, one, one, np.array([math.pi]), walls)
    assert math.isinf(r[0]) and w[0] == -1
    # exactly at the wall's end point: a hit
    r, w = _cast(kernels.cast_rays, one, one, np.array([math.pi / 4]), walls)
    assert r[0] == pytest.approx(math.sqrt(2)) and w[0] == 0
    # no rays, no walls
    r, w = _cast(kernels.cast_rays, np.zeros(0), np.zeros(0), np.zeros(0), walls)
    assert r.size == 0
    r, w = _cast(kernels.cast_rays, one, one, one, np.zeros((0, 4)))
    assert math.isinf(r[0]) and w[0] == -1


def _brute_segment_distance(a: Any, b: Any, c: Any, d: Any) -> float:
    s = np.linspace(0, 1, 301)
    p = a[None, :] + s[:, None] * (b - a)[None, :]
    q = c[None, :] + s[:, None] * (d - c)[None, :]
    return float(np.min(np.hypot(*(p[:, None, :] - q[None, :, :]).transpose(2, 0, 1))))


def test_segment_distance_against_brute_force() -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        a, b, c, d = (rng.uniform(-2, 2, 2) for _ in range(4))
        exact = kernels.segment_distance_py(*a, *b, *c, *d)
        jit = kernels.segment_distance(*a, *b, *c, *d)
        assert jit == pytest.approx(exact, abs=1e-12)
        assert exact <= _brute_segment_distance(a, b, c, d) + 1e-12
        assert exact == pytest.approx(_brute_segment_distance(a, b, c, d), abs=0.02)


def test_body_clearance_matches_twin() -> None:
    rng = np.random.default_rng(3)
    walls = rng.uniform(0, 5, (25, 4))
    for _ in range(30):
        x, y, yaw = rng.uniform(0, 5), rng.uniform(0, 5), rng.uniform(-4, 4)
        a = kernels.body_clearance(x, y, yaw, walls, 0.06, 0.34)
        b = kernels.body_clearance_py(x, y, yaw, walls, 0.06, 0.34)
        assert a == pytest.approx(b, abs=1e-12)


@pytest.mark.parametrize("tau", [0.0, 0.12, 0.35])
def test_integrate_matches_twin(tau: float) -> None:
    rng = np.random.default_rng(4)
    walls = np.array([[0, 0, 10, 0], [10, 0, 10, 10], [10, 10, 0, 10], [0, 10, 0, 0]], float)
    body = np.array([0.06, 0.34, 0.095])
    for _ in range(10):
        s1 = np.array([rng.uniform(3, 7), rng.uniform(3, 7), rng.uniform(-3, 3), 0, 0, 0, 0, 0])
        s2 = s1.copy()
        h1, h2 = np.zeros((64, kernels.N_HIST)), np.zeros((64, kernels.N_HIST))
        v, d = rng.uniform(-2, 2), rng.uniform(-0.7, 0.7)
        n = int(rng.integers(1, 800))
        slip = rng.uniform(0, 0.2)
        args = (v, d, tau, tau, n, 0.001, 0.26, 0.08, slip, walls, body)
        r1 = kernels.integrate(s1, *args, h1, 5)
        r2 = kernels.integrate_py(s2, *args, h2, 5)
        assert r1 == r2
        np.testing.assert_allclose(s1, s2, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(h1, h2, rtol=1e-10, atol=1e-12)


def test_integrate_refuses_steps_into_a_wall() -> None:
    walls = np.array([[2.0, -5.0, 2.0, 5.0]])
    body = np.array([0.06, 0.34, 0.095])
    state = np.zeros(kernels.N_STATE)
    hist = np.zeros((16, kernels.N_HIST))
    refused = kernels.integrate(
        state, 1.0, 0.0, 0.0, 0.0, 5000, 0.001, 0.26, 0.08, 0.0, walls, body, hist, 0
    )
    assert refused > 0
    # the nose stops short of the wall by at most one step
    front = state[kernels.X] + 0.34
    assert 2.0 - 0.095 - 0.002 <= front < 2.0 - 0.095 + 1e-9
    assert state[kernels.V] == 0.0


def _geometry(fn: Any, hist: Any, k_now: int, t: Any, bins: Any, walls: Any) -> tuple[Any, ...]:
    m = bins.size
    poses, ranges, inc = np.zeros((m, 3)), np.zeros(m), np.zeros(m)
    mount = np.array([0.1, 0.02, 0.05])
    fn(hist, k_now, 0.001, t, bins, 360, mount, 0.01, walls, poses, ranges, inc)
    return poses, ranges, inc


def test_lidar_geometry_matches_twin_and_interpolates() -> None:
    rng = np.random.default_rng(6)
    walls = np.vstack([rng.uniform(-6, 6, (30, 4)), [[-8, -8, 8, -8], [8, -8, 8, 8]]])
    hist = np.zeros((64, kernels.N_HIST))
    hist[:, 0] = np.linspace(0, 0.63, 64)  # x = 0.01 m per step
    hist[:, 2] = np.linspace(0, 1.26, 64)
    for _ in range(10):
        m = int(rng.integers(1, 40))
        t = np.sort(rng.uniform(-0.01, 0.063, m))
        bins = rng.integers(0, 360, m)
        a = _geometry(kernels.lidar_geometry, hist, 63, t, bins, walls)
        b = _geometry(kernels.lidar_geometry_py, hist, 63, t, bins, walls)
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
        expected_x = np.clip(t / 0.001, 0, 63) * 0.01
        np.testing.assert_allclose(a[0][:, 0], expected_x, atol=1e-9)
        assert np.all((a[2] >= 0) & (a[2] <= 90))


def test_lidar_geometry_incidence_on_a_known_wall() -> None:
    walls = np.array([[2.0, -10.0, 2.0, 10.0]])
    hist = np.zeros((4, kernels.N_HIST))
    poses, ranges, inc = np.zeros((3, 3)), np.zeros(3), np.zeros(3)
    bins = np.array([0, 30, 90])  # 0, 30 and 90 degrees from the wall's normal
    kernels.lidar_geometry(
        hist, 0, 0.001, np.zeros(3), bins, 360, np.zeros(3), 0.0, walls, poses, ranges, inc
    )
    assert ranges[0] == pytest.approx(2.0) and ranges[1] == pytest.approx(
        2.0 / math.cos(math.pi / 6)
    )
    assert inc[0] == pytest.approx(0.0, abs=1e-6) and inc[1] == pytest.approx(30.0)
    assert math.isinf(ranges[2]) and inc[2] == 0.0


def _readout(fn: Any, true: Any, z: Any, u: Any, p: Any, bias: float) -> tuple[Any, int]:
    out = np.zeros(true.size, dtype=np.uint16)
    n = fn(true, z, u, p, bias, 0.01, 0.15, 12.0, out)
    return out, int(n)


def test_lidar_readout_matches_twin_and_edges() -> None:
    rng = np.random.default_rng(7)
    for _ in range(10):
        m = int(rng.integers(1, 400))
        true = rng.uniform(0.0, 14.0, m)
        true[rng.random(m) < 0.1] = np.inf
        z, u, p = rng.standard_normal(m), rng.random(m), rng.uniform(0, 1.2, m)
        bias = float(rng.uniform(-0.1, 0.1))
        a, na = _readout(kernels.lidar_readout, true, z, u, p, bias)
        b, nb = _readout(kernels.lidar_readout_py, true, z, u, p, bias)
        np.testing.assert_array_equal(a, b)
        assert na == nb
    true = np.array([0.149, 0.15, 5.0, 12.0, 12.001, np.inf, 3.0, 3.0])
    u = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.5])
    p = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 2.0])  # bin 6, 7: missed
    out, n = _readout(kernels.lidar_readout, true, np.zeros(8), u, p, 0.0)
    assert out.tolist() == [0, 150, 5000, 12000, 0, 0, 0, 0]
    assert n == 2
