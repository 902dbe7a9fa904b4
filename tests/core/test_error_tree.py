"""Every exception carslam raises on purpose is a CarslamError; every one of firmware_protocol
is a ProtocolError (that package has its own tree: it imports nothing from carslam)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import carslam
import firmware_protocol
from carslam.errors import CarslamError
from firmware_protocol.errors import ProtocolError


def _public_exception_classes(package: object) -> list[tuple[str, str]]:
    root = Path(package.__file__).parent  # type: ignore[attr-defined]
    found = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text("utf-8"), str(path))
        for node in tree.body:
            if not isinstance(node, ast.ClassDef) or node.name.startswith("_"):
                continue
            if node.name.endswith(("Error", "Exception")):
                rel = path.relative_to(root.parent).with_suffix("")
                found.append((".".join(rel.parts).removesuffix(".__init__"), node.name))
    return found


@pytest.mark.parametrize(
    ("package", "base"), [(carslam, CarslamError), (firmware_protocol, ProtocolError)]
)
def test_every_public_exception_is_under_the_packages_base(package: object, base: type) -> None:
    classes = _public_exception_classes(package)
    assert len(classes) >= 5  # the walk found them
    outside = []
    for module, name in classes:
        cls = getattr(importlib.import_module(module), name)
        if not issubclass(cls, base):
            outside.append(f"{module}.{name}")
    assert outside == []


def test_the_ones_that_were_outside() -> None:
    from carslam.aot import BuildError
    from firmware_protocol.faults import FaultSpecError
    from firmware_protocol.recording import RecordingError

    assert issubclass(BuildError, CarslamError) and issubclass(BuildError, RuntimeError)
    assert issubclass(FaultSpecError, ProtocolError) and issubclass(FaultSpecError, ValueError)
    assert issubclass(RecordingError, ProtocolError) and issubclass(RecordingError, ValueError)
