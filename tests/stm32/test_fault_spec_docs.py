"""docs/fake-stm32.md "Fault SPEC" is the one statement of the grammar: its kinds and targets
are the parser's, and every example in it parses."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware_protocol.faults import EXACT_KINDS, TARGETS, FaultSpec, FaultSpecError

DOC = Path(__file__).resolve().parents[2] / "docs" / "fake-stm32.md"


def _section() -> str:
    text = DOC.read_text(encoding="utf-8")
    start = text.index("## Fault SPEC")
    return text[start : text.index("### The fault report", start)]


def test_documented_kinds_and_targets_are_the_parsers() -> None:
    sec = _section()
    kinds = re.findall(r"^\| `([a-z]+)` \|", sec, flags=re.M)
    assert kinds == list(EXACT_KINDS)
    line = sec[sec.index("TARGET: ") :].split(". ")[0]
    targets = [t for t in re.findall(r"`([a-z0-9]+)`", line) if not t.startswith("0x")]
    assert targets == list(TARGETS)


def test_documented_examples_parse_and_bad_items_are_named() -> None:
    # concrete items only (the grammar's own rows use capitals: KIND=P[/TARGET])
    examples = {
        e for e in re.findall(r"`((?:[a-z]+[=@][^`\s]+,?)+)`", _section()) if e == e.lower()
    }
    assert any("reorder=0.02" in e for e in examples)
    for example in examples:
        FaultSpec.parse(example)
    for bad in ("reorder=2", "shuffle=0.1", "drop=0.1/nowhere", "silence=2"):
        with pytest.raises(FaultSpecError, match=re.escape(bad.split("/")[0].split("=")[0])):
            FaultSpec.parse(bad)
