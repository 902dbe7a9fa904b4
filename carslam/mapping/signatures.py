"""The exported signatures of the kernels compiled ahead of time (the SLAM core's and the
explorer's): declared once, beside the SLAM kernels (a leaf module).

:mod:`carslam.jit` (the runtime: which backend, the AOT module's stamp, checking a call's
arguments) and :mod:`carslam.aot` (the build tool) both read :data:`EXPORTS`; this module
imports nothing of carslam, so neither imports the other to get them.
"""

from __future__ import annotations

from dataclasses import dataclass

#: numba types of the kernels' arguments (C-contiguous arrays, as the filter passes them).
#: Every kernel that Python code calls must be listed in EXPORTS (a test checks the callers in
#: carslam/): any other kernel is JIT-compiled when called, which loads numba.  An
#: export the module does not define (yet) is skipped by the build.
TILES = "float32[:, :, :, ::1]"
TABLE = "int32[:, ::1]"
TABLES = "int32[:, :, ::1]"
I32_1D = "int32[::1]"
I64_1D = "int64[::1]"
U8_1D = "uint8[::1]"
F64_1D = "float64[::1]"
F64_2D = "float64[:, ::1]"
F64_3D = "float64[:, :, ::1]"
F32_3D = "float32[:, :, ::1]"
I32_2D = "int32[:, ::1]"
I64 = "int64"
F64 = "float64"
B_2D = "bool_[:, ::1]"
F32_3D = "float32[:, :, ::1]"
U8_3D = "uint8[:, :, ::1]"


@dataclass(frozen=True)
class KernelExport:
    """One exported kernel: numba result type and argument types."""

    result: str
    args: tuple[str, ...]

    def signature(self) -> str:
        return f"{self.result}({', '.join(self.args)})"


@dataclass(frozen=True)
class AotModule:
    """The extension module built for a kernel module and its exported kernels."""

    extension: str
    kernels: dict[str, KernelExport]


EXPORTS: dict[str, AotModule] = {
    "carslam.mapping.kernels": AotModule(
        "_kernels_aot",
        {
            "pose_loglik": KernelExport(
                "Tuple((float64, int64))",
                (TILES, TABLE, I64, I64, I64, F64_1D, F64_2D, F64_2D, F64_1D),
            ),
            "match_particles": KernelExport(
                "none",
                (
                    *(TILES, TABLES, I64, I64, I64, I64, I64),
                    *(F64_2D, F64_2D, F64_2D, F64_1D),
                    *(F64_2D, F64_3D, F64_1D, I64_1D),
                ),
            ),
            "integrate_scans": KernelExport(
                "int64",
                (
                    *(TILES, I32_1D, I32_1D, I64_1D, TABLES, I64, I64, I64, F64),
                    *(F64_2D, F64_1D, F64_2D, U8_1D, I64),
                ),
            ),
            "low_variance_indices": KernelExport(I64_1D, (F64_1D, I64, F64)),
            "bnb_search": KernelExport(F64, (F32_3D, I32_2D, I32_2D, I64, F64, F64_1D, F64_1D)),
            "capture_search": KernelExport(
                F64,
                (
                    *(TILES, TABLE, I64, I64, I64, F64_1D, F64_2D, F64_2D, F64_1D),
                    *(F64, F64, F64, F64, F64_1D),
                ),
            ),
            "match_information": KernelExport(
                I64, (TILES, TABLE, I64, I64, I64, F64_1D, F64_2D, F64_2D, F64_1D, F64_2D)
            ),
        },
    ),
    # the explorer's kernels (costmap, frontier distances, the planner's search): a daemon
    # with [explore] enabled imports no numba either
    "carslam.explore.kernels": AotModule(
        "_explore_kernels_aot",
        {
            "obstacle_distance": KernelExport("none", (B_2D, F64_2D)),
            "geodesic": KernelExport(I64, (B_2D, I64, I64, I64, F64_2D)),
            "hybrid_astar": KernelExport(
                I64,
                (
                    *(F64_2D, F64, F64, F64, F64_2D, F64_3D, F64_1D, F64_1D, F64_1D),
                    *(F64, F64, F64, F64, F64, F64, F64, F64, F64, F64),
                    *(I64, F64, F64, F64, I64),
                    *(F64_2D, F32_3D, U8_3D, F64_1D, I64_1D, I64_1D),
                ),
            ),
        },
    ),
}
