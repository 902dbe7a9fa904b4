"""Fast tests of the calibrate building blocks: predictions, loader, errors, reference."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from carslam.calibrate import fitters as fx
from carslam.calibrate.drive import NotADriveError, load_drive
from carslam.calibrate.fitters import Context
from carslam.calibrate.reference import interp_poses, localise
from carslam.calibrate.signals import (
    _throttle_speed,
    acceleration_steps,
    lag_response,
    predicted_acceleration,
    predicted_speed,
    trunc_abs_mean,
    trunc_abs_var,
)
from carslam.errors import CarslamError
from carslam.sim.model import CarModel


def test_trunc_abs_mean_matches_monte_carlo() -> None:
    rng = np.random.default_rng(1)
    z = rng.standard_normal(400_000)
    for mu in (0.0, 0.3, 1.0, 2.5, 7.0, 40.0):
        mc = float(np.mean(np.floor(np.abs(mu + z))))
        assert trunc_abs_mean(np.array([mu]), 1.0)[0] == pytest.approx(mc, abs=0.01)
    # the reference model's quirk: 0.37 cm/s at standstill, -0.5 cm/s when moving
    assert trunc_abs_mean(np.array([0.0]), 1.0)[0] == pytest.approx(0.368, abs=0.005)
    assert trunc_abs_mean(np.array([50.0]), 1.0)[0] == pytest.approx(49.5, abs=1e-6)
    assert trunc_abs_mean(np.array([3.7]), 0.0)[0] == 3.0


def test_trunc_abs_var_matches_monte_carlo() -> None:
    rng = np.random.default_rng(2)
    z = rng.standard_normal(400_000)
    for mu in (0.0, 0.5, 2.0, 5.3, 30.0):
        mc = float(np.var(np.floor(np.abs(mu + z))))
        assert trunc_abs_var(np.array([mu]), 1.0)[0] == pytest.approx(mc, rel=0.02), mu
    # standing, the reading is 0 two thirds of the time: a third of the moving variance
    assert trunc_abs_var(np.array([0.0]), 1.0)[0] == pytest.approx(0.334, abs=0.003)
    assert trunc_abs_var(np.array([50.0]), 1.0)[0] == pytest.approx(1 + 1 / 12)


def test_predicted_acceleration_is_exact_and_jumps_at_a_throttle_step(short_drive: Path) -> None:
    d = load_drive(short_drive)
    model = CarModel.from_profile("noisy")
    a = predicted_acceleration(d, model)
    v = predicted_speed(d, model)
    steps = acceleration_steps(d, model, 0.2)
    assert steps.size >= 1  # the start
    k = int(np.searchsorted(d.t_s, steps[0]))
    # from standstill to the tour's speed with the reference car's 0.35 s lag
    v_tour = float(np.max(v))
    assert 0.4 < v_tour < 0.6
    assert a[k - 1] == 0.0 and v[k - 1] == 0.0
    dt = d.t_s[k] - steps[0]
    assert a[k] == pytest.approx(v_tour / 0.35 * math.exp(-dt / 0.35), rel=1e-6)
    # elsewhere it is the derivative of the speed
    h = 1e-5
    tq = d.t_s[k + 5 : k + 200 : 7]
    tc = np.ceil(d.commands_t_s * 1000.0 - 1e-6) / 1000.0
    target = np.where(d.commands[:, 3] > 0, _throttle_speed(model.car, d.commands[:, 1]), 0.0)
    num = (lag_response(tc, target, 0.35, tq + h) - lag_response(tc, target, 0.35, tq - h)) / h / 2
    assert a[k + 5 : k + 200 : 7] == pytest.approx(num, rel=1e-4, abs=1e-6)


def test_wheel_speed_steps_sees_slip_and_sits_at_its_floor_without(short_drive: Path) -> None:
    """The reference car's readings around its start: at the floor under the reference model,
    far from it under a model with slip (which predicts a jump the readings do not have), and
    the slip fitted there is ~0."""
    fx.load_plugins()
    ctx = Context([load_drive(short_drive)], CarModel.from_profile("noisy"))
    sig = fx.SIGNALS["wheel_speed_steps"]
    r0 = sig.evaluate(ctx, ctx.model)
    assert r0 is not None and r0.dof >= 100
    assert abs(r0.chi2 / r0.dof - 1.0) < 4 * math.sqrt(2 / r0.dof), r0.chi2 / r0.dof
    r1 = sig.evaluate(ctx, ctx.with_effect("wheel_slip", {"slip_s": 0.05}))
    assert r1 is not None and r1.chi2 > r0.chi2 + 100
    chi2 = lambda s: sig.evaluate(ctx, ctx.with_effect("wheel_slip", {"slip_s": s})).chi2  # noqa: E731
    x, _, sd = fx.fit_scalar(chi2, 0.0, 0.6)
    assert x < 0.01 and sd < 0.005, (x, sd)


def test_lag_response_is_the_exact_first_order_lag() -> None:
    t_cmd = np.array([1.0, 3.0])
    target = np.array([2.0, 0.0])
    tq = np.array([0.5, 1.0, 1.35, 3.0, 3.7])
    got = lag_response(t_cmd, target, 0.35, tq)
    v3 = 2.0 * (1 - math.exp(-2.0 / 0.35))
    want = [0.0, 0.0, 2.0 * (1 - math.exp(-1.0)), v3, v3 * math.exp(-2.0)]
    assert got == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_not_a_drive_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(NotADriveError, match=r"no can\.log"):
        load_drive(tmp_path)
    with pytest.raises(NotADriveError, match="not a folder"):
        load_drive(tmp_path / "missing")
    (tmp_path / "can.log").write_text("(0000000000.000000) can0 123#00\n")
    with pytest.raises(NotADriveError, match="ODOMETRY"):
        load_drive(tmp_path)
    assert issubclass(NotADriveError, CarslamError)


def test_load_drive_reads_everything_but_truth(short_drive: Path) -> None:
    d = load_drive(short_drive)
    assert d.n_odometry > 2000 and np.allclose(np.diff(d.t_s), 0.01, atol=1e-6)
    assert len(d.scans) > 100 and d.scans[0].n_bins == 360 and d.n_bins == 360
    assert d.mount == (0.1, 0.0, 0.0)
    assert d.commands.shape[1] == 4 and d.commands.shape[0] > 1000
    assert d.world is not None and d.world.name == "small"
    assert np.all(np.diff(d.pulses_left) >= 0) and d.pulses_left[-1] > 100
    assert d.boot_s[0] == pytest.approx(d.t_s[0], abs=1e-6)  # the simulator boots at 0
    assert all(v == 0 for v in d.damage.values())


def test_reference_accuracy_on_a_simulated_drive(short_drive: Path) -> None:
    """The localised reference against the simulator's truth (docs/calibrate.md)."""
    d = load_drive(short_drive)
    ref = localise(d, d.world)
    truth = np.loadtxt(short_drive / "truth.csv", delimiter=",", skiprows=1)
    tp = np.column_stack([truth[:, 1], truth[:, 2], np.unwrap(truth[:, 3])])
    ok = ref.scan_ok
    assert ok.mean() > 0.95
    e = ref.scan_pose[ok] - interp_poses(truth[:, 0], tp, ref.scan_tau_s[ok])
    yaw_err = (e[:, 2] + math.pi) % (2 * math.pi) - math.pi
    pos_rms = float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)))
    yaw_rms = float(np.degrees(np.sqrt(np.mean(yaw_err**2))))
    assert pos_rms < 0.006, pos_rms
    assert yaw_rms < 0.1, yaw_rms
    e2 = ref.pose - interp_poses(truth[:, 0], tp, ref.t_s)
    assert float(np.sqrt(np.mean(e2[:, 0] ** 2 + e2[:, 1] ** 2))) < 0.01
