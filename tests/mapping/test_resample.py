"""Selective low-variance resampling keeps the distribution."""

from __future__ import annotations

import numpy as np
import pytest

from carslam.mapping.resample import low_variance, neff, normalized


@pytest.mark.parametrize("n_out", [10, 30, 64])
def test_expected_copies_within_one(n_out: int) -> None:
    rng = np.random.default_rng(n_out)
    for _ in range(30):
        n_in = int(rng.integers(1, 80))
        w = normalized(rng.normal(0.0, 2.0, n_in))
        idx = low_variance(w, n_out, rng)
        assert idx.shape == (n_out,)
        copies = np.bincount(idx, minlength=n_in)
        assert np.all(np.abs(copies - n_out * w) < 1.0 + 1e-9)
        assert np.all(np.diff(idx) >= 0)  # systematic resampling keeps the order


def test_unbiased_over_draws() -> None:
    rng = np.random.default_rng(1)
    w = np.array([0.05, 0.6, 0.1, 0.25])
    counts = np.zeros(4)
    for _ in range(4000):
        counts += np.bincount(low_variance(w, 7, rng), minlength=4)
    np.testing.assert_allclose(counts / counts.sum(), w, atol=0.005)


def test_normalized_is_stable_and_neff() -> None:
    w = normalized(np.array([-1e6, -1e6 + np.log(3.0)]))
    np.testing.assert_allclose(w, [0.25, 0.75])
    assert neff(np.full(8, 1 / 8)) == pytest.approx(8.0)
    assert neff(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0)
    np.testing.assert_allclose(normalized(np.array([-np.inf, -np.inf])), [0.5, 0.5])
    with pytest.raises(ValueError):
        low_variance(w, 0, np.random.default_rng(0))
