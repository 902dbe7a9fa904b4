"""TOML -> frozen, validated, per-component configuration.

Each component declares its own frozen dataclass beside its code (``carslam/mapping/config.py``
holds ``SlamConfig``...) with :func:`setting` fields that carry their range and documentation.
This module is the only place that knows the file: :func:`load_config` reads TOML, refuses
unknown sections and keys and out-of-range values *naming the key*, and returns a
:class:`CarslamConfig` whose sections are handed, one each, to the components.

    [slam]
    cpu_budget_cores = 0.5     # -> CarslamConfig.slam.cpu_budget_cores

A setting declared with ``path=True`` (key files, the state directory) that is given as a
relative path in a file is taken relative to *that file's* directory, not to the working
directory of whoever starts the daemon (``carslam run --config ~/car/carslam.toml`` finds
``keys/server.key_secret`` next to the file, wherever it is started from).
"""

from __future__ import annotations

import dataclasses
import importlib
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from carslam.errors import ConfigError

if TYPE_CHECKING:  # the section modules import this one; reading a config loads them lazily
    from carslam.daemon_config import DaemonConfig
    from carslam.explore.config import ExploreConfig
    from carslam.mapping.config import SlamConfig
    from carslam.odometry.config import OdometryConfig
    from carslam.sensor.config import CanConfig
    from carslam.teleop_config import TeleopConfig
    from carslam.transport.config import TransportConfig

T = TypeVar("T")

#: section name -> "module:Class".  Imported lazily so that reading a config stays cheap.
SECTIONS: dict[str, str] = {
    "can": "carslam.sensor.config:CanConfig",
    "odometry": "carslam.odometry.config:OdometryConfig",
    "slam": "carslam.mapping.config:SlamConfig",
    "transport": "carslam.transport.config:TransportConfig",
    "teleop": "carslam.teleop_config:TeleopConfig",
    "daemon": "carslam.daemon_config:DaemonConfig",
    "explore": "carslam.explore.config:ExploreConfig",
}


def setting(
    default: Any,
    *,
    min: float | None = None,
    max: float | None = None,
    choices: tuple[Any, ...] | None = None,
    doc: str = "",
    path: bool = False,
) -> Any:
    """A dataclass field with validation metadata.  Mutable defaults (lists) become tuples.

    ``path=True``: a file or directory; relative values read from a config file are resolved
    against the file's directory (:func:`config_from_mapping`'s ``base_dir``).
    """
    meta = {"min": min, "max": max, "choices": choices, "doc": doc, "path": path}
    if isinstance(default, list):
        default = tuple(default)
    if dataclasses.is_dataclass(default) and isinstance(default, type):
        return dataclasses.field(default_factory=default, metadata=meta)
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _check_value(where: str, value: Any, tp: Any, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        return _check_value(where, value, non_none[0], meta)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return build(tp, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected an array, got {type(value).__name__}")
        item_tp = args[0] if args else Any
        if (len(args) == 2 and args[1] is Ellipsis) or len(args) == 1:
            return tuple(_check_value(f"{where}[{i}]", v, item_tp, {}) for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _check_value(f"{where}[{i}]", v, a, {}) for i, (a, v) in enumerate(zip(args, value))
        )
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if value != value:
            raise ConfigError(f"{where}: NaN is not a valid value")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
    elif tp is Path:
        if not isinstance(value, str | Path):
            raise ConfigError(f"{where}: expected a path string, got {value!r}")
        value = Path(value)
    lo, hi, choices = meta.get("min"), meta.get("max"), meta.get("choices")
    if lo is not None and value < lo:
        raise ConfigError(f"{where} = {value!r} is below the minimum {lo}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where} = {value!r} is above the maximum {hi}")
    if choices is not None and value not in choices:
        raise ConfigError(f"{where} = {value!r} is not one of {', '.join(map(repr, choices))}")
    return value


#: keys of earlier versions that now live elsewhere: an old config gets told where
MOVED_KEYS = {
    "odometry.wheelbase_m": "set [explore] wheelbase_m (the explorer's steering is the only "
    "user of the wheelbase; odometry never used it)",
}


def build(cls: type[T], mapping: Mapping[str, Any] | None = None, where: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``mapping``, validating every key."""
    mapping = dict(mapping or {})
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    prefix = f"{where}." if where else ""
    unknown = sorted(set(mapping) - set(fields))
    for name in unknown:
        if f"{prefix}{name}" in MOVED_KEYS:
            raise ConfigError(f"{prefix}{name} has moved: {MOVED_KEYS[prefix + name]}")
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(f"unknown key {prefix}{unknown[0]} (known keys: {known})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name in mapping:
            kwargs[name] = _check_value(f"{prefix}{name}", mapping[name], hints[name], f.metadata)
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from exc
    # defaults are validated too, so a wrong default is caught by the tests
    for name, f in fields.items():
        if name not in mapping and f.metadata:
            _check_value(f"{prefix}{name}", getattr(obj, name), hints[name], f.metadata)
    return obj


def with_values(section: T, where: str, values: Mapping[str, Any]) -> T:
    """``section`` (one frozen settings object) with ``values`` replaced, validated as if the
    whole section had been read from a file (``where`` names it in errors: ``"can"``)."""
    merged = {f.name: getattr(section, f.name) for f in dataclasses.fields(section)}  # type: ignore[arg-type]
    merged.update(values)
    return build(type(section), merged, where)


def replace_sections(config: CarslamConfig, **sections: Mapping[str, Any]) -> CarslamConfig:
    """``config`` with keys of some sections replaced and re-validated (:func:`with_values`):
    ``replace_sections(config, can={"channel": "vcan1"}, daemon={"state_dir": "/tmp/s"})``.
    An empty mapping leaves its section as it is."""
    changed = {
        name: with_values(getattr(config, name), name, values)
        for name, values in sections.items()
        if values
    }
    return dataclasses.replace(config, **changed) if changed else config


def section_class(name: str) -> type[Any]:
    module, _, cls = SECTIONS[name].partition(":")
    return getattr(importlib.import_module(module), cls)  # type: ignore[no-any-return,unused-ignore]


@dataclass(frozen=True)
class CarslamConfig:
    """The whole configuration: one frozen object per component, nothing else."""

    can: CanConfig
    odometry: OdometryConfig
    slam: SlamConfig
    transport: TransportConfig
    teleop: TeleopConfig
    daemon: DaemonConfig
    explore: ExploreConfig
    source: str = "<defaults>"


def _resolve_paths(cls: type[Any], value: Mapping[str, Any], base_dir: Path) -> dict[str, Any]:
    """``value`` with its relative ``path=True`` settings joined onto ``base_dir``."""
    out = dict(value)
    for f in dataclasses.fields(cls):
        v = out.get(f.name)
        if f.metadata.get("path") and isinstance(v, str) and v and not Path(v).is_absolute():
            out[f.name] = str(base_dir / Path(v).expanduser())
    return out


def config_from_mapping(
    data: Mapping[str, Any], source: str = "<mapping>", *, base_dir: Path | None = None
) -> CarslamConfig:
    """Validate ``data`` (parsed TOML) into a :class:`CarslamConfig`.

    ``base_dir``: the directory relative ``path=True`` settings are taken relative to (the
    config file's; ``None`` = as given, i.e. the working directory).
    """
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"{source}: unknown section [{unknown[0]}] (known: {', '.join(sorted(SECTIONS))})"
        )
    sections: dict[str, Any] = {}
    for name in SECTIONS:
        value = data.get(name, {})
        if not isinstance(value, Mapping):
            raise ConfigError(f"{source}: [{name}] must be a table")
        if base_dir is not None:
            value = _resolve_paths(section_class(name), value, base_dir)
        try:
            sections[name] = build(section_class(name), value, name)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
    return CarslamConfig(**sections, source=source)


def load_config(path: str | Path | None = None) -> CarslamConfig:
    """Read and validate a TOML file; ``None`` gives the defaults."""
    if path is None:
        return config_from_mapping({}, "<defaults>")
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return config_from_mapping(data, str(p), base_dir=p.expanduser().resolve().parent)
