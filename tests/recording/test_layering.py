"""Layering: :mod:`firmware_protocol` is the bottom layer and never imports :mod:`carslam`.

The data path is CAN frames -> firmware_protocol -> carslam.sensor -> ... (docs/architecture.md):
the protocol package must be usable (firmware tests, bench tools, other hosts) without the rest
of carslam.  Every module of the package is imported in a fresh interpreter -- so nothing
imported by the test session hides a dependency -- and ``sys.modules`` is checked afterwards.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PROBE = r"""
import importlib, json, pkgutil, sys
import firmware_protocol
names = ["firmware_protocol"]
for info in pkgutil.walk_packages(firmware_protocol.__path__, "firmware_protocol."):
    names.append(info.name)
offenders = {}
for name in names:
    before = set(sys.modules)
    importlib.import_module(name)
    new = sorted(m for m in set(sys.modules) - before if m == "carslam" or m.startswith("carslam."))
    if new:
        offenders[name] = new
print(json.dumps({"modules": names, "offenders": offenders,
                  "carslam": sorted(m for m in sys.modules if m.split(".")[0] == "carslam")}))
"""


def test_firmware_protocol_never_imports_carslam() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", PROBE],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    # the walk really found the package's modules (a broken walk must not pass vacuously)
    for name in ("codec", "receiver", "recording", "stm32", "bus", "faults", "source"):
        assert f"firmware_protocol.{name}" in result["modules"]
    # ... and every module file of the package, none left out
    package = ROOT / "firmware_protocol"
    files = {
        "firmware_protocol." + ".".join(p.relative_to(package).with_suffix("").parts)
        for p in package.rglob("*.py")
        if p.name != "__init__.py" and "__pycache__" not in p.parts
    }
    assert files <= set(result["modules"]), sorted(files - set(result["modules"]))
    assert result["offenders"] == {}, result["offenders"]
    assert result["carslam"] == []
