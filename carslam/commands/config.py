"""``carslam config check FILE`` and ``carslam config defaults``.

``check`` loads the TOML exactly as ``carslam run`` would (unknown sections/keys and out-of-range
values are refused naming the key), also applies the transport's security rule (teleop on a
non-loopback address needs CURVE keys that load), and prints ``OK`` with a summary: the bus,
the SLAM budget, the endpoints, the state directory, and every value that differs from its
default.  Any error is printed and the exit status is 2.

``defaults`` prints an annotated TOML file with every section and key at its default value, its
range and its documentation; ``example`` the same with the car's values and notes (that is
systemd/carslam.toml).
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
from carslam.mapping.config import CAR_MOTION_NOISE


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


#: where the car's configuration differs from the defaults (systemd/carslam.toml)
CAR_VALUES: dict[str, dict[str, Any]] = {
    "can": {"interface": "socketcan", "channel": "can0"},
    "slam": {"cpu_budget_cores": 0.5, **CAR_MOTION_NOISE},
    "transport": {"pub_endpoint": "tcp://0.0.0.0:7700", "router_endpoint": "tcp://0.0.0.0:7701"},
}

CAR_NOTES: dict[str, str] = {
    "can": """
The STM32 link.  On the car: SocketCAN can0 at 500 kbit/s, brought up by the can0 unit
(`ip link set can0 up type can bitrate 500000`).  SO_RCVBUF needs net.core.rmem_max >= it.
Record the bus for later `carslam replay` with e.g. record_path = "bus.log".""",
    "odometry": """
The reference car (docs/reference-car.md).  Calibrate gyro_scale and the wheel
circumference with the model-discrepancy workflow before trusting long drives.""",
    "slam": """
The particle filter.  cpu_budget_cores = 0.5 lets the budget pick the particle count so
that the filter uses half a core of the i.MX6 while processing every scan.  The motion
noise (srr, srt, str, stt and the floors) is set for the car's gyro + Hall odometry, far
tighter than GMapping's defaults for wheel-odometry robots (carslam.mapping.config.
CAR_MOTION_NOISE).""",
    "transport": """
ZeroMQ.  Streams are readable from the network; teleop stays off until CURVE is set up:
  carslam viewer --keygen /etc/carslam/keys      (server + client key pairs)
  curve_server_secret_key_file = "/etc/carslam/keys/server.key_secret"
  curve_allowed_clients_dir = "/etc/carslam/keys/clients"
  teleop_enabled = true
The daemon refuses to start with teleop on a non-loopback address without CURVE.""",
    "teleop": """
Driving from a client: DRIVE_CMD every 20 ms from the daemon's own loop, 250 ms deadman.""",
    "daemon": """
The daemon.  state_dir empty = $STATE_DIRECTORY (StateDirectory=carslam in the unit,
i.e. /var/lib/carslam): map.pgm/map.yaml/map.png, trajectory.csv, online.csv.""",
}


def car_example_toml() -> str:
    """The annotated example for the car (systemd/carslam.toml): every section and key."""
    from carslam.config import config_from_mapping

    cfg = config_from_mapping(CAR_VALUES, "car")
    head = (
        "# carslam example configuration for the car (Debian bookworm armhf, i.MX6, STM32 on"
        " can0).\n#\n"
        "# Every section and key is listed with its documentation and allowed range; the values"
        ' are\n# the defaults except where the car differs (marked "car:").  systemd/'
        "carslam.service starts\n#   carslam run --config /etc/carslam/carslam.toml\n"
        "# Check a file before deploying it:  carslam config check /etc/carslam/carslam.toml\n"
        "# Regenerate this file:              carslam config example > systemd/carslam.toml\n"
    )
    parts = [head]
    for name in SECTIONS:
        obj = getattr(cfg, name)
        default = build(type(obj), {}, name)
        out = []
        for line in section_toml(name, obj).splitlines():
            if " = " in line and not line.startswith(("#", "[")):
                key = line.split(" = ")[0]
                if getattr(obj, key) != getattr(default, key):
                    line += f"  # car: default {_toml_value(getattr(default, key))}"
            out.append(line)
        note = "\n".join(f"# {ln}" for ln in CAR_NOTES.get(name, "").strip().splitlines())
        parts.append((note + "\n" if note else "") + "\n".join(out))
    return "\n\n".join(parts) + "\n"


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
        description="Validate carslam TOML configuration files.",
    )
    sub = p.add_subparsers(title="actions", metavar="ACTION", required=True)
    c = sub.add_parser("check", help="validate FILE: prints OK + a summary, or the error (exit 2)")
    c.add_argument("file", type=Path, metavar="FILE")
    c.set_defaults(func=_do_config, action="check")
    d = sub.add_parser("defaults", help="print every section and key with its default and doc")
    d.set_defaults(func=_do_config, action="defaults", file=None)
    e = sub.add_parser("example", help="print the annotated example for the car")
    e.set_defaults(func=_do_config, action="example", file=None)


def _do_config(args: argparse.Namespace) -> int:
    if args.action == "defaults":
        sys.stdout.write(defaults_toml())
        return 0
    if args.action == "example":
        sys.stdout.write(car_example_toml())
        return 0
    try:
        config = check_file(args.file)
    except CarslamError as exc:
        print(f"carslam config check: {exc}", file=sys.stderr)
        return 2
    print(summary(config))
    return 0
