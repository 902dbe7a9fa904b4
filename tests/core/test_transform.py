"""carslam.transform: the one SE(2) implementation (arrays and plain floats agree)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carslam import transform as tf


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-5.0, 5.0, (n, 3))
    p[:, 2] = rng.uniform(-3 * math.pi, 3 * math.pi, n)
    return p


def test_wrap_range_and_the_atan2_convention() -> None:
    a = np.linspace(-20.0, 20.0, 4001)
    w = tf.wrap(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert tf.wrap_angle(math.pi) == -math.pi  # [-pi, pi)
    assert tf.wrap_angle_atan2(math.pi) == math.pi  # (-pi, pi]: the simulator's heading
    for x in a[::50]:
        assert tf.wrap_angle(float(x)) == float(tf.wrap(x))


def test_between_undoes_compose() -> None:
    a, b = _poses(200, 1), _poses(200, 2)
    back = tf.compose(a, tf.between(a, b))
    assert np.allclose(back[:, :2], b[:, :2], atol=1e-9)
    assert np.allclose(tf.wrap(back[:, 2] - b[:, 2]), 0.0, atol=1e-9)
    ident = tf.compose(a, tf.invert(a))
    assert np.allclose(ident, 0.0, atol=1e-9)


def test_plain_float_versions_match_the_array_ones() -> None:
    a, b = _poses(100, 3), _poses(100, 4)
    comp, betw = tf.compose(a, b), tf.between(a, b)
    for i in range(len(a)):
        pa, pb = tuple(map(float, a[i])), tuple(map(float, b[i]))
        assert tf.compose_pose(pa, pb) == pytest.approx(tuple(comp[i]), abs=1e-12)  # type: ignore[arg-type]
        assert tf.between_pose(pa, pb) == pytest.approx(tuple(betw[i]), abs=1e-12)  # type: ignore[arg-type]


def test_compose_example() -> None:
    # one metre ahead of a robot at (1, 2) facing +y is (1, 3)
    out = tf.compose(np.array([1.0, 2.0, math.pi / 2]), np.array([1.0, 0.0, math.pi]))
    assert out == pytest.approx([1.0, 3.0, -math.pi / 2])


def test_interpolate_ends_and_shorter_arc() -> None:
    a, b = np.array([0.0, 0.0, 3.0]), np.array([2.0, -2.0, -3.0])
    assert tf.interpolate(a, b, 0.0) == pytest.approx(a)
    end = tf.interpolate(a, b, 1.0)
    assert end[:2] == pytest.approx(b[:2]) and tf.wrap(end[2] - b[2]) == pytest.approx(0.0)
    mid = tf.interpolate(a, b, 0.5)
    assert mid[:2] == pytest.approx([1.0, -1.0])
    assert abs(abs(mid[2]) - math.pi) < 1e-9  # through +-pi, not through 0
    many = tf.interpolate(a, b, np.array([0.25, 0.5]))
    assert many.shape == (2, 3)
    for f, row in zip((0.25, 0.5), many, strict=True):
        scalar = tf.interpolate_pose((0.0, 0.0, 3.0), (2.0, -2.0, -3.0), f)
        assert scalar == pytest.approx(tuple(row))  # type: ignore[arg-type]
