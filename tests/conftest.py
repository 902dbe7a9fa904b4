"""Shared fixtures.  Data paths come from Path(__file__), never the current directory."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from carslam.datasets import WHERE_TO_GET, dataset_files
from carslam.errors import DatasetMissingError

REPO = Path(__file__).resolve().parents[1]
IN_CI = os.environ.get("CI", "").lower() == "true"


def require_dataset(name: str) -> tuple[Path, Path]:
    """(log, relations) of a real laser log; skip without it, except under CI=true: fail."""
    try:
        return dataset_files(name)
    except DatasetMissingError as exc:
        if IN_CI:
            pytest.fail(f"CI=true but the {name} data set is missing: {exc}")
        pytest.skip(f"{name} data set not found; get {WHERE_TO_GET}")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def intel_dataset() -> tuple[Path, Path]:
    return require_dataset("intel")


@pytest.fixture(scope="session")
def aces_dataset() -> tuple[Path, Path]:
    return require_dataset("aces")
