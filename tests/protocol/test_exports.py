"""The package's main names: importable from ``firmware_protocol``, the heavy ones lazily."""

from __future__ import annotations

import subprocess
import sys

import pytest

import firmware_protocol

LAZY = {
    "Stm32Emulator": "stm32",
    "run_on_bus": "stm32",
    "CircleSource": "source",
    "SensorSource": "source",
    "FaultInjector": "faults",
    "FaultSpec": "faults",
    "Recording": "recording",
    "RecordingWriter": "recording",
    "replay": "recording",
    "iter_messages": "recording",
}


@pytest.mark.parametrize(("name", "module"), sorted(LAZY.items()))
def test_lazy_names_are_the_module_objects(name: str, module: str) -> None:
    import importlib

    assert name in firmware_protocol.__all__ and name in dir(firmware_protocol)
    got = getattr(firmware_protocol, name)
    assert got is getattr(importlib.import_module(f"firmware_protocol.{module}"), name)


def test_every_name_in_all_resolves() -> None:
    for name in firmware_protocol.__all__:
        assert getattr(firmware_protocol, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'Stm32Emulater'"):
        firmware_protocol.Stm32Emulater  # noqa: B018


def test_importing_the_package_does_not_load_the_fake_stm32() -> None:
    code = (
        "import sys, firmware_protocol as fp\n"
        "heavy = ('stm32', 'faults', 'source', 'recording')\n"
        "assert not [m for m in heavy if 'firmware_protocol.' + m in sys.modules], sys.modules\n"
        "from firmware_protocol import Stm32Emulator, replay\n"
        "assert 'firmware_protocol.stm32' in sys.modules\n"
        "assert 'firmware_protocol.recording' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
