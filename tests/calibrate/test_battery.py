"""Every catalogue effect on several random drives (slow): the battery the issue asks for.

test_calibrate.py and test_lidar.py draw each effect once; here every one of the 14 effects
is drawn again on ``len(SEEDS)`` more drives, each with its own magnitude (in the range a real
car shows, helpers.draw_effect), world (both 90-150 s tours) and simulator seed, all from
the case's seed: three draws per effect in all.  The workflow is not told which effect is
there; it must name it and no other, recover every parameter within 10 % (a dropout slope
within 25 %) and shrink the gap by at least 80 %.

Cost: one full tour is simulated and calibrated per case (see docs/calibrate.md, "Tests",
for the measured time of the whole battery).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest

from carslam.calibrate.workflow import calibrate
from carslam.sim.effects import EFFECTS
from tests.calibrate.helpers import WORLDS, check_found, draw_effect, simulate

pytestmark = pytest.mark.slow

#: the case seeds (the single draws of test_calibrate.py / test_lidar.py are the first)
SEEDS = (1, 2)


def draw_case(name: str, seed: int) -> tuple[dict[str, float], str, int]:
    """The effect's parameters, the world and the simulator seed of one case."""
    rng = np.random.default_rng([zlib.crc32(name.encode()), seed])
    params = draw_effect(name, rng)
    world = WORLDS[int(rng.integers(len(WORLDS)))]
    return params, world, int(rng.integers(10_000))


def test_the_battery_covers_the_catalogue() -> None:
    assert len(EFFECTS) == 14
    for name in EFFECTS:
        draw_case(name, SEEDS[0])  # every effect has a draw


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", list(EFFECTS))
def test_hidden_effect_battery(name: str, seed: int, tmp_path: Path) -> None:
    params, world, sim_seed = draw_case(name, seed)
    drive = simulate(tmp_path / "drive", world, {name: params}, seed=sim_seed)
    (drive / "truth.csv").unlink()  # a real car has none
    report = calibrate([drive], progress=False).report
    check_found(report, {name: params})


#: negative controls: reference-model drives (nothing hidden) on their own seeds and worlds
NEGATIVE_SEEDS = (101, 102, 103, 104)


@pytest.mark.parametrize("seed", NEGATIVE_SEEDS)
def test_negative_control_battery(seed: int, tmp_path: Path) -> None:
    """The reference model's own noise must not look like an effect, whatever the seed."""
    rng = np.random.default_rng([zlib.crc32(b"negative"), seed])
    world = WORLDS[int(rng.integers(len(WORLDS)))]
    drive = simulate(tmp_path / "drive", world, None, seed=int(rng.integers(10_000)))
    (drive / "truth.csv").unlink()
    r = calibrate([drive], progress=False).report
    assert r["verdict"] == "no_significant_discrepancy", (world, r["effects"], r["unexplained"])
    assert r["effects"] == [] and r["unexplained"] == []
