"""Drives shared by the calibrate tests (simulated once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.calibrate.helpers import simulate


@pytest.fixture(scope="session")
def short_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """25 s of the small world's tour, reference car (fast tests)."""
    return simulate(tmp_path_factory.mktemp("cal") / "short", "small", seed=21, duration_s=25.0)


@pytest.fixture(scope="session")
def negative_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The full small tour (~103 s) of the reference car: nothing to find."""
    return simulate(tmp_path_factory.mktemp("cal") / "negative", "small", seed=22)
