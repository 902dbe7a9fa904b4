"""meta.json: one set of keys, written by every recorder, listed in docs/protocol.md."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from carslam.cli import main
from carslam.io.meta import META_KEYS, recording_meta

DOCS = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def test_docs_list_exactly_the_keys() -> None:
    text = DOCS.read_text(encoding="utf-8")
    table = text[text.index("| key | holds |") :].split("\n\n")[0]
    documented = re.findall(r"^\| `([a-z_0-9]+)` \|", table, flags=re.M)
    assert documented == list(META_KEYS)


def test_unknown_keys_are_refused() -> None:
    kw = dict(
        firmware_version="x",
        sensor_source="sim",
        wheelbase_m=0.26,
        lidar_mount=(0.1, 0.0, 0.0),
        lidar_n_bins=360,
        lidar_period_10us=18182,
        seed=0,
        clock="c",
    )
    assert next(iter(recording_meta("sim", **kw))) == "generator"
    with pytest.raises(ValueError, match="wheel_base_m"):
        recording_meta("sim", wheel_base_m=1.0, **kw)


def test_sim_and_fake_stm32_recordings_use_the_keys(tmp_path: Path) -> None:
    sim = tmp_path / "sim"
    assert main(["sim", "--world", "small", "--offline", "--record", str(sim),
                 "--duration", "1", "--no-progress"]) == 0  # fmt: skip
    fake = tmp_path / "fake"
    assert main(["fake-stm32", "--interface", "virtual", "--channel", f"meta-{id(tmp_path)}",
                 "--duration", "0.5", "--record", str(fake), "--quiet",
                 "--faults", "drop=0.01"]) == 0  # fmt: skip
    for d, source in ((sim, "sim"), (fake, "circle")):
        meta = json.loads((d / "meta.json").read_text())
        assert set(meta) <= set(META_KEYS), set(meta) - set(META_KEYS)
        assert meta["sensor_source"] == source and meta["protocol_version"] == 1
        assert {"generator", "lidar_mount", "lidar_n_bins", "lidar_period_10us"} <= set(meta)
        assert {"emulator", "can_log"} <= set(meta)
    fake_meta = json.loads((fake / "meta.json").read_text())
    assert fake_meta["faults"]["spec"] == "drop=0.01" and "report" in fake_meta["faults"]
