"""The one place that sets numba's flags.

Every kernel is declared with :func:`kernel`: ``cache=True`` (a restart does not recompile;
``NUMBA_CACHE_DIR`` chooses where), ``nogil=True`` (multi-core = kernels on threads) and the
numpy error model.  ``parallel=True`` is never used: numba does not support it on 32-bit ARM, the
car's i.MX6.  Kernels must stay compatible with numba 0.56 / numpy 1.24 (Debian bookworm).

With ``NUMBA_DISABLE_JIT=1`` the decorated functions run as plain Python, which is how coverage
and the pure-Python twins are exercised.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

F = TypeVar("F", bound=Callable[..., Any])

JIT_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}


def kernel(func: F) -> F:
    """Compile ``func`` with carslam's numba flags."""
    return numba.njit(**JIT_OPTIONS)(func)  # type: ignore[no-any-return,unused-ignore]
