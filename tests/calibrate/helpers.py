"""Drives with hidden effects for the calibrate tests (and bench/calibrate.py).

:func:`simulate` records a drive of the reference car with the given catalogue effects
(:func:`carslam.sim.runner.run_offline`, as ``carslam sim --offline --record`` does);
:func:`draw_effect` draws an effect's magnitude at random from the ranges a real car shows
(the issue's table); :func:`nonlinear_gyro` rewrites a recording's gyro into one outside the
catalogue (``w + 0.002 w |w|``, deg/s).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from carslam.sim.drives import load_drive
from carslam.sim.effects import make_effect
from carslam.sim.model import CarModel
from carslam.sim.runner import run_offline
from carslam.sim.world import load_world

#: tours of 90-150 s (office and medium are shorter)
WORLDS = ("small", "large")


def _sign(rng: np.random.Generator) -> float:
    return 1.0 if rng.random() < 0.5 else -1.0


def draw_effect(name: str, rng: np.random.Generator) -> dict[str, float]:
    """Random parameters in the range a real car shows (docs/calibrate.md, "Tests")."""
    u = rng.uniform
    if name == "gyro_bias":
        return {"bias_dps": _sign(rng) * u(0.3, 3.0)}
    if name == "gyro_scale":
        s = u(0.01, 0.05)
        return {"scale": 1.0 + _sign(rng) * s}
    if name == "gyro_bias_drift":
        return {"drift_dps_per_min": _sign(rng) * u(0.2, 1.0)}
    if name == "encoder_scale":
        return {"scale": u(0.3, 0.9) if rng.random() < 0.5 else u(1.1, 1.5)}
    if name == "wheel_slip":
        return {"slip_s": u(0.05, 0.2)}
    if name == "velocity_lag":
        return {"tau_s": u(0.6, 1.5)}
    if name == "steering_offset":
        return {"offset_deg": _sign(rng) * u(1.5, 5.0)}
    if name == "steering_lag":
        return {"tau_s": u(0.25, 0.6)}
    if name == "lidar_yaw_offset":
        return {"offset_deg": _sign(rng) * u(1.5, 5.0)}
    if name == "lidar_range_bias":
        return {"bias_m": _sign(rng) * u(0.02, 0.1)}
    if name == "lidar_latency":
        return {"latency_s": u(0.03, 0.12)}
    if name == "lidar_incidence_dropout":
        return {"threshold_deg": u(30.0, 60.0), "slope": u(0.5, 1.0)}
    if name == "lidar_range_dropout":
        return {"start_m": u(2.0, 6.0), "slope": u(0.5, 1.0)}
    if name == "motion_skew":
        return {}
    raise ValueError(name)


def simulate(
    out: Path,
    world: str = "small",
    effects: dict[str, dict[str, float]] | None = None,
    seed: int = 0,
    faults: str | None = None,
    duration_s: float | None = None,
) -> Path:
    """Record the tour of ``world`` with ``effects`` into ``out``; returns ``out``."""
    w = load_world(world)
    model = CarModel.from_profile("noisy", [make_effect(n, p) for n, p in (effects or {}).items()])
    run_offline(w, model, load_drive(world, model.car), seed=seed, out_dir=out, faults=faults,
                duration_s=duration_s, progress=False)  # fmt: skip
    return out


def nonlinear_gyro(src: Path, dst: Path, k: float = 0.002) -> Path:
    """A copy of the recording whose gyro reads ``g + k g |g|`` (deg/s): outside the catalogue.

    Each ODOMETRY frame is decoded and encoded again (same counter, new CRC)."""
    from firmware_protocol.codec import decode, encode
    from firmware_protocol.frames import Odometry
    from firmware_protocol.recording import format_candump_line, parse_candump_line

    dst.mkdir(parents=True, exist_ok=True)
    for name in ("world.json", "meta.json", "truth.csv"):
        if (src / name).is_file():
            (dst / name).write_bytes((src / name).read_bytes())
    lines = []
    for line in (src / "can.log").read_text().splitlines():
        msg = parse_candump_line(line)
        if msg is not None and msg.arbitration_id == Odometry.FRAME_ID and not msg.is_error_frame:
            f: Any = decode(msg)
            g = f.gyro_z / 131.0
            g2 = g + k * g * abs(g)
            new = dataclasses.replace(f, gyro_z=max(-32768, min(32767, round(g2 * 131.0))))
            msg = encode(new, timestamp=msg.timestamp)
            line = format_candump_line(msg, "can0", keep_msg_channel=False)
        lines.append(line)
    (dst / "can.log").write_text("\n".join(lines) + "\n")
    return dst


def rel_error(got: float, want: float) -> float:
    return abs(got - want) / max(abs(want), 1e-12)


#: parameters whose size is their distance from the no-effect value
NEUTRAL = {("gyro_scale", "scale"): 1.0}


def param_error(name: str, param: str, got: float, want: float) -> float:
    zero = NEUTRAL.get((name, param), 0.0)
    return rel_error(got - zero, want - zero)


def check_found(report: dict[str, Any], effects: dict[str, dict[str, float]]) -> None:
    named = {e["name"]: e for e in report["effects"]}
    assert report["verdict"] == "effects_found", report
    assert set(named) == set(effects), (sorted(named), report["unexplained"])
    for name, params in effects.items():
        for k, v in params.items():
            got = named[name]["parameters"][k]
            tol = 0.25 if k == "slope" else 0.10
            assert param_error(name, k, got, v) <= tol, (name, k, got, v)
        assert named[name]["evidence"]
    assert report["gap_after"] <= 0.2 * report["gap_before"], report["signals"]


__all__ = [
    "WORLDS", "check_found", "draw_effect", "math", "nonlinear_gyro", "param_error",
    "rel_error", "simulate",
]  # fmt: skip
