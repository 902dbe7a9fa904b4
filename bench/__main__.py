"""``python -m bench``: run every benchmark module in bench/ (or the ones named)."""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).parent
    names = argv or sorted(
        m.name for m in pkgutil.iter_modules([str(here)]) if not m.name.startswith("_")
    )
    rc = 0
    for name in names:
        module = importlib.import_module(f"bench.{name}")
        print(f"== bench.{name}")
        rc |= int(module.main([]) or 0)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
