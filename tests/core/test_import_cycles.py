"""No two carslam modules import each other (also not inside functions), and the leaf modules
stay leaves: kernel signatures, pose math, the error tree."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "carslam"


def _graph() -> dict[str, set[str]]:
    modules: dict[str, set[str]] = {}
    for path in ROOT.rglob("*.py"):
        name = ".".join(path.relative_to(ROOT.parent).with_suffix("").parts)
        name = name.removesuffix(".__init__")
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text("utf-8"), str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)
        modules[name] = deps
    return {m: {d for d in deps if d in modules and d != m} for m, deps in modules.items()}


def test_no_two_modules_import_each_other() -> None:
    g = _graph()
    assert {"carslam.jit", "carslam.aot", "carslam.io.drive", "carslam.io.inputs"} <= set(g)
    pairs = sorted(
        (a, b)
        for a in g
        for b in g[a]
        if a < b
        and a in g[b]
        # a package's lazy __init__ and its own submodule are one unit
        and not (b.startswith(a + ".") or a.startswith(b + "."))
    )
    assert pairs == []


def test_leaves_import_nothing_of_carslam_but_leaves() -> None:
    g = _graph()
    assert g["carslam.mapping.signatures"] <= {"carslam", "carslam.mapping"}
    assert g["carslam.transform"] == set()
    assert g["carslam.errors"] == set()
    assert "carslam.aot" not in g["carslam.jit"]
    assert "carslam.io.inputs" not in g["carslam.io.drive"]
