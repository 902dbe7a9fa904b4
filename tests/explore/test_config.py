"""``[explore]``: read like every section, documented key by key."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from carslam.config import config_from_mapping, section_class
from carslam.errors import ConfigError
from carslam.explore.config import ExploreConfig

REPO = Path(__file__).resolve().parents[2]


def test_explore_section_is_read_and_checked() -> None:
    cfg = config_from_mapping({"explore": {"cruise_speed_m_s": 0.3}}, "t")
    assert isinstance(cfg.explore, ExploreConfig) and cfg.explore.cruise_speed_m_s == 0.3
    with pytest.raises(ConfigError, match=r"explore\.cruise_speed_m_s"):
        config_from_mapping({"explore": {"cruise_speed_m_s": 9.0}}, "t")
    with pytest.raises(ConfigError, match=r"explore\.throttle_table"):
        config_from_mapping({"explore": {"throttle_table_pct": [0.0, 10.0]}}, "t")


def test_speed_table_is_the_reference_cars() -> None:
    cfg = ExploreConfig()
    assert math.isclose(cfg.speed_to_throttle_pct(0.49), 20.0)
    assert math.isclose(cfg.speed_to_throttle_pct(-0.233), -10.0)


def test_configuration_doc_and_example_list_every_explore_key() -> None:
    text = (REPO / "docs" / "configuration.md").read_text(encoding="utf-8")
    example = (REPO / "systemd" / "carslam.toml").read_text(encoding="utf-8")
    assert "## [explore]" in text and "[explore]" in example
    for f in dataclasses.fields(section_class("explore")):
        assert f"| `{f.name}` |" in text, f"docs/configuration.md lacks explore.{f.name}"
        assert f"\n{f.name} = " in example
