"""The simulated car: track, physics, fisheye camera, expert teacher, laps and wall hits (numpy + OpenCV).

Public API: SimConfig, Simulator, Truth, SimBackend, VirtualClock, Teacher, SpeedPlan, REGIMES, make_sim,
SimCar, LapEvent, InfractionEvent, TurnEvent, Track, get_track, load_track_file, CarParams, CameraParams,
LabVariance, load_car_file, the errors.
Names load on first use (PEP 562), so `drivelab --help` and `drivelab.sim.cli` do not import numpy or OpenCV.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivelab.sim.backend import SimBackend, SimCar, SimClosedError, VirtualClock, make_sim
    from drivelab.sim.camera import CameraParams
    from drivelab.sim.carfile import load_car_file
    from drivelab.sim.config import SimConfig
    from drivelab.sim.errors import SimConfigError, SimError, TrackError
    from drivelab.sim.events import InfractionEvent, LapEvent, SimEvent, TurnEvent
    from drivelab.sim.physics import CarParams
    from drivelab.sim.teacher import REGIMES, SpeedPlan, Teacher, parse_speed
    from drivelab.sim.track import Track
    from drivelab.sim.trackfile import load_track_file, track_from_spec
    from drivelab.sim.tracks import get_track
    from drivelab.sim.variance import LabVariance
    from drivelab.sim.world import Simulator, Truth

_WHERE = {
    "backend": ("SimBackend", "SimCar", "SimClosedError", "VirtualClock", "make_sim"),
    "camera": ("CameraParams",),
    "carfile": ("load_car_file",),
    "config": ("SimConfig",),
    "errors": ("SimConfigError", "SimError", "TrackError"),
    "events": ("InfractionEvent", "LapEvent", "SimEvent", "TurnEvent"),
    "physics": ("CarParams",),
    "teacher": ("REGIMES", "SpeedPlan", "Teacher", "parse_speed"),
    "track": ("Track",),
    "trackfile": ("load_track_file", "track_from_spec"),
    "tracks": ("get_track",),
    "variance": ("LabVariance",),
    "world": ("Simulator", "Truth"),
}
_MODULE_OF = {name: module for module, names in _WHERE.items() for name in names}

__all__ = [
    "REGIMES",
    "CameraParams",
    "CarParams",
    "InfractionEvent",
    "LabVariance",
    "LapEvent",
    "SimBackend",
    "SimCar",
    "SimClosedError",
    "SimConfig",
    "SimConfigError",
    "SimError",
    "SimEvent",
    "Simulator",
    "SpeedPlan",
    "Teacher",
    "Track",
    "TrackError",
    "Truth",
    "TurnEvent",
    "VirtualClock",
    "get_track",
    "load_car_file",
    "load_track_file",
    "make_sim",
    "parse_speed",
    "track_from_spec",
]


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'drivelab.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"drivelab.sim.{module}"), name)
    globals()[name] = value
    return value
