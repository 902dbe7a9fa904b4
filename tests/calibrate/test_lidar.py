"""The lidar signals and fitters (carslam.calibrate.lidar).

Fast tests: the dropout regression on synthetic misses and the error function.  Slow tests
(@slow, each localises a simulated drive): the exact re-parametrisation of a reference, the
reference model's own noise on a short drive (no lidar signal may show a gap), one simulated
drive (90-150 s) per lidar effect at a random magnitude in the range a real car shows, through
the whole workflow; a range *scale* (outside the catalogue) that must not be named; negative
controls over several seeds.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from carslam.calibrate import fitters, lidar
from carslam.calibrate.drive import load_drive
from carslam.calibrate.reference import LidarParams, dead_reckoning, localise, reparametrise
from carslam.sim.model import CarModel
from tests.calibrate.helpers import draw_effect, rel_error, simulate

fitters.load_plugins()

LIDAR_EFFECTS = (
    "lidar_yaw_offset",
    "lidar_range_bias",
    "lidar_latency",
    "motion_skew",
    "lidar_incidence_dropout",
    "lidar_range_dropout",
)


# ---------------------------------------------------------------------------------------------
# fast


def _synthetic_cells(
    rng: np.random.Generator, terms: dict[str, tuple[float, float]], n_per_cell: int = 600
) -> lidar.MissCells:
    inc = np.repeat(np.arange(0.5, 85.0, 2.0), 25)
    r = np.tile(np.linspace(0.3, 11.0, 25), inc.size // 25)
    cells = lidar.MissCells(
        n=np.full(inc.size, float(n_per_cell)),
        k=np.zeros(inc.size),
        inc=inc,
        r=r,
        p_valid=np.ones(inc.size),
    )
    q = np.full(inc.size, 0.01)
    for kind, (t, s) in terms.items():
        q = q + lidar._term(cells, kind, t, s)
    cells.k = rng.binomial(n_per_cell, np.minimum(1.0, q)).astype(np.float64)
    return cells


@pytest.mark.slow
@pytest.mark.parametrize(
    ("kind", "threshold", "slope"),
    [("lidar_incidence_dropout", 42.0, 0.7), ("lidar_range_dropout", 4.0, 0.6)],
)
def test_dropout_regression_recovers_its_kind_and_not_the_other(
    kind: str, threshold: float, slope: float
) -> None:
    rng = np.random.default_rng(3)
    cells = _synthetic_cells(rng, {kind: (threshold, slope)})
    t, s, f_single = lidar.fit_dropout(cells, 0.01, kind, {})
    assert abs(t - threshold) < 0.05 * threshold
    assert abs(s - slope) < 0.1 * slope
    # regressed jointly: the other kind's slope is near zero
    ctx: Any = type("C", (), {"cache": {}})()
    joint = lidar.joint_dropout(ctx, cells, 0.01)
    other = next(k for k in lidar.DROPOUT_KINDS if k != kind)
    assert joint[kind][1] == pytest.approx(slope, rel=0.1)
    # the other kind, fitted on top, explains nothing more (log-likelihood gain below the
    # workflow's threshold) and the other kind alone explains clearly less
    assert max(joint[kind][2], joint[other][2]) - f_single < 12.0
    _, _, f_other = lidar.fit_dropout(cells, 0.01, other, {})
    assert f_single - f_other > 100.0


def test_dropout_regression_finds_nothing_in_the_base_rate() -> None:
    rng = np.random.default_rng(4)
    cells = _synthetic_cells(rng, {})
    ll0 = lidar.dropout_ll(cells, 0.01, {})
    for kind in lidar.DROPOUT_KINDS:
        _, s, f = lidar.fit_dropout(cells, 0.01, kind, {})
        assert f - ll0 < 12.0  # below the workflow's LR threshold of 25 (2 dlogL)
        assert s < 0.1


def test_erf_matches_math() -> None:
    x = np.linspace(-4, 4, 81)
    assert np.allclose(lidar._erf(x), [math.erf(v) for v in x], atol=2e-7)


@pytest.mark.slow
def test_reparametrised_reference_equals_a_new_localisation(short_drive: Path) -> None:
    d = load_drive(short_drive)
    base = localise(d, d.world)
    p = LidarParams(yaw_offset_rad=math.radians(3.0), latency_s=0.05)
    d_dr = dead_reckoning(d)
    fast = reparametrise(d, base, p, d_dr)
    assert fast is not None and fast.params == p
    # a new localisation from scratch, seeded only by the start pose
    full = localise(d, d.world, p, dr=d_dr)
    ok = fast.scan_ok & full.scan_ok
    assert ok.sum() > 0.8 * ok.size
    assert np.max(np.abs(fast.scan_pose[ok, :2] - full.scan_pose[ok, :2])) < 2e-3
    dyaw = (fast.scan_pose[ok, 2] - full.scan_pose[ok, 2] + math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(dyaw)) < math.radians(0.05)
    assert np.allclose(fast.scan_tau_s, full.scan_tau_s)
    # a range bias or motion skew needs a real localisation
    assert reparametrise(d, base, LidarParams(range_bias_m=0.02), d_dr) is None
    assert reparametrise(d, base, LidarParams(motion_skew=True), d_dr) is None


@pytest.mark.slow
def test_reference_model_noise_is_no_lidar_gap(short_drive: Path) -> None:
    d = load_drive(short_drive)
    ctx = fitters.Context([d], CarModel())
    res = ctx.evaluate(ctx.model)
    for name in ("lidar_ranges", "lidar_misses", "scan_timing"):
        r = res[name]
        assert r.dof > 50, name
        z = (r.chi2 - r.dof) / math.sqrt(2 * r.dof)
        assert z < 3.0 and r.gap < 3.0 * math.sqrt(2.0 / r.dof), (name, r.chi2 / r.dof, z)
    # the residuals are normalised by the model's noise, not by their own spread
    rr = res["lidar_ranges"]
    assert 0.85 < float(np.mean(rr.z**2)) < 1.15
    assert abs(float(np.mean(rr.raw))) < 1e-3  # no range bias: mean residual < 1 mm


@pytest.mark.slow
def test_lidar_signals_need_a_world(short_drive: Path) -> None:
    d = load_drive(short_drive)
    d.world = None
    ctx = fitters.Context([d], CarModel())
    assert not ctx.has_world
    for name in ("lidar_ranges", "lidar_misses", "scan_timing"):
        assert fitters.SIGNALS[name].evaluate(ctx, ctx.model) is None
    for name in LIDAR_EFFECTS:
        assert fitters.FITTERS[name].fit(ctx) is None


# ---------------------------------------------------------------------------------------------
# slow: hidden effects through the workflow

#: (effect, world, seed): every lidar effect once, on both 90-150 s tours
CASES = [
    ("lidar_yaw_offset", "small", 101),
    ("lidar_range_bias", "large", 102),
    ("lidar_latency", "small", 103),
    ("motion_skew", "large", 104),
    ("lidar_incidence_dropout", "small", 105),
    ("lidar_range_dropout", "large", 106),
]


@pytest.fixture(scope="session")
def lidar_drives(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict]]:
    """One drive per lidar effect, its magnitude drawn at random (the seed of the case)."""
    root = tmp_path_factory.mktemp("lidar")
    out: dict[str, tuple[Path, dict]] = {}
    for name, world, seed in CASES:
        params = draw_effect(name, np.random.default_rng(seed))
        out[name] = (simulate(root / name, world, {name: params}, seed=seed), params)
    return out


def _run(path: Path, out: Path) -> dict[str, Any]:
    from carslam.calibrate.workflow import calibrate

    res = calibrate([path], progress=False)
    return res.report


@pytest.mark.slow
@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_hidden_lidar_effect_is_named(
    name: str, lidar_drives: dict[str, tuple[Path, dict]], tmp_path: Path
) -> None:
    path, truth = lidar_drives[name]
    (path / "truth.csv").unlink(missing_ok=True)  # a real car has none
    rep = _run(path, tmp_path)
    names = [e["name"] for e in rep["effects"]]
    assert names == [name], (names, truth, rep["unexplained"])
    assert rep["verdict"] == "effects_found", rep["unexplained"]
    eff = rep["effects"][0]
    for k, want in truth.items():
        tol = 0.25 if k == "slope" else 0.10
        assert rel_error(eff["parameters"][k], want) < tol, (k, eff["parameters"][k], want)
    assert eff["gap_before"] > 0
    assert eff["gap_after"] <= 0.2 * eff["gap_before"], eff
    assert rep["gap_after"] <= 0.2 * rep["gap_before"], (rep["gap_before"], rep["gap_after"])


@pytest.mark.slow
def test_range_scale_is_not_named_a_bias(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A lidar that reads 1.5 % long (range scale: not in the catalogue) -- simulated by
    scaling the true range inside the simulator's read-out for this test only."""
    from carslam.sim import sensors

    orig = sensors.kernels.lidar_readout

    def scaled(true_m: Any, *args: Any) -> Any:
        return orig(np.ascontiguousarray(true_m * 1.015), *args)

    monkeypatch.setattr(sensors.kernels, "lidar_readout", scaled)
    path = simulate(tmp_path / "scale", "small", seed=107)
    monkeypatch.undo()
    rep = _run(path, tmp_path)
    names = [e["name"] for e in rep["effects"]]
    assert "lidar_range_bias" not in names, rep["effects"]
    assert rep["verdict"] == "unexplained_discrepancy"
    signals = [u["signal"] for u in rep["unexplained"]]
    assert "lidar_ranges" in signals, rep["unexplained"]
    u = next(u for u in rep["unexplained"] if u["signal"] == "lidar_ranges")
    assert "range" in u["condition"], u


@pytest.mark.slow
def test_negative_controls_give_no_lidar_effect(tmp_path: Path) -> None:
    """Reference-model drives over several seeds and both worlds: no lidar fitter clears the
    workflow's significance threshold (2 dlogL > 25) with a material parameter."""
    from carslam.calibrate.workflow import LR_MIN, is_material

    lrs: dict[str, list[float]] = {n: [] for n in LIDAR_EFFECTS}
    for k, (world, seed) in enumerate(
        [("small", 201), ("large", 202), ("small", 203), ("large", 204), ("small", 205)]
    ):
        path = simulate(tmp_path / f"neg{k}", world, seed=seed, duration_s=45.0)
        ctx = fitters.Context([load_drive(path)], CarModel())
        ctx.references()
        for name in LIDAR_EFFECTS:
            c = fitters.FITTERS[name].fit(ctx)
            if c is None:
                continue
            lrs[name].append(2 * c.loglik_gain)
            assert not (2 * c.loglik_gain > LR_MIN and is_material(c)), (world, seed, c)
    assert any(lrs.values())  # the fitters ran
