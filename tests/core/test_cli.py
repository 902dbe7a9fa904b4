"""The command registry: every command loads, and a command loads only its own module."""

from __future__ import annotations

import subprocess
import sys

import pytest

from carslam.cli import COMMANDS, build_parser, main


def test_every_command_module_registers_its_parser() -> None:
    parser = build_parser(load_all=True)
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name.replace("_", "-"), "--help"])
        assert exc.value.code == 0


def test_top_level_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name.replace("_", "-") in out


def test_a_command_imports_only_its_own_module() -> None:
    code = (
        "import sys\n"
        "from carslam.cli import build_parser\n"
        "build_parser(['eval', '--help'])\n"
        "bad = [m for m in ('carslam.sim', 'can', 'carslam.commands.sim',"
        " 'carslam.commands.demo') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "assert 'carslam.commands.eval' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_each_command_help_is_written_once() -> None:
    """cli.COMMANDS holds the one-line help; the modules' parsers get it from there."""
    import argparse
    import ast
    from pathlib import Path

    from carslam import cli

    parser = cli.build_parser(load_all=True)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    shown = {a.dest: a.help for a in sub._choices_actions}
    assert shown == {name.replace("_", "-"): text for name, text in cli.COMMANDS.items()}
    for name in cli.COMMANDS:
        path = Path(cli.__file__).parent / "commands" / f"{name}.py"
        tree = ast.parse(path.read_text("utf-8"))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "add_parser"
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "subparsers"
            ):
                assert not any(k.arg == "help" for k in node.keywords), path.name
