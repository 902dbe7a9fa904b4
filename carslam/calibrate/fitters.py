"""The plug-in interface of the workflow: signals (what is compared) and fitters (what is named).

A **signal** compares one measured quantity of every drive with what a model predicts for it
on the same drive, and returns its residuals normalised by the model's own noise
(:class:`SignalResult`).  A **fitter** proposes one catalogue effect
(:data:`carslam.sim.effects.EFFECTS`): it fits the effect's parameters and returns a
:class:`Candidate`.  Both register themselves at import time (:func:`register_signal`,
:func:`register_fitter`); the selection loop (:mod:`carslam.calibrate.workflow`) imports
:data:`PLUGIN_MODULES` and iterates the registries.

The contract
============

``Signal.evaluate(ctx, model) -> SignalResult``
    ``ctx`` is the :class:`Context` (the drives, their references, caches); ``model`` the
    :class:`carslam.sim.model.CarModel` whose prediction is compared.  It must include the
    reference model's quirks in the prediction (wheel_speed truncated toward zero, pulses
    floored, ranges rounded, the 0.01 base miss probability...), so that they cannot look like
    effects.  ``SignalResult.z`` are the residuals divided by their standard deviation under
    the model's noise (Gaussian signals), or Pearson residuals ``(k - n p) / sqrt(n p (1 - p))``
    of grouped counts (binomial signals, e.g. ``lidar_misses``: misses per incidence/range
    cell).  ``chi2 = sum(z**2)``, ``dof = z.size``.  ``x`` holds the explaining variables
    (``{"speed_m_s": ..., "yaw_rate_dps": ..., "boot_s": ..., "incidence_deg": ...}``, one value
    per residual) for the unexplained-discrepancy search and the plots; ``raw`` the residuals in
    the signal's own unit (``unit``).

The gap
    ``gap = max(0, chi2 / dof - 1)`` per signal: 0 when the residuals are as large as the
    model's noise says (a drive the model explains: ~ +- sqrt(2 / dof) around 0), and e.g. 3
    when they are twice the noise.  Dimensionless, the same definition before and after; the
    total gap is the sum over the signals.  The lidar signals (``lidar_ranges``: measured range
    minus a ray cast at the reference pose, sigma = the model's 1 % range noise plus the
    reference's pose uncertainty; ``lidar_misses``: Pearson residuals of miss counts per
    (incidence, range) cell against the model's miss probability; ``scan_timing``: the scan
    poses against the odometry-propagated pose) follow the same definition.

``Fitter.fit(ctx) -> Candidate | None``
    Fit the effect ``Fitter.name`` on top of ``ctx.model`` (the model selected so far; if it
    already holds the effect, the fit replaces its parameters).  Return the fitted
    :class:`carslam.sim.effects.Effect`, the parameters by catalogue name, their 1-sigma
    uncertainty, the log-likelihood gain over ``ctx.model`` (natural log, summed over every
    signal the effect changes: use :meth:`Context.loglik_gain`), the number of parameters and
    a sentence of evidence (where it shows and why not its look-alike).  None: the effect
    cannot be fitted on these drives (e.g. no world for a lidar effect).  Fitters of lidar
    effects call :meth:`Context.reference_for` with candidate :class:`LidarParams`: the
    localisation is re-run with them (jointly fitted), cached per parameter set.

Time budget: the whole workflow should stay under 60 s for a 150 s drive on a 2-core machine
(docs/calibrate.md), i.e. a few seconds per fitter: a signal is evaluated many times per fit
(cache what does not depend on the fitted parameters in ``ctx.cache``; the references are
cached per :class:`LidarParams` by :meth:`Context.reference_for`).

Helpers: :func:`fit_scalar` (1-D bounded search on the total chi2), :func:`fit_linear`
(parameters that enter linearly: exact by two evaluations).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from carslam.calibrate.drive import Drive
from carslam.calibrate.reference import LidarParams, Reference, localise, slam_reference
from carslam.sim.effects import Effect, make_effect
from carslam.sim.model import CarModel

FloatArray = npt.NDArray[np.float64]

#: modules that register signals and fitters when imported (a missing one is skipped)
PLUGIN_MODULES = ("carslam.calibrate.signals", "carslam.calibrate.lidar")


@dataclass
class SignalResult:
    """One signal of all drives under one model (see the module docstring)."""

    name: str
    z: FloatArray  #: normalised residuals
    raw: FloatArray  #: residuals in ``unit``
    unit: str
    x: dict[str, FloatArray] = field(default_factory=dict)  #: explaining variables

    @property
    def chi2(self) -> float:
        return float(np.sum(self.z**2))

    @property
    def dof(self) -> int:
        return int(self.z.size)

    @property
    def gap(self) -> float:
        return max(0.0, self.chi2 / self.dof - 1.0) if self.dof else 0.0


class Signal(Protocol):
    """``name``; optionally ``depends_on``: the effect names whose terms can change it (its
    result is then cached per the parameters of those only: evaluating a gyro candidate does not
    ray cast again); without it, any change of the model re-evaluates it."""

    name: str

    def evaluate(self, ctx: Context, model: CarModel) -> SignalResult | None:
        """None: the signal cannot be computed on these drives (e.g. no world)."""
        ...


@dataclass
class Candidate:
    """A fitted catalogue effect (see the module docstring)."""

    name: str
    effect: Effect
    parameters: dict[str, float]
    uncertainty: dict[str, float]
    loglik_gain: float
    n_params: int
    evidence: str
    signals: tuple[str, ...] = ()  #: the signals it explains (for the report)


class Fitter(Protocol):
    name: str  #: the catalogue effect name
    signals: tuple[str, ...]  #: the signals it shows in

    def fit(self, ctx: Context) -> Candidate | None: ...


SIGNALS: dict[str, Signal] = {}
FITTERS: dict[str, Fitter] = {}


def register_signal(signal: Signal) -> Signal:
    SIGNALS[signal.name] = signal
    return signal


def register_fitter(fitter: Fitter) -> Fitter:
    FITTERS[fitter.name] = fitter
    return fitter


def load_plugins() -> list[str]:
    """Import every plug-in module; return the ones that could not be imported."""
    missing = []
    for mod in PLUGIN_MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
            missing.append(mod)
    return missing


class Context:
    """The drives, their references and caches, and the model selected so far.

    ``references[i]`` is drive i's reference under ``model``'s lidar terms.  Signals that need
    a reference under other lidar terms call :meth:`reference_for`.
    """

    def __init__(self, drives: Sequence[Drive], model: CarModel, *, seed: int = 0) -> None:
        self.drives = list(drives)
        self.model = model
        self.seed = seed
        self._refs: dict[tuple[int, LidarParams], Reference] = {}
        self._signal_cache: dict[tuple[str, str], SignalResult | None] = {}
        self.has_world = all(d.world is not None for d in self.drives)
        self.cache: dict[Any, Any] = {}  #: free for signals and fitters (keyed by their name)

    # -- references ---------------------------------------------------------------------------
    def reference_for(self, i: int, params: LidarParams) -> Reference:
        """Drive i's reference with the lidar terms ``params`` (cached)."""
        key = (i, params)
        ref = self._refs.get(key)
        if ref is None:
            drive = self.drives[i]
            if drive.world is None:
                base = self._refs.get((i, LidarParams()))
                ref = base if base is not None else slam_reference(drive, self.seed)
            else:
                seed = next((r for (j, _), r in self._refs.items() if j == i), None)
                ref = localise(drive, drive.world, params, initial=seed)
            self._refs[key] = ref
        return ref

    def references(self, model: CarModel | None = None) -> list[Reference]:
        params = LidarParams.from_model(model or self.model)
        return [self.reference_for(i, params) for i in range(len(self.drives))]

    # -- signals ------------------------------------------------------------------------------
    def evaluate(
        self, model: CarModel, names: Sequence[str] | None = None
    ) -> dict[str, SignalResult]:
        """The registered signals (or only ``names``) under ``model``, cached by the model's
        TOML text: a fitter's search evaluates only the signals it fits."""
        full = model.to_toml()
        out: dict[str, SignalResult] = {}
        for name, sig in SIGNALS.items():
            if names is not None and name not in names:
                continue
            deps = getattr(sig, "depends_on", None)
            if deps is None:
                key = full
            else:
                kept = tuple(e for e in model.effects if e.name in deps)
                key = CarModel(profile=model.profile, car=model.car, effects=kept).to_toml()
            ck = (name, key)
            if ck not in self._signal_cache:
                self._signal_cache[ck] = sig.evaluate(self, model)
            res = self._signal_cache[ck]
            if res is not None and res.dof > 0:
                out[name] = res
        return out

    def chi2(self, model: CarModel, signals: Sequence[str] | None = None) -> float:
        res = self.evaluate(model, signals)
        return float(sum(r.chi2 for r in res.values()))

    def loglik_gain(self, model: CarModel, base: CarModel | None = None) -> float:
        """Log-likelihood of ``model`` minus that of ``base`` (default ``self.model``) over all
        signals: (chi2_base - chi2_model) / 2."""
        return 0.5 * (self.chi2(base or self.model) - self.chi2(model))

    def with_effect(self, name: str, params: dict[str, float]) -> CarModel:
        return self.model.with_effects([make_effect(name, params)])


# ---------------------------------------------------------------------------------------------
# fitting helpers


def fit_linear(
    ctx: Context, name: str, param: str, signals: Sequence[str], zero: float = 0.0
) -> tuple[float, float]:
    """A parameter that enters the normalised residuals of ``signals`` linearly: the least
    squares value and its 1-sigma uncertainty, from the residuals at ``zero`` and ``zero + 1``
    (exact when the model is linear in it)."""

    def z_of(v: float) -> FloatArray:
        res = ctx.evaluate(ctx.with_effect(name, {param: v}), signals)
        return np.concatenate([res[s].z for s in signals if s in res] or [np.zeros(0)])

    z0 = z_of(zero)
    z1 = z_of(zero + 1.0)
    j = z1 - z0
    jj = float(j @ j)
    if jj <= 0 or not math.isfinite(jj):
        return zero, math.inf
    step = -float(j @ z0) / jj
    return zero + step, 1.0 / math.sqrt(jj)


def fit_scalar(
    objective: Callable[[float], float], lo: float, hi: float, *, n_grid: int = 9, iters: int = 18
) -> tuple[float, float, float]:
    """Minimise a 1-D chi2 on [lo, hi]: grid then golden section; returns (x, chi2, sigma)
    with sigma from the curvature (delta chi2 = 1)."""
    xs = np.linspace(lo, hi, n_grid)
    fs = np.array([objective(float(x)) for x in xs])
    k = int(np.argmin(fs))
    a = float(xs[max(k - 1, 0)])
    b = float(xs[min(k + 1, n_grid - 1)])
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = objective(c), objective(d)
    for _ in range(iters):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = objective(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = objective(d)
    x = c if fc < fd else d
    fx = min(fc, fd)
    h = max(1e-6 * max(abs(x), 1.0), (hi - lo) * 1e-3)
    x0 = min(max(x, lo + h), hi - h)
    f0 = objective(x0)
    f1, f2 = objective(x0 - h), objective(x0 + h)
    curv = (f1 + f2 - 2 * f0) / (h * h)
    sigma = math.sqrt(2.0 / curv) if curv > 0 else math.inf
    return x, fx, sigma
