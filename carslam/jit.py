"""The one place that sets numba's flags, and the choice between JIT and ahead-of-time kernels.

Every kernel is declared with :func:`kernel`: ``cache=True`` (a restart does not recompile;
``NUMBA_CACHE_DIR`` chooses where), ``nogil=True`` (multi-core = kernels on threads) and the
numpy error model.  ``parallel=True`` is never used: numba does not support it on 32-bit ARM, the
car's i.MX6.  Kernels must stay compatible with numba 0.56 / numpy 1.24 (Debian bookworm).

Backends. A kernel module listed in :data:`carslam.mapping.signatures.EXPORTS` (the SLAM core,
``carslam.mapping.kernels``, and the explorer's, ``carslam.explore.kernels``) can also run
from an extension module compiled ahead of time by
``python -m carslam.aot build`` (numba's ``pycc``, with the same flags, the GIL released). Such
a module needs neither numba nor LLVM at run time, which is what keeps ``carslam map`` and the
daemon small: importing numba and linking cached kernels costs far more memory than the AOT
module (measured in docs/slam.md, "Kernel backends", **Memory**). When the first kernel of such
a module is decorated, :func:`kernel` looks for the module (``$CARSLAM_AOT_DIR`` first, then
next to the kernels' source) and uses it only if its embedded stamp matches: a fingerprint
(CRC-32 + Adler-32) of the kernels' source file, the exported signatures, the numba and numpy
versions and the CPU model (:func:`expected_stamp`); a stale module is ignored with one warning,
and the module's kernels are JIT-compiled as always. The exported kernels become
:class:`AotKernel` objects that check their arguments against the exported signature (dtype,
ndim, layout, scalar kinds) and hand any call that does not fit to a JIT twin compiled on
demand, so a call never gets a result the JIT would not give. Helper kernels that are not
exported (called only from other kernels) become :class:`LazyKernel` objects, compiled only if
Python code calls them. Nothing imports numba unless a kernel is JIT-compiled.

``CARSLAM_KERNELS`` chooses: ``auto`` (default: AOT when a fresh module is found), ``jit``
(never AOT) or ``aot`` (AOT or an ImportError saying why).  With ``NUMBA_DISABLE_JIT=1`` the
decorated functions run as plain Python (the AOT module is not used), which is how coverage and
the pure-Python twins are exercised.  The backend of a module is :func:`backend` (and its
``BACKEND`` attribute): ``"aot"``, ``"jit"`` or ``"python"``.
"""

from __future__ import annotations

import functools
import importlib.machinery
import importlib.util
import logging
import os
import platform
import re
import sys
import threading
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FunctionType, ModuleType
from typing import Any, TypeVar, overload

import numpy as np

log = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., Any])

JIT_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}
#: the extra numba option of a helper kernel declared with ``@kernel(inline=True)``: numba
#: inlines its IR into every kernel that calls it (no call; see :func:`kernel`)
INLINE_OPTIONS: dict[str, Any] = {"inline": "always"}

#: environment: auto | jit | aot
ENV_BACKEND = "CARSLAM_KERNELS"
#: environment: a directory searched first for AOT modules (and the default build output)
ENV_AOT_DIR = "CARSLAM_AOT_DIR"
BACKENDS = ("auto", "jit", "aot")
#: version of the stamp layout below; a module built with another one is stale
AOT_FORMAT = 2
#: the AOT module's ``aot_stamp(k)`` returns field k of the stamp, in this order
STAMP_FIELDS = ("format", "source", "exports", "numba", "numpy", "machine")


# -- stamps -------------------------------------------------------------------------------------


def hash63(data: bytes) -> int:
    """A non-negative int64 fingerprint of ``data``: CRC-32 and Adler-32 (with the length).

    Not cryptographic - it tells an edited source from the one a module was built from.
    (``hashlib`` is avoided: it loads OpenSSL, ~3.5 MB of RSS, into every process.)
    """
    crc = zlib.crc32(data)
    adler = zlib.adler32(data, len(data) & 0xFFFF)
    return ((crc << 32) | adler) >> 1


def pack_version(version: str | None) -> int:
    """``"0.56.4"`` -> 56004 (major * 10^6 + minor * 10^3 + patch); -1 when unknown."""
    if not version:
        return -1
    m = re.match(r"(\d+)(?:\.(\d+))?(?:\.(\d+))?", version)
    if m is None:
        return -1
    major, minor, patch = (int(g) if g else 0 for g in m.groups())
    return major * 1_000_000 + minor * 1_000 + patch


def dist_version(name: str) -> str | None:
    """Installed version of package ``name`` (without importing it), None if absent.

    Read from the name of its ``<name>-<version>.dist-info`` / ``.egg-info`` next to the
    package (pip and Debian both install one); ``importlib.metadata`` (~3 MB of imports) only
    if there is none.
    """
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        spec = None
    if spec is None or spec.origin is None:
        return None
    site = Path(spec.origin).resolve().parent.parent
    try:
        entries = sorted(e.name for e in site.iterdir())
    except OSError:
        entries = []
    for entry in entries:
        for suffix in (".dist-info", ".egg-info"):
            if entry.lower().startswith(name.lower() + "-") and entry.endswith(suffix):
                return entry[len(name) + 1 : -len(suffix)].split("-")[0]
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def machine_fingerprint() -> int:
    """The CPU the AOT code was tuned for: architecture + the CPU model lines of /proc/cpuinfo.

    The build targets the host CPU (like the JIT), so a module copied to another CPU model
    could use instructions it lacks; such a module is treated as stale.
    """
    parts = [platform.machine()]
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        parts.append(platform.processor())
    else:
        keys = ("model name", "cpu family", "model", "vendor_id", "cpu part", "cpu implementer")
        for line in text.splitlines():
            if not line.strip():
                break  # the first processor's block is enough
            key = line.split(":", 1)[0].strip().lower()
            if key in keys:
                parts.append(line.strip())
    return hash63("\n".join(parts).encode())


def exports_text(module_name: str) -> str:
    """The exported signatures of ``module_name`` as text (hashed into the stamp)."""
    from carslam.mapping.signatures import EXPORTS

    spec = EXPORTS[module_name]
    lines = [spec.extension]
    lines += [f"{name}: {sig.signature()}" for name, sig in sorted(spec.kernels.items())]
    return "\n".join(lines)


def expected_stamp(module_name: str, source: bytes) -> tuple[int, ...]:
    """The stamp a fresh AOT module of ``module_name`` built from ``source`` has here."""
    return (
        AOT_FORMAT,
        hash63(source),
        hash63(exports_text(module_name).encode()),
        pack_version(dist_version("numba")),
        pack_version(np.__version__),
        machine_fingerprint(),
    )


# -- registry and per-module state --------------------------------------------------------------


@dataclass
class ModuleKernels:
    """The kernels of one module and the backend chosen for it."""

    name: str
    backend: str  #: "aot", "jit" or "python"
    reason: str  #: why this backend (the stale-module message, "forced by ...", ...)
    extension: ModuleType | None = None  #: the AOT module in use
    extension_path: Path | None = None
    functions: dict[str, FunctionType] = field(default_factory=dict)  #: name -> Python function
    inline: set[str] = field(default_factory=set)  #: the helper kernels numba inlines
    _jit: dict[str, Any] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def jit_dispatcher(self, name: str) -> Any:
        """The numba dispatcher of kernel ``name``, compiled on demand (AOT mode only).

        The module's own globals hold the AOT/lazy objects, which numba cannot call from a
        kernel; so the JIT twins are copies of the functions over a globals dict in which
        every kernel name is its dispatcher.
        """
        with self._lock:
            if not self._jit:
                numba = _import_numba()
                module = sys.modules[self.name]
                scope = dict(module.__dict__)
                for fname, func in self.functions.items():
                    twin = FunctionType(
                        func.__code__, scope, func.__name__, func.__defaults__, func.__closure__
                    )
                    twin.__qualname__ = func.__qualname__
                    twin.__module__ = func.__module__
                    twin.__doc__ = func.__doc__
                    self._jit[fname] = numba.njit(**jit_options(fname in self.inline))(twin)
                scope.update(self._jit)
            return self._jit[name]


_MODULES: dict[str, ModuleKernels] = {}
_STATE_LOCK = threading.RLock()


def _import_numba() -> Any:
    import numba

    return numba


def jit_disabled() -> bool:
    return os.environ.get("NUMBA_DISABLE_JIT", "0").strip() not in ("", "0")


def requested_backend() -> str:
    """``$CARSLAM_KERNELS`` (auto, jit or aot); a bad value raises ValueError naming it."""
    value = os.environ.get(ENV_BACKEND, "auto").strip().lower() or "auto"
    if value not in BACKENDS:
        raise ValueError(f"{ENV_BACKEND}={value!r}: expected one of {', '.join(BACKENDS)}")
    return value


def aot_dirs(module_name: str) -> list[Path]:
    """Where the AOT module of ``module_name`` is looked for: $CARSLAM_AOT_DIR, then the
    directory of the kernels' source."""
    out = []
    env = os.environ.get(ENV_AOT_DIR, "").strip()
    if env:
        out.append(Path(env).expanduser())
    module = sys.modules.get(module_name)
    src = getattr(module, "__file__", None)
    if src:
        out.append(Path(src).resolve().parent)
    return out


def extension_files(directory: Path, extension: str) -> list[Path]:
    """The files ``extension<suffix>`` in ``directory`` for this interpreter's suffixes."""
    return [
        directory / (extension + suffix)
        for suffix in importlib.machinery.EXTENSION_SUFFIXES
        if (directory / (extension + suffix)).is_file()
    ]


def load_extension(path: Path, package: str) -> ModuleType:
    """Import the extension module file ``path`` (its init function names the module)."""
    name = path.name.split(".", 1)[0]
    spec = importlib.util.spec_from_file_location(f"{package}.{name}", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path}: not an importable extension module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_stamp(extension: ModuleType) -> tuple[int, ...]:
    """The stamp embedded in an AOT module (one int64 per :data:`STAMP_FIELDS`)."""
    stamp = extension.aot_stamp
    return tuple(int(stamp(k)) for k in range(len(STAMP_FIELDS)))


def stale_reason(found: tuple[int, ...], want: tuple[int, ...]) -> str | None:
    """Why a module with stamp ``found`` cannot stand for the kernels (None: it can)."""
    if found[0] != want[0]:
        return f"stamp format {found[0]}, expected {want[0]}"
    words = {
        "source": "built from a different kernels source",
        "exports": "built with different exported signatures",
        "numba": "built with another numba version",
        "numpy": "built with another numpy version",
        "machine": "built on another CPU model",
    }
    diffs = [
        words[name]
        for name, a, b in zip(STAMP_FIELDS, found, want)
        if name in words and a != b and not (name == "numba" and b == -1)
    ]
    return "; ".join(diffs) or None


def find_aot(module_name: str, source: bytes) -> tuple[ModuleType | None, Path | None, str]:
    """The fresh AOT module of ``module_name``, its path and why; ``(None, None, reason)``."""
    from carslam.mapping.signatures import EXPORTS

    spec = EXPORTS[module_name]
    want = expected_stamp(module_name, source)
    package = module_name.rpartition(".")[0]
    reasons = []
    for directory in aot_dirs(module_name):
        for path in extension_files(directory, spec.extension):
            try:
                ext = load_extension(path, package)
                found = read_stamp(ext)
            except (ImportError, AttributeError, OSError, TypeError, ValueError) as exc:
                reasons.append(f"{path}: cannot load ({exc})")
                continue
            why = stale_reason(found, want)
            if why is None:
                skipped = f" (skipped: {' | '.join(reasons)})" if reasons else ""
                return ext, path, f"{path}: stamp matches{skipped}"
            reasons.append(f"{path}: {why}")
    if not reasons:
        where = ", ".join(str(d) for d in aot_dirs(module_name)) or "nowhere"
        return None, None, f"no {spec.extension} module in {where}"
    return None, None, "stale: " + " | ".join(reasons)


def _module_state(module_name: str) -> ModuleKernels:
    with _STATE_LOCK:
        state = _MODULES.get(module_name)
        if state is None:
            state = _choose_backend(module_name)
            _MODULES[module_name] = state
            module = sys.modules.get(module_name)
            if module is not None and module_name.startswith("carslam."):
                module.BACKEND = state.backend  # type: ignore[attr-defined]
        return state


def _choose_backend(module_name: str) -> ModuleKernels:
    from carslam.mapping.signatures import EXPORTS

    if jit_disabled():
        return ModuleKernels(module_name, "python", "NUMBA_DISABLE_JIT is set")
    requested = requested_backend()
    if module_name not in EXPORTS:
        if requested == "aot":
            log.debug("%s has no AOT exports: JIT", module_name)
        return ModuleKernels(module_name, "jit", "no AOT exports for this module")
    if requested == "jit":
        return ModuleKernels(module_name, "jit", f"forced by {ENV_BACKEND}=jit")
    module = sys.modules.get(module_name)
    src = getattr(module, "__file__", None)
    try:
        source = Path(src).read_bytes() if src else None
    except OSError as exc:
        source = None
        src = f"{src} ({exc})"
    if source is None:
        why = f"source of {module_name} not readable: {src}"
        ext, path = None, None
    else:
        ext, path, why = find_aot(module_name, source)
    if ext is None:
        if requested == "aot":
            raise ImportError(
                f"{ENV_BACKEND}=aot but {module_name} has no usable AOT module: {why}"
            )
        if why.startswith("stale"):
            log.warning(
                "%s: ignoring the AOT kernels (%s); using the JIT. Rebuild with "
                "`python -m carslam.aot build`",
                module_name,
                why,
            )
        return ModuleKernels(module_name, "jit", why)
    return ModuleKernels(module_name, "aot", why, extension=ext, extension_path=path)


def backend(module_name: str) -> str:
    """The backend of a kernel module: "aot", "jit" or "python"; "none" while it has no
    kernels (importing the module decides)."""
    state = _MODULES.get(module_name)
    return state.backend if state is not None else "none"


def backend_info(module_name: str) -> dict[str, Any]:
    """Backend, reason and AOT module path of a kernel module (for stats and ``status``)."""
    state = _MODULES.get(module_name)
    if state is None:
        return {"backend": "none", "reason": "module not imported", "path": None}
    path = str(state.extension_path) if state.extension_path is not None else None
    return {"backend": state.backend, "reason": state.reason, "path": path}


# -- argument checks of AOT kernels -------------------------------------------------------------

_SCALARS: dict[str, Callable[[Any], bool]] = {
    "int64": lambda v: (type(v) is int) or isinstance(v, np.int64),
    "float64": lambda v: isinstance(v, float),  # np.float64 is a float
    "boolean": lambda v: isinstance(v, bool | np.bool_),
}
_ARRAY = re.compile(r"^(\w+)\[([:, 1]*)\]$")


def arg_check(spec: str) -> Callable[[Any], bool]:
    """A predicate: does a value have numba type ``spec`` exactly (as the JIT would type it)?

    ``spec`` is a scalar (``int64``, ``float64``, ``boolean``) or an array in numba's syntax,
    ``float32[:, :, ::1]`` (C-contiguous) or ``float64[:, :]`` (any layout).  Arrays must be
    aligned, writeable (numba types read-only arrays differently) and of native byte order.
    """
    spec = spec.replace(" ", "")
    if spec in _SCALARS:
        return _SCALARS[spec]
    m = _ARRAY.match(spec)
    if m is None:
        raise ValueError(f"unsupported AOT argument type {spec!r}")
    dtype = np.dtype(m.group(1))
    dims = m.group(2).split(",")
    ndim = len(dims)
    contiguous = dims[-1] == "::1"

    def check(v: Any) -> bool:
        if not isinstance(v, np.ndarray) or v.dtype != dtype or v.ndim != ndim:
            return False
        flags = v.flags
        return bool(flags.aligned and flags.writeable and (flags.c_contiguous or not contiguous))

    return check


class AotKernel:
    """An exported kernel running from the AOT module; calls that do not fit its signature
    go to a JIT twin (with one warning), so results never depend on the backend."""

    def __init__(self, state: ModuleKernels, func: FunctionType, aot: Callable[..., Any]):
        from carslam.mapping.signatures import EXPORTS

        sig = EXPORTS[state.name].kernels[func.__name__]
        self._state = state
        self._aot = aot
        self._checks = tuple(arg_check(a) for a in sig.args)
        self.signature = sig.signature()
        self.py_func = func
        self.fallback_calls = 0
        functools.update_wrapper(self, func)

    @property
    def aot(self) -> Callable[..., Any]:
        """The AOT function itself (no argument checks: wrong types give wrong results)."""
        return self._aot

    @property
    def jit(self) -> Any:
        """The JIT twin (numba dispatcher, compiled on first use)."""
        return self._state.jit_dispatcher(self.py_func.__name__)

    def fits(self, *args: Any) -> bool:
        """Whether these arguments match the exported signature."""
        return len(args) == len(self._checks) and all(
            check(a) for check, a in zip(self._checks, args)
        )

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if not kwargs and self.fits(*args):
            return self._aot(*args)
        self.fallback_calls += 1
        if self.fallback_calls == 1:
            log.warning(
                "%s.%s: arguments do not fit the AOT signature %s; this call and others like "
                "it use the JIT",
                self._state.name,
                self.py_func.__name__,
                self.signature,
            )
        return self.jit(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<AotKernel {self._state.name}.{self.py_func.__name__} {self.signature}>"


class LazyKernel:
    """A helper kernel of an AOT module that is not exported: JIT-compiled on first call."""

    def __init__(self, state: ModuleKernels, func: FunctionType):
        self._state = state
        self.py_func = func
        functools.update_wrapper(self, func)

    @property
    def jit(self) -> Any:
        return self._state.jit_dispatcher(self.py_func.__name__)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if not self._state._jit:
            log.warning(
                "%s.%s is not in the AOT module (carslam.mapping.signatures.EXPORTS): "
                "JIT-compiling the module's kernels for it, which loads numba",
                self._state.name,
                self.py_func.__name__,
            )
        return self.jit(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<LazyKernel {self._state.name}.{self.py_func.__name__}>"


def jit_options(inline: bool = False) -> dict[str, Any]:
    """numba's options for a kernel: :data:`JIT_OPTIONS`, with :data:`INLINE_OPTIONS` if
    ``inline``."""
    return {**JIT_OPTIONS, **INLINE_OPTIONS} if inline else dict(JIT_OPTIONS)


@overload
def kernel(func: F, *, inline: bool = False, name: str | None = None) -> F: ...


@overload
def kernel(*, inline: bool = False, name: str | None = None) -> Callable[[F], F]: ...


def kernel(
    func: F | None = None, *, inline: bool = False, name: str | None = None
) -> F | Callable[[F], F]:
    """Compile ``func`` with carslam's numba flags (or take it from the module's AOT build).

    ``name``: the kernel's name when it differs from the function's, as in
    ``geodesic = kernel(geodesic_py, name="geodesic")`` (a pure-Python twin that *is* the
    kernel's code): the kernel is compiled from a copy of the function under that name, which
    is the name the AOT build exports and looks up.

    ``@kernel(inline=True)`` declares a helper kernel that numba inlines into the kernels
    calling it, at the level of its IR (``inline="always"``, also in the AOT build), before
    LLVM sees them.  Inside a hot loop a called helper costs: numba counts references to its
    array arguments (atomic NRT increments and decrements) that LLVM cannot remove.  Inlined,
    the arrays are still counted wherever the helper's control flow leaves them dead in
    different branches; so an inline helper that takes arrays is one loop that keeps them
    alive to its one exit (as :func:`carslam.mapping.kernels._wall_points`), not a per-cell
    test with early returns (measured in docs/slam.md, "Helper kernels in the hot loops").
    """
    if func is None:
        return functools.partial(kernel, inline=inline, name=name)
    state = _module_state(func.__module__)
    if not isinstance(func, FunctionType):
        raise TypeError(f"kernel: {func!r} is not a plain function")
    if name is not None and name != func.__name__:
        renamed = FunctionType(
            func.__code__, func.__globals__, name, func.__defaults__, func.__closure__
        )
        renamed.__qualname__ = name
        renamed.__module__ = func.__module__
        renamed.__doc__ = func.__doc__
        renamed.__annotations__ = dict(func.__annotations__)
        func = renamed  # type: ignore[assignment]
    state.functions[func.__name__] = func
    if inline:
        state.inline.add(func.__name__)
    if state.backend == "aot":
        from carslam.mapping.signatures import EXPORTS

        aot = getattr(state.extension, func.__name__, None)
        if aot is not None and func.__name__ in EXPORTS[state.name].kernels:
            return AotKernel(state, func, aot)
        return LazyKernel(state, func)
    numba = _import_numba()
    return numba.njit(**jit_options(inline))(func)  # type: ignore[no-any-return,unused-ignore]
