"""The ``carslam`` command line.

Each subcommand is one module in :mod:`carslam.commands` with ``add_subparser(subparsers)``
registering a parser whose ``func`` is ``_do_<command>(args) -> int``.  Modules are imported
lazily, so a missing optional dependency breaks only its own subcommand.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any

from carslam import __version__
from carslam.errors import CarslamError

#: subcommand module -> the one line ``carslam --help`` shows, written only here (the modules'
#: ``add_subparser`` get it filled in).  Only the module of the command being run is imported
#: (its parser, options and dependencies): ``carslam map`` does not load the simulator or
#: python-can.
COMMANDS: dict[str, str] = {
    "run": "run the SLAM daemon (CAN in, ZeroMQ out, teleop back to the car)",
    "replay": "feed a recorded drive through the daemon; write what `carslam map` writes",
    "map": "build a map offline from a CARMEN log or a recorded drive",
    "eval": "accuracy of a 'carslam map' run: Kümmerle relations and/or ground truth",
    "sim": "simulate the car: a recorded drive offline, or the fake STM32's source live",
    "calibrate": "find where the model and recorded drives disagree; name and fit the effects",
    "fake_stm32": "the fake STM32 (odometry, lidar, status) in real time on a CAN bus",
    "config": "check a configuration file, or print the defaults",
    "viewer": "show map/pose/scan/diag of a running daemon and drive the car",
    "explore": "start, pause or stop a running daemon's explorer, or show its state",
    "foxglove": "serve a running daemon's streams to the Foxglove app (WebSocket bridge)",
    "export": "write a recorded drive (and its map/trajectory) as an MCAP file for Foxglove",
    "demo": "simulator + fake STM32 + daemon + viewer end to end (make demo): drive, map, compare",
}


def _chosen_command(argv: Sequence[str] | None) -> str | None:
    """The subcommand named on the command line (first word that is not an option)."""
    for word in sys.argv[1:] if argv is None else argv:
        if not word.startswith("-"):
            return word.replace("-", "_")
    return None


def build_parser(
    argv: Sequence[str] | None = None, *, load_all: bool = False
) -> argparse.ArgumentParser:
    """The parser; only the command chosen in ``argv`` (or all, with ``load_all``) is loaded."""
    parser = argparse.ArgumentParser(
        prog="carslam", description="Real-time 2-D SLAM for a small RC car."
    )
    parser.add_argument("--version", action="version", version=f"carslam {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)
    chosen = _chosen_command(argv)
    for name, summary in COMMANDS.items():
        cli_name = name.replace("_", "-")
        if not load_all and name != chosen:
            sub.add_parser(cli_name, help=summary)
            continue
        try:
            module = importlib.import_module(f"carslam.commands.{name}")
        except ImportError as exc:
            broken = sub.add_parser(cli_name, help=f"(unavailable: {exc})")
            broken.set_defaults(func=lambda _a, e=exc: _unavailable(e))
            continue
        module.add_subparser(_WithHelp(sub, summary))
    return parser


class _WithHelp:
    """The subparsers object a command module registers on, with its ``help`` from COMMANDS."""

    def __init__(self, subparsers: Any, summary: str) -> None:
        self._subparsers = subparsers
        self._summary = summary

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser:
        if "help" in kwargs:
            raise TypeError(f"carslam {name}: its one-line help is written in cli.COMMANDS")
        parser: argparse.ArgumentParser = self._subparsers.add_parser(
            name, help=self._summary, **kwargs
        )
        return parser


def _unavailable(exc: Exception) -> int:
    print(f"carslam: this command needs a missing dependency: {exc}", file=sys.stderr)
    return 2


def _is_user_error(exc: BaseException) -> bool:
    """A carslam error or a firmware_protocol one (e.g. ``CanBusError``): printed, exit 2.

    firmware_protocol's exception tree is looked up only if a command loaded it, so that the
    command line imports nothing of the CAN stack for commands that do not use it."""
    if isinstance(exc, CarslamError):
        return True
    errors = sys.modules.get("firmware_protocol.errors")
    return errors is not None and isinstance(exc, errors.ProtocolError)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except Exception as exc:
        if not _is_user_error(exc):
            raise
        print(f"carslam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
