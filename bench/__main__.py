"""``python -m bench``: run every benchmark module in bench/ (or the one named).

``sweep`` (logs x seeds x settings on Dask, :mod:`bench.sweep`) and ``posegraph`` (the
pose-graph back end on finished runs, :mod:`bench.posegraph`) are tools, not fixed
benchmarks: they run only when named."""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path

#: tools among the modules that only run when named (``python -m bench sweep ...``)
NAMED_ONLY = frozenset({"sweep", "posegraph"})


def main(argv: list[str]) -> int:
    """``python -m bench`` runs all; ``python -m bench NAME [OPTIONS...]`` runs one with options."""
    here = Path(__file__).parent
    available = sorted(
        m.name for m in pkgutil.iter_modules([str(here)]) if not m.name.startswith("_")
    )
    if argv and argv[0] in ("-h", "--help"):
        print(f"usage: python -m bench [NAME [OPTIONS...]]\nbenchmarks: {', '.join(available)}")
        return 0
    if argv:
        name, options = argv[0], argv[1:]
        if name not in available:
            print(f"unknown benchmark {name!r}; available: {', '.join(available)}", file=sys.stderr)
            return 2
        return int(importlib.import_module(f"bench.{name}").main(options) or 0)
    rc = 0
    for name in available:
        if name in NAMED_ONLY:
            continue
        print(f"== bench.{name}")
        rc |= int(importlib.import_module(f"bench.{name}").main([]) or 0)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
