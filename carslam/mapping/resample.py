"""Particle weights in log space, the effective sample size and low-variance resampling.

Selective resampling (Grisetti et al. 2007, section IV-B; Doucet 1998): the filter resamples
only when the effective number of particles ``Neff = 1 / sum(w_i^2)`` of the normalised weights
drops below ``resample_threshold * N``.  Resampling is low-variance (systematic): one uniform
draw ``u0`` and ``N'`` equally spaced pointers into the cumulative weights, so particle ``i``
gets ``floor(N' w_i)`` or ``ceil(N' w_i)`` copies (Thrun, Burgard, Fox, "Probabilistic
Robotics", table 4.4).  ``N'`` may differ from ``N``: that is how the CPU budget changes the
particle count.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from carslam.mapping import kernels

FloatArray = npt.NDArray[np.float64]


def normalized(log_weights: FloatArray) -> FloatArray:
    """Weights from log weights, normalised to sum 1 (stable for any offset)."""
    lw = np.asarray(log_weights, dtype=np.float64)
    if lw.size == 0:
        raise ValueError("no weights")
    top = np.max(lw)
    if not np.isfinite(top):
        return np.full(lw.shape, 1.0 / lw.size)
    w = np.exp(lw - top)
    return w / w.sum()


def neff(weights: FloatArray) -> float:
    """Effective sample size of normalised weights."""
    return float(1.0 / np.sum(np.square(weights)))


def low_variance(
    weights: FloatArray, n_out: int, rng: np.random.Generator
) -> npt.NDArray[np.int64]:
    """``n_out`` ancestor indices drawn by low-variance resampling from normalised weights."""
    if n_out < 1:
        raise ValueError(f"n_out must be at least 1, got {n_out}")
    w = np.ascontiguousarray(weights, dtype=np.float64)
    return kernels.low_variance_indices(w, int(n_out), float(rng.random()))
