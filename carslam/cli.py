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

from carslam import __version__
from carslam.errors import CarslamError

#: subcommand modules, in the order ``carslam --help`` lists them
COMMANDS: tuple[str, ...] = (
    "run",
    "replay",
    "map",
    "eval",
    "sim",
    "fake_stm32",
    "config",
    "viewer",
    "demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="carslam", description="Real-time 2-D SLAM for a small RC car."
    )
    parser.add_argument("--version", action="version", version=f"carslam {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"carslam.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"carslam.commands.{name}":
                continue  # not built yet
            broken = sub.add_parser(name.replace("_", "-"), help=f"(unavailable: {exc})")
            broken.set_defaults(func=lambda _a, e=exc: _unavailable(e))
            continue
        module.add_subparser(sub)
    return parser


def _unavailable(exc: Exception) -> int:
    print(f"carslam: this command needs a missing dependency: {exc}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except CarslamError as exc:
        print(f"carslam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
