"""``carslam config check FILE`` and ``carslam config defaults``.

``check`` loads the TOML exactly as ``carslam run`` would (unknown sections/keys and out-of-range
values are refused naming the key), also applies the transport's security rule (teleop on a
non-loopback address needs CURVE keys that load), and prints ``OK`` with a summary: the bus,
the SLAM budget, the endpoints, the state directory, and every value that differs from its
default.  Any error is printed and the exit status is 2.

``defaults`` prints an annotated TOML file with every section and key at its default value, its
range and its documentation (systemd/carslam.toml is that file, with the car's comments).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing
from pathlib import Path
from typing import Any

from carslam.config import SECTIONS, CarslamConfig, build, load_config, section_class
from carslam.errors import CarslamError


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _range_text(meta: typing.Mapping[str, Any]) -> str:
    parts = []
    if meta.get("choices") is not None:
        parts.append("one of " + ", ".join(_toml_value(c) for c in meta["choices"]))
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and hi is not None:
        parts.append(f"{lo}..{hi}")
    elif lo is not None:
        parts.append(f">= {lo}")
    elif hi is not None:
        parts.append(f"<= {hi}")
    return f" [{'; '.join(parts)}]" if parts else ""


def section_toml(name: str, obj: Any | None = None) -> str:
    """One annotated TOML section: ``# doc [range]`` above each ``key = value``."""
    cls = section_class(name)
    if obj is None:
        obj = build(cls, {}, name)
    doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
    lines = [f"[{name}]" + (f"  # {doc}" if doc else "")]
    for f in dataclasses.fields(cls):
        meta: typing.Mapping[str, Any] = f.metadata or {}
        text = meta.get("doc", "")
        lines.append(f"# {text}{_range_text(meta)}".rstrip())
        lines.append(f"{f.name} = {_toml_value(getattr(obj, f.name))}")
    return "\n".join(lines)


def defaults_toml() -> str:
    head = (
        "# carslam configuration: every section and key at its default value.\n"
        "# Unknown keys and out-of-range values are refused, naming the key.\n"
        "# Check a file with: carslam config check FILE\n"
    )
    return head + "\n" + "\n\n".join(section_toml(name) for name in SECTIONS) + "\n"


def changed_values(config: CarslamConfig) -> list[str]:
    """``section.key = value`` for every value that differs from its default."""
    out = []
    for name in SECTIONS:
        obj = getattr(config, name)
        default = build(type(obj), {}, name)
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v != getattr(default, f.name):
                out.append(f"{name}.{f.name} = {_toml_value(v)}")
    return out


def summary(config: CarslamConfig) -> str:
    c, s, t, d = config.can, config.slam, config.transport, config.daemon
    curve = "on" if t.curve_server_secret_key_file else "off"
    budget = (
        f"{s.cpu_budget_cores} cores ({s.particles_min}..{s.particles_max} particles)"
        if s.cpu_budget_cores > 0
        else f"fixed {s.particles} particles"
    )
    lines = [
        f"OK {config.source}",
        f"  bus        {c.interface} {c.channel} @ {c.bitrate} bit/s, SO_RCVBUF "
        f"{c.receive_buffer_bytes} B{', listen-only' if c.listen_only else ''}",
        f"  lidar      mount ({c.lidar_mount_x_m}, {c.lidar_mount_y_m}, "
        f"{c.lidar_mount_yaw_rad}) m/rad, scans kept from {c.min_scan_fraction:.0%} of bins",
        f"  slam       {budget}, resolution {s.resolution_m} m",
        f"  transport  PUB {t.pub_endpoint}, ROUTER {t.router_endpoint}, CURVE {curve}, "
        f"teleop {'on' if t.teleop_enabled and config.teleop.enabled else 'off'}",
        f"  state dir  {d.resolve_state_dir()} (save every {d.save_period_s} s)",
        f"  recording  {c.record_path or 'off'}",
    ]
    changed = changed_values(config)
    lines.append(f"  {len(changed)} value(s) differ from the defaults" + (":" if changed else ""))
    lines += [f"    {line}" for line in changed]
    return "\n".join(lines)


def check_file(path: Path) -> CarslamConfig:
    """Load and validate ``path`` like ``carslam run`` does (raises CarslamError)."""
    config = load_config(path)
    from carslam.transport.curve import check_security

    try:
        check_security(config.transport)
    except CarslamError as exc:
        raise type(exc)(f"{path}: {exc}") from None
    return config


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "config",
        help="check a configuration file, or print the defaults",
        description="Validate carslam TOML configuration files.",
    )
    sub = p.add_subparsers(title="actions", metavar="ACTION", required=True)
    c = sub.add_parser("check", help="validate FILE: prints OK + a summary, or the error (exit 2)")
    c.add_argument("file", type=Path, metavar="FILE")
    c.set_defaults(func=_do_config, action="check")
    d = sub.add_parser("defaults", help="print every section and key with its default and doc")
    d.set_defaults(func=_do_config, action="defaults", file=None)


def _do_config(args: argparse.Namespace) -> int:
    if args.action == "defaults":
        sys.stdout.write(defaults_toml())
        return 0
    try:
        config = check_file(args.file)
    except CarslamError as exc:
        print(f"carslam config check: {exc}", file=sys.stderr)
        return 2
    print(summary(config))
    return 0
