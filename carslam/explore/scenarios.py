"""Worlds for exploring with moving obstacles: the office with two people walking through it."""

from __future__ import annotations

from typing import Any

from carslam.sim.world import World, load_world, world_from_dict

#: two people crossing the office (docs/explore.md, "Dynamic objects"): one walks up and down
#: the aisle between the table and the cupboards, one across the right-hand half
OFFICE_PEOPLE: list[dict[str, Any]] = [
    {"kind": "person", "path": [[1.75, 3.9], [1.75, 0.5]], "speed_m_s": 0.6, "start_s": 4.0},
    {
        "kind": "person",
        "path": [[3.6, 0.5], [4.3, 1.5], [4.2, 3.8], [3.4, 4.1]],
        "speed_m_s": 0.7,
        "start_s": 2.0,
    },
]


def office_with_people() -> World:
    """The built-in office with :data:`OFFICE_PEOPLE` walking through it."""
    doc = load_world("office").to_json_dict()
    doc["name"] = "office_people"
    doc["obstacles"] = OFFICE_PEOPLE
    return world_from_dict(doc, "office_people")
