"""The model-discrepancy workflow: compare, test, name, add, show the gap shrink.

:func:`calibrate` runs the whole of ``carslam calibrate`` (docs/calibrate.md):

1. load every drive (:func:`carslam.calibrate.drive.load_drive`) and make its reference
   (:mod:`carslam.calibrate.reference`: localised against the world, else SLAM);
2. evaluate every registered signal under the starting model (the gap *before*);
3. **forward selection**: every registered fitter proposes its effect on top of the model
   selected so far; a candidate is *significant* when its likelihood-ratio statistic
   ``2 dlogL`` exceeds ``max(LR_MIN, k ln N)`` (BIC penalty, ``N`` = residuals of all signals,
   ``k`` parameters; ``LR_MIN`` = 25: about 5 sigma for one parameter) and *material* when its
   parameter differs from the no-effect value by more than the fitter's ``min_change``; the
   best significant candidate is added, the effects added before are re-fitted with it, and
   the round repeats until nothing significant is left;
4. **withdrawal**: an added effect whose signal still disagrees significantly and which removed
   less than ``EXPLAINED_MIN`` of that signal's gap is withdrawn (the discrepancy is not that
   effect: a named effect must explain what it is named for);
5. **unexplained**: every signal still significant (``(chi2 - dof) / sqrt(2 dof) > Z_MIN`` and
   gap > ``GAP_MIN``) is reported with the condition its residual correlates with most and its
   size;
6. the final model is written (``model.toml``), the comparison re-run with it (gap *after*).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carslam.calibrate import fitters as fx
from carslam.calibrate.drive import Drive, load_drive
from carslam.calibrate.fitters import Candidate, Context, SignalResult
from carslam.calibrate.reference import LidarParams
from carslam.progress import Progress
from carslam.sim.effects import EFFECTS
from carslam.sim.model import CarModel

LR_MIN = 25.0
MAX_EFFECTS = 6
EXPLAINED_MIN = 0.8
Z_MIN = 5.0
GAP_MIN = 0.15

#: signals the lidar effects show in: they need a world (a SLAM reference has the lidar's
#: errors inside it)
LIDAR_SIGNALS = ("lidar_ranges", "lidar_misses", "scan_timing", "heading")
LIDAR_EFFECTS = tuple(n for n in EFFECTS if n.startswith("lidar_") or n == "motion_skew")

#: the smallest change of a parameter from its no-effect value that is named (below it the
#: effect is too small to matter for the car, whatever its significance)
MIN_CHANGE: dict[str, tuple[str, float, float]] = {
    "gyro_bias": ("bias_dps", 0.0, 0.05),
    "gyro_scale": ("scale", 1.0, 0.003),
    "gyro_bias_drift": ("drift_dps_per_min", 0.0, 0.04),
    "encoder_scale": ("scale", 1.0, 0.02),
    "wheel_slip": ("slip_s", 0.0, 0.01),
    "velocity_lag": ("tau_s", 0.35, 0.05),
    "steering_offset": ("offset_deg", 0.0, 0.3),
    "steering_lag": ("tau_s", 0.12, 0.02),
    "lidar_yaw_offset": ("offset_deg", 0.0, 0.3),
    "lidar_range_bias": ("bias_m", 0.0, 0.005),
    "lidar_latency": ("latency_s", 0.0, 0.008),
    # the miss probability added at the end of the scale (90 deg, 12 m): below 5 points it is
    # smaller than what the base rate (1 %) and the range limits already explain at the edges
    "lidar_incidence_dropout": ("slope", 0.0, 0.05),
    "lidar_range_dropout": ("slope", 0.0, 0.05),
}


def is_material(c: Candidate) -> bool:
    rule = MIN_CHANGE.get(c.name)
    if rule is None:
        return True
    param, zero, step = rule
    v = c.parameters.get(param)
    return v is None or abs(v - zero) >= step


@dataclass
class Result:
    """What :func:`calibrate` found (``report`` is report.json's content)."""

    report: dict[str, Any]
    model: CarModel
    start_model: CarModel
    before: dict[str, SignalResult]
    after: dict[str, SignalResult]
    drives: list[Drive]
    context: Context
    log: list[str] = field(default_factory=list)
    #: not part of report.json: the selection rounds, the withdrawn effects (report.md)
    extra: dict[str, Any] = field(default_factory=dict)


def _z(r: SignalResult) -> float:
    return (r.chi2 - r.dof) / math.sqrt(2.0 * r.dof) if r.dof else 0.0


def _significant(r: SignalResult) -> bool:
    return _z(r) > Z_MIN and r.gap > GAP_MIN


def _condition(r: SignalResult) -> tuple[str, float]:
    """The explaining variable the residual correlates with most (and the correlation)."""
    best, best_c = "always (no single condition)", 0.0
    raw = r.raw
    if raw.size < 5 or not np.all(np.isfinite(raw)):
        return best, best_c
    for name, x in r.x.items():
        if x.size != raw.size or np.std(x) <= 0:
            continue
        c = float(np.corrcoef(x, raw)[0, 1])
        if math.isfinite(c) and abs(c) > abs(best_c):
            best, best_c = name, c
    # a residual that grows with |x| on both sides (e.g. w|w| against w) shows as |x|
    for name, x in list(r.x.items()):
        if name.startswith("abs_") or x.size != raw.size:
            continue
        ax = x * np.abs(x)
        if np.std(ax) > 0:
            c = float(np.corrcoef(ax, raw)[0, 1])
            if math.isfinite(c) and abs(c) > abs(best_c) + 0.05:
                best, best_c = f"{name} * |{name}|", c
    return best, best_c


def calibrate(
    paths: Sequence[str | Path],
    *,
    model: CarModel | None = None,
    world: Any = None,
    seed: int = 0,
    progress: bool | None = None,
    on_step: Callable[[str], None] | None = None,
) -> Result:
    """Run the workflow on the drive folders ``paths`` (see the module docstring)."""
    wall0 = time.perf_counter()
    fx.load_plugins()
    start = model or CarModel.from_profile("noisy")
    log: list[str] = []

    def note(text: str) -> None:
        log.append(text)
        if on_step is not None:
            on_step(text)

    n_steps = 3 + len(paths) + MAX_EFFECTS
    with Progress(n_steps, "calibrate", enabled=progress) as bar:
        drives = []
        for p in paths:
            drives.append(load_drive(p, world=world))
            bar.update()
        note(f"loaded {len(drives)} drive(s)")
        ctx = Context(drives, start, seed=seed)
        ctx.references(start)
        before = ctx.evaluate(start)
        bar.update()
        n_total = sum(r.dof for r in before.values())
        accepted: list[Candidate] = []
        rounds: list[dict[str, Any]] = []
        for _round in range(MAX_EFFECTS):
            cands = []
            for name, fitter in fx.FITTERS.items():
                if any(a.name == name for a in accepted):
                    continue
                c = fitter.fit(ctx)
                if c is not None and math.isfinite(c.loglik_gain):
                    cands.append(c)
            lr_of = {c.name: 2.0 * c.loglik_gain for c in cands}
            sig = [
                c for c in cands
                if 2.0 * c.loglik_gain > max(LR_MIN, c.n_params * math.log(max(n_total, 2)))
                and is_material(c)
            ]  # fmt: skip
            rounds.append({k: round(v, 1) for k, v in sorted(lr_of.items(), key=lambda t: -t[1])})
            bar.update()
            if not sig:
                break
            best = max(sig, key=lambda c: c.loglik_gain)
            rivals = [
                f"{c.name} {2 * c.loglik_gain:.0f}"
                for c in sorted(cands, key=lambda c: -c.loglik_gain)
                if c is not best and set(c.signals) & set(best.signals) and c.loglik_gain > 0
            ][:3]
            if rivals:
                best.evidence += (
                    f". Likelihood ratio 2dlogL = {2 * best.loglik_gain:.0f} against its "
                    f"look-alikes on the same signals: {', '.join(rivals)}"
                )
            else:
                best.evidence += f". Likelihood ratio 2dlogL = {2 * best.loglik_gain:.0f}"
            lr = 2 * best.loglik_gain
            note(f"round {_round + 1}: {best.name} {best.parameters} (2dlogL {lr:.0f})")
            accepted.append(best)
            ctx.model = ctx.model.with_effects([best.effect])
            # re-fit the effects added before with this one in the model
            for k, a in enumerate(accepted[:-1]):
                fitter = fx.FITTERS[a.name]
                refit = fitter.fit(ctx)
                if refit is not None and refit.loglik_gain >= 0:
                    refit.evidence = a.evidence
                    accepted[k] = refit
                    ctx.model = ctx.model.with_effects([refit.effect])
        # withdrawal: a named effect must explain most of what it was named for
        withdrawn: list[Candidate] = []
        final = ctx.evaluate(ctx.model)
        for a in list(accepted):
            sigs = [s for s in a.signals if s in final]
            still = [s for s in sigs if _significant(final[s])]
            if not still:
                continue
            g0 = sum(before[s].gap for s in sigs if s in before)
            g1 = sum(final[s].gap for s in sigs)
            if g0 <= 0 or (g0 - g1) / g0 < EXPLAINED_MIN:
                accepted.remove(a)
                withdrawn.append(a)
                ctx.model = CarModel(
                    profile=ctx.model.profile,
                    car=ctx.model.car,
                    effects=tuple(e for e in ctx.model.effects if e.name != a.name),
                )
                note(f"withdrawn {a.name}: it removed {100 * (g0 - g1) / max(g0, 1e-12):.0f} % "
                     f"of the gap of {', '.join(sigs)}")  # fmt: skip
                final = ctx.evaluate(ctx.model)
        after = final
        bar.update(max(0, bar.total - bar.done))

    unexplained = []
    for name, r in after.items():
        if _significant(r):
            cond, corr = _condition(r)
            rms = float(np.sqrt(np.mean(r.raw**2)))
            unexplained.append(
                {
                    "signal": name,
                    "condition": f"grows with {cond} (correlation {corr:+.2f})"
                    if abs(corr) >= 0.3
                    else "not tied to one condition",
                    "size": f"rms {rms:.4g} {r.unit}, {math.sqrt(r.chi2 / r.dof):.1f} x the "
                    "model's noise",
                }
            )
    for u in unexplained:
        tried = [
            f"{w.name} ({', '.join(f'{k} {v:.4g}' for k, v in w.parameters.items())})"
            for w in withdrawn
            if u["signal"] in w.signals
        ]
        if tried:
            u["condition"] += (
                f"; the best catalogue effects, {', '.join(tried)}, removed too little of it "
                "to be named"
            )

    if accepted and not unexplained:
        verdict = "effects_found"
    elif unexplained:
        verdict = "unexplained_discrepancy"
    else:
        verdict = "no_significant_discrepancy"

    refs = ctx.references(ctx.model)
    has_world = all(d.world is not None for d in drives)
    reference: dict[str, Any] = {
        "source": "world" if has_world else "slam",
        "drives": [r.summary() for r in refs],
    }
    if not has_world:
        reference["not_checked"] = list(LIDAR_EFFECTS)
        reference["note"] = (
            "no world.json: the reference is the SLAM trajectory, which carries the lidar's own "
            "errors; the lidar effects could not be checked: " + ", ".join(LIDAR_EFFECTS)
        )
    effects = []
    for a in accepted:
        sigs = [s for s in a.signals if s in before]
        effects.append(
            {
                "name": a.name,
                "parameters": {k: float(v) for k, v in a.parameters.items()},
                "uncertainty": {k: float(v) for k, v in a.uncertainty.items()},
                "gap_before": float(sum(before[s].gap for s in sigs)),
                "gap_after": float(sum(after[s].gap for s in sigs if s in after)),
                "evidence": a.evidence,
            }
        )
    signals = {
        n: {"before": float(before[n].gap), "after": float(after[n].gap) if n in after else None}
        for n in before
    }
    report = {
        "verdict": verdict,
        "effects": effects,
        "unexplained": unexplained,
        "gap_before": float(sum(r.gap for r in before.values())),
        "gap_after": float(sum(r.gap for r in after.values())),
        "signals": signals,
        "reference": reference,
        "datasets": [
            {
                "path": str(d.path),
                "duration_s": round(d.duration_s, 3),
                "scans": len(d.scans),
                "odometry_samples": d.n_odometry,
                "damage": d.damage,
                "world": getattr(d.world, "name", None),
                "standstill_s": round(float(np.sum(_still(d)) * 0.01), 2),
            }
            for d in drives
        ],
        "wall_s": round(time.perf_counter() - wall0, 3),
    }
    # not a key of the contract: kept out of report.json, written to report.md
    extra = {"rounds": rounds, "withdrawn": [w.name for w in withdrawn], "log": log}
    return Result(report, ctx.model, start, before, after, drives, ctx, log, extra)


def _still(d: Drive) -> Any:
    from carslam.calibrate.signals import still_mask

    return still_mask(d)


# ---------------------------------------------------------------------------------------------
# output


def write_outputs(res: Result, out: str | Path) -> dict[str, Path]:
    """report.json, report.md, model.toml and the plots (if matplotlib is there)."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "report.json": out_dir / "report.json",
        "report.md": out_dir / "report.md",
        "model.toml": out_dir / "model.toml",
    }
    res.model.save(files["model.toml"])
    files["report.json"].write_text(json.dumps(res.report, indent=2) + "\n", encoding="utf-8")
    plots: list[str] = []
    try:
        plots = write_plots(res, out_dir)
    except ImportError:
        plots = []
    files["report.md"].write_text(report_md(res, plots), encoding="utf-8")
    return files


def report_md(res: Result, plots: Sequence[str] = ()) -> str:
    r = res.report
    extra = res.extra
    lines = [
        "# carslam calibrate",
        "",
        f"**Verdict: {r['verdict']}**; total gap {r['gap_before']:.3g} -> {r['gap_after']:.3g} "
        f"({r['wall_s']:.1f} s).",
        "",
        "The gap of a signal is max(0, chi2/dof - 1) of its residuals against the model's "
        "prediction, normalised by the model's own noise: 0 when the model explains it.",
        "",
        "## Effects",
        "",
    ]
    if not r["effects"]:
        lines.append("None named.")
    for e in r["effects"]:
        params = ", ".join(
            f"{k} = {v:.4g} +- {e['uncertainty'].get(k, float('nan')):.2g}"
            for k, v in e["parameters"].items()
        )
        lines += [
            f"### {e['name']}: {params or '(on)'}",
            "",
            f"gap {e['gap_before']:.3g} -> {e['gap_after']:.3g}. {e['evidence']}.",
            "",
        ]
    lines += ["## Unexplained", ""]
    if not r["unexplained"]:
        lines.append("Nothing: every signal agrees with the model within its noise.")
    for u in r["unexplained"]:
        lines.append(f"- **{u['signal']}**: {u['condition']}; {u['size']}")
    lines += ["", "## Signals", "", "| signal | gap before | gap after |", "|---|---|---|"]
    for n, s in r["signals"].items():
        after = "n/a" if s["after"] is None else f"{s['after']:.3g}"
        lines.append(f"| {n} | {s['before']:.3g} | {after} |")
    lines += ["", "## Reference", "", f"source: {r['reference']['source']}"]
    if "note" in r["reference"]:
        lines.append(f"; {r['reference']['note']}")
    for d in r["reference"]["drives"]:
        lines.append(f"- {json.dumps(d)}")
    lines += ["", "## Drives", ""]
    for d in r["datasets"]:
        dmg = {k: v for k, v in d["damage"].items() if v}
        lines.append(
            f"- {d['path']}: {d['duration_s']} s, {d['scans']} scans, standstill "
            f"{d['standstill_s']} s, damage: {dmg or 'none'}"
        )
        if d["standstill_s"] < 1.0:
            lines.append(
                "  (little standstill: record a few seconds standing at the start and the end, "
                "it anchors the gyro)"
            )
    if extra.get("rounds"):
        lines += ["", "## Selection rounds (2 dlogL of every candidate)", ""]
        for k, rd in enumerate(extra["rounds"], 1):
            lines.append(f"{k}. " + ", ".join(f"{n} {v}" for n, v in rd.items()))
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(lines) + "\n"


def write_plots(res: Result, out_dir: Path) -> list[str]:
    """Residual vs explaining variable per signal (before/after), the gaps, the trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[str] = []
    names = list(res.before)
    fig, axes = plt.subplots(len(names), 2, figsize=(10, 2.6 * len(names)), squeeze=False)
    for row, n in enumerate(names):
        b = res.before[n]
        a = res.after.get(n)
        key, _ = _condition(b)
        key = key.split(" ")[0] if key.split(" ")[0] in b.x else next(iter(b.x), "")
        for col, (r, title) in enumerate(((b, "before"), (a, "after"))):
            ax = axes[row][col]
            if r is None or key not in r.x:
                ax.set_visible(False)
                continue
            ax.plot(r.x[key], r.raw, ".", ms=2)
            ax.axhline(0, color="k", lw=0.5)
            ax.set_title(f"{n} {title} (gap {r.gap:.3g})", fontsize=9)
            ax.set_xlabel(key, fontsize=8)
            ax.set_ylabel(r.unit, fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "residuals.png", dpi=80)
    plt.close(fig)
    written.append("residuals.png")

    fig, ax = plt.subplots(figsize=(7, 3))
    xs = np.arange(len(names))
    ax.bar(xs - 0.2, [res.before[n].gap for n in names], 0.4, label="before")
    ax.bar(xs + 0.2, [res.after[n].gap if n in res.after else 0 for n in names], 0.4,
           label="after")  # fmt: skip
    ax.set_xticks(xs, names, rotation=30, fontsize=8)
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_ylabel("gap")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "gaps.png", dpi=80)
    plt.close(fig)
    written.append("gaps.png")

    refs = res.context.references(res.model)
    fig, axs = plt.subplots(1, len(refs), figsize=(6 * len(refs), 5), squeeze=False)
    for ax, d, ref in zip(axs[0], res.drives, refs):
        if d.world is not None:
            for x1, y1, x2, y2 in d.world.walls:
                ax.plot([x1, x2], [y1, y2], "k-", lw=1)
        ax.plot(ref.pose[:, 0], ref.pose[:, 1], "b-", lw=0.8, label=f"reference ({ref.source})")
        ok = ref.scan_ok
        ax.plot(ref.scan_pose[ok, 0], ref.scan_pose[ok, 1], "r.", ms=2, label="localised scans")
        ax.set_aspect("equal")
        ax.set_title(d.name, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "trajectory.png", dpi=80)
    plt.close(fig)
    written.append("trajectory.png")
    return written


__all__ = ["LidarParams", "Result", "calibrate", "write_outputs"]
