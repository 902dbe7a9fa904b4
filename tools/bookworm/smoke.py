"""Compatibility smoke run on the car's library versions (numba 0.56 / numpy 1.24 ...).

Run by tools/bookworm/check.py (Debian's python3 on amd64) and tools/armhf/armhf.py (the same
packages on armhf under qemu-arm).  Prints one JSON line per stage, the last one the summary;
exit status 0 when every stage that could run passed.

Stages:

1. ``versions``: interpreter, machine, numba/llvmlite/numpy/pyzmq/libzmq/psutil/python-can/
   msgpack/cantools versions and the CPU LLVM compiles for;
2. ``kernel``: a function decorated with ``carslam.jit.kernel`` (cache=True, nogil=True, the
   numpy error model) compiles, runs, and releases the GIL (two threads run it at once);
3. ``slam``: ``carslam.mapping.filter.SlamFilter`` maps a synthetic 8 m x 6 m room from 360-bin
   scans while the robot drives 1 m forward with slightly wrong odometry, and must end within
   0.15 m / 3 degrees of the true pose, and reports the SLAM kernels' backend (``aot`` when
   ``$CARSLAM_AOT_DIR`` or the package holds a fresh AOT module, else ``jit``).  Skipped (not
   failed) while the SLAM package lacks the filter.

``--versions-only`` prints only stage 1 (as the single line).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import platform
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOM_W_M, ROOM_H_M = 8.0, 6.0


def versions() -> dict[str, Any]:
    info: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "executable": sys.executable,
    }
    for name, module in (
        ("numba", "numba"),
        ("llvmlite", "llvmlite"),
        ("numpy", "numpy"),
        ("pyzmq", "zmq"),
        ("psutil", "psutil"),
        ("python-can", "can"),
        ("msgpack", "msgpack"),
        ("cantools", "cantools"),
    ):
        try:
            mod = importlib.import_module(module)
            ver = getattr(mod, "__version__", None) or getattr(mod, "version", "?")
            info[name] = ".".join(map(str, ver)) if isinstance(ver, tuple) else str(ver)
        except Exception as exc:  # report, do not crash: this is a diagnostic
            info[name] = f"unavailable: {type(exc).__name__}: {exc}"
    try:
        import carslam

        info["carslam_from"] = str(Path(carslam.__file__).parent)
    except ImportError as exc:
        info["carslam_from"] = f"unavailable: {exc}"
    try:
        import zmq

        info["libzmq"] = zmq.zmq_version()
    except ImportError:
        pass
    try:
        import llvmlite.binding as llvm

        info["llvm_cpu"] = llvm.get_host_cpu_name()
    except Exception as exc:
        info["llvm_cpu"] = f"unavailable: {exc}"
    return info


def kernel_stage() -> dict[str, Any]:
    from carslam.jit import kernel

    @kernel
    def ray_sum(angles_rad: np.ndarray, x_m: float, y_m: float) -> float:
        total = 0.0
        for i in range(angles_rad.shape[0]):
            c = math.cos(angles_rad[i])
            s = math.sin(angles_rad[i])
            tx = (ROOM_W_M - x_m) / c if c > 1e-12 else (-x_m / c if c < -1e-12 else 1e9)
            ty = (ROOM_H_M - y_m) / s if s > 1e-12 else (-y_m / s if s < -1e-12 else 1e9)
            total += min(tx, ty)
        return total

    angles = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
    t0 = time.perf_counter()
    got = ray_sum(angles, 2.0, 3.0)
    compile_s = time.perf_counter() - t0
    want = float(np.sum(_room_ranges(angles, 2.0, 3.0)))
    results: list[float] = []
    threads = [
        threading.Thread(target=lambda: results.append(ray_sum(angles, 2.0, 3.0))) for _ in range(2)
    ]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    ok = abs(got - want) < 1e-6 * want and results == [got, got]
    return {"stage": "kernel", "ok": ok, "compile_s": round(compile_s, 2), "value": got}


def _room_ranges(angles_rad: np.ndarray, x_m: float, y_m: float) -> np.ndarray:
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 1e-12, (ROOM_W_M - x_m) / c, np.where(c < -1e-12, -x_m / c, np.inf))
        ty = np.where(s > 1e-12, (ROOM_H_M - y_m) / s, np.where(s < -1e-12, -y_m / s, np.inf))
    return np.minimum(tx, ty)


def slam_stage(n_scans: int = 21, particles: int = 8) -> dict[str, Any]:
    try:
        from carslam.config import build
        from carslam.mapping.config import SlamConfig
        from carslam.mapping.filter import SlamFilter
        from carslam.sensor.types import BinStatus, LaserScan, OdometryPose
    except ImportError as exc:
        return {"stage": "slam", "ok": True, "skipped": f"SLAM filter not available: {exc}"}
    rng = np.random.default_rng(7)
    config = build(SlamConfig, {"particles": particles, "particles_max": max(particles, 8)})
    angles = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
    x0_m, y0_m, step_m = 2.0, 3.0, 0.05
    t0 = time.perf_counter()
    with SlamFilter(config, seed=1) as slam:
        upd = None
        for k in range(n_scans):
            x_m = x0_m + k * step_m  # truth: straight along +x
            ranges = _room_ranges(angles, x_m, y0_m) + rng.normal(0.0, 0.01, angles.shape)
            scan = LaserScan(
                t_s=k / 5.5,
                ranges_m=ranges,
                status=np.full(angles.shape, int(BinStatus.HIT), dtype=np.uint8),
                angle_min_rad=0.0,
                angle_increment_rad=float(angles[1]),
            )
            # odometry reads 10 % long: the matcher has to correct it
            odom = OdometryPose(t_s=k / 5.5, x_m=1.1 * k * step_m, y_m=0.0, yaw_rad=0.0)
            upd = slam.process(scan, odom)
        assert upd is not None
        pose = [float(v) for v in upd.pose]
    elapsed_s = time.perf_counter() - t0
    from carslam import jit

    backend = jit.backend_info("carslam.mapping.kernels")
    travelled_m = (n_scans - 1) * step_m
    err_m = math.hypot(pose[0] - travelled_m, pose[1])
    ok = err_m < 0.15 and abs(pose[2]) < math.radians(3.0)
    return {
        "stage": "slam",
        "ok": ok,
        "scans": n_scans,
        "particles": particles,
        "final_pose": [round(v, 4) for v in pose],
        "true_pose": [travelled_m, 0.0, 0.0],
        "error_m": round(err_m, 4),
        "elapsed_s": round(elapsed_s, 2),
        "kernel_backend": backend["backend"],
        "kernel_backend_reason": backend["reason"],
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="numba 0.56 / numpy 1.24 compatibility smoke")
    parser.add_argument("--versions-only", action="store_true")
    args = parser.parse_args(argv)
    info = versions()
    if args.versions_only:
        print(json.dumps(info))
        return 0
    print(json.dumps({"stage": "versions", **info}), flush=True)
    results = []
    for stage in (kernel_stage, slam_stage):
        try:
            res = stage()
        except Exception as exc:
            res = {"stage": stage.__name__, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(res), flush=True)
        results.append(res)
    ok = all(r["ok"] for r in results)
    print(json.dumps({"stage": "summary", "ok": ok, "versions": info, "results": results}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
