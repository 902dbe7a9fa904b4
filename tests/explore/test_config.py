"""``[explore]``: read like every section (its documented defaults and ranges are checked with
the other sections' in tests/daemon/test_config_command.py)."""

from __future__ import annotations

import math

import pytest

from carslam.config import config_from_mapping
from carslam.errors import ConfigError
from carslam.explore.config import ExploreConfig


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
