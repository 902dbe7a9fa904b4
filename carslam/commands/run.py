"""``carslam run --config FILE``: the daemon on the car (under systemd) or on a bench.

Runs :class:`carslam.daemon.Daemon` until SIGTERM/SIGINT: CAN from the configured bus, SLAM on
its worker thread, ZeroMQ streams, teleop to the STM32.  Options override single config keys
for bench work (``--interface virtual --channel sim`` next to ``carslam fake-stm32``).
systemd: ``Type=notify`` (READY=1 after the kernels are loaded and the bus is open),
``WatchdogSec=`` (WATCHDOG=1 while the loops make progress), ``StateDirectory=`` (saves).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from pathlib import Path
from typing import Any

from carslam.config import CarslamConfig, load_config, replace_sections

log = logging.getLogger(__name__)


def with_overrides(config: CarslamConfig, args: argparse.Namespace) -> CarslamConfig:
    """Apply the command-line overrides (validated like the file)."""
    can_over: dict[str, Any] = {}
    if args.interface:
        can_over["interface"] = args.interface
    if args.channel:
        can_over["channel"] = args.channel
    daemon_over: dict[str, Any] = {}
    if args.state_dir:
        daemon_over["state_dir"] = str(args.state_dir)
    return replace_sections(config, can=can_over, daemon=daemon_over)


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "run",
        description=(
            "Run the carslam daemon until SIGTERM/SIGINT.  Reads the TOML configuration"
            " (see `carslam config defaults`); saves map and trajectory into the state"
            " directory periodically and on exit."
        ),
    )
    p.add_argument("--config", type=Path, metavar="FILE", help="carslam TOML (default: defaults)")
    p.add_argument("--interface", metavar="NAME", help="override [can] interface")
    p.add_argument("--channel", metavar="NAME", help="override [can] channel")
    p.add_argument("--state-dir", type=Path, metavar="DIR", help="override [daemon] state_dir")
    p.set_defaults(func=_do_run)


def _do_run(args: argparse.Namespace) -> int:
    from carslam.daemon import Daemon

    config = with_overrides(load_config(args.config), args)
    daemon = Daemon(config)
    log.info(
        "carslam daemon: %s %s, state in %s",
        config.can.interface,
        config.can.channel,
        daemon.state_dir,
    )
    return asyncio.run(daemon.run(install_signal_handlers=True))
