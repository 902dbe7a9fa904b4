"""Fixtures of the Foxglove tests: simulator drives (clean and damaged) and their SLAM output.

The Foxglove extra is part of ``dev``: under CI=true a missing SDK fails instead of skipping.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

IN_CI = os.environ.get("CI", "").lower() == "true"
SIM_S = 10.0
#: faults of the damaged drive (firmware_protocol.faults spec)
FAULTS = "drop=0.02,crc=0.02,dup=0.01,dlc=0.01,unknown=0.01"


EXTRA_MODULES = ("foxglove", "mcap", "websockets", "google.protobuf")


def require_extra() -> None:
    """At a test module's import: skip it without the extra and the readers (``.[dev]``),
    except under CI=true, where that fails."""
    for module in EXTRA_MODULES:
        try:
            __import__(module)
        except ImportError as exc:
            if IN_CI:
                pytest.fail(f"CI=true but {module} is missing (pip install -e '.[dev]'): {exc}")
            pytest.skip(f"{module} not installed: pip install -e '.[dev]'", allow_module_level=True)


def small_config(tmp: Path) -> Path:
    f = tmp / "slam.toml"
    f.write_text("[slam]\nparticles = 8\nparticles_min = 2\nparticles_max = 16\n")
    return f


def simulate(out: Path, *, seconds: float = SIM_S, faults: str | None = None) -> dict[str, object]:
    from carslam.sim.drives import load_drive
    from carslam.sim.model import CarModel
    from carslam.sim.runner import run_offline
    from carslam.sim.world import load_world

    model = CarModel()
    result = run_offline(
        load_world("small"),
        model,
        load_drive("small", model.car),
        seed=3,
        duration_s=seconds,
        out_dir=out,
        faults=faults,
        progress=False,
    )
    return {"frames": result.frames, "meta": result.meta}


@pytest.fixture(scope="session")
def sim_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fox-drive") / "drive"
    simulate(out)
    return out


@pytest.fixture(scope="session")
def sim_map(sim_drive: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from carslam.cli import main

    tmp = tmp_path_factory.mktemp("fox-map")
    out = tmp / "map"
    cfg = small_config(tmp)
    assert (
        main(["map", str(sim_drive), "--out", str(out), "--config", str(cfg), "--no-progress"]) == 0
    )
    return out
