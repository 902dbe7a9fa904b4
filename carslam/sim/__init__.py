"""The simulator of the reference car and its sensors (docs/simulator.md, docs/reference-car.md).

``SimSource(world, model, drive, seed)`` is the fake STM32's sensor source; worlds, the car
model with its effect terms, drives, the offline runner (:mod:`carslam.sim.runner`), the
real-time runner (:mod:`carslam.sim.online`) and the map plot (:mod:`carslam.sim.plot`) are
built around it.
"""

from carslam.sim.drives import (
    CommandScript,
    RecordedCommands,
    RouteDriver,
    builtin_drives,
    load_drive,
)
from carslam.sim.effects import EFFECTS, Effect, Terms, make_effect, parse_effect
from carslam.sim.model import (
    PROFILES,
    CarModel,
    CarParams,
    load_model,
    profile_params,
    resolve_model,
)
from carslam.sim.source import SimSource
from carslam.sim.world import World, builtin_worlds, load_world

__all__ = [
    "EFFECTS",
    "PROFILES",
    "CarModel",
    "CarParams",
    "CommandScript",
    "Effect",
    "RecordedCommands",
    "RouteDriver",
    "SimSource",
    "Terms",
    "World",
    "builtin_drives",
    "builtin_worlds",
    "load_drive",
    "load_model",
    "load_world",
    "make_effect",
    "parse_effect",
    "profile_params",
    "resolve_model",
]
