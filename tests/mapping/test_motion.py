"""GMapping's odometry motion model: sample statistics against the model, SE(2) algebra."""

from __future__ import annotations

import numpy as np
import pytest

from carslam.mapping.motion import MotionModel, fraction
from carslam.transform import between, compose, wrap


def test_compose_between_roundtrip() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(-5, 5, (50, 3))
    b = rng.uniform(-5, 5, (50, 3))
    np.testing.assert_allclose(compose(a, between(a, b))[:, :2], b[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap(compose(a, between(a, b))[:, 2] - b[:, 2]), 0.0, atol=1e-12)


def test_fraction_is_the_screw_interpolation() -> None:
    rng = np.random.default_rng(3)
    for t in [*rng.uniform(-3, 3, (20, 3)), np.array([2.0, -1.0, 0.0]), np.array([0, 0, 1.0])]:
        np.testing.assert_allclose(fraction(t, 1.0), t, atol=1e-12)
        np.testing.assert_allclose(fraction(t, 0.0), 0.0, atol=1e-12)
        # two halves make the whole; a third thrice too
        np.testing.assert_allclose(compose(fraction(t, 0.5), fraction(t, 0.5)), t, atol=1e-9)
        third = fraction(t, 1 / 3)
        np.testing.assert_allclose(compose(third, compose(third, third)), t, atol=1e-9)
    # a rotation about a centre far away moves a nearby point along the arc, a part at a time
    t = compose(np.array([100.0, 0.0, 0.0]), compose(np.array([0, 0, 0.01]), [-100.0, 0, 0]))
    step = compose(fraction(t, 0.1), np.zeros(3))
    assert np.hypot(*step[:2]) == pytest.approx(0.1 * 100.0 * 0.01, rel=1e-3)


def test_sigmas_are_gmapping_formula() -> None:
    m = MotionModel(srr=0.1, srt=0.2, str_=0.3, stt=0.4)
    s = m.sigmas(np.array([0.5, -0.2, 0.1]))
    assert s[0] == pytest.approx(0.1 * 0.5 + 0.3 * 0.1 + 0.03 * 0.2)
    assert s[1] == pytest.approx(0.1 * 0.2 + 0.3 * 0.1 + 0.03 * 0.5)
    assert s[2] == pytest.approx(0.4 * 0.1 + 0.2 * np.hypot(0.5, 0.2))
    np.testing.assert_array_equal(m.sigmas(np.zeros(3)), 0.0)


@pytest.mark.parametrize("delta", [(0.3, 0.0, 0.05), (0.0, 0.0, 0.4), (0.2, 0.1, -0.2)])
def test_sample_mean_and_covariance_match_model(delta: tuple[float, float, float]) -> None:
    m = MotionModel(srr=0.1, srt=0.2, str_=0.1, stt=0.2)
    rng = np.random.default_rng(42)
    n = 40000
    start = np.array([1.0, -2.0, 0.7])
    d = np.array(delta)
    samples = m.sample(np.tile(start, (n, 1)), d, rng.standard_normal((n, 3)))
    # the increments, back in the start frame, are delta + N(0, diag(sigmas^2))
    inc = between(np.tile(start, (n, 1)), samples)
    sig = m.sigmas(d)
    se = sig / np.sqrt(n)
    np.testing.assert_allclose(inc.mean(axis=0), d, atol=5 * se.max() + 1e-12)
    cov = np.cov(inc.T)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), sig, rtol=0.03)
    off = cov[np.triu_indices(3, 1)]
    assert np.all(np.abs(off) < 0.03 * sig.max() ** 2 + 1e-15)
    # the map-frame covariance of the model equals the sample covariance of the poses
    model_cov = m.covariance(start[2], d, np.zeros(3))
    pose_cov = np.cov(samples.T)
    np.testing.assert_allclose(pose_cov, model_cov, atol=0.05 * sig.max() ** 2)


def test_predict_is_noise_free_mean() -> None:
    m = MotionModel(0.1, 0.2, 0.1, 0.2)
    p = np.array([[0.0, 0.0, np.pi / 2]])
    np.testing.assert_allclose(
        m.predict(p, np.array([1.0, 0.0, 0.0])), [[0.0, 1.0, np.pi / 2]], atol=1e-12
    )


def test_covariance_floor() -> None:
    m = MotionModel(0.1, 0.2, 0.1, 0.2)
    cov = m.covariance(0.0, np.zeros(3), np.array([0.01, 0.01, 0.005]))
    np.testing.assert_allclose(np.diag(cov), [1e-4, 1e-4, 2.5e-5])
