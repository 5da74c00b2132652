"""The simulated car: track, physics, fisheye camera, expert teacher, laps and wall hits (numpy + OpenCV).

Public API: SimConfig, Simulator, Truth, SimBackend, VirtualClock, Teacher, SpeedPlan, REGIMES, make_sim,
SimCar, LapEvent, InfractionEvent, Track, get_track, load_track_file, CarParams, CameraParams, the errors.
"""

from car_agent.sim.backend import SimBackend, SimCar, SimClosedError, VirtualClock, make_sim
from car_agent.sim.camera import CameraParams
from car_agent.sim.config import SimConfig
from car_agent.sim.errors import SimConfigError, SimError, TrackError
from car_agent.sim.events import InfractionEvent, LapEvent, SimEvent
from car_agent.sim.physics import CarParams
from car_agent.sim.teacher import REGIMES, SpeedPlan, Teacher, parse_speed
from car_agent.sim.track import Track
from car_agent.sim.trackfile import load_track_file, track_from_spec
from car_agent.sim.tracks import get_track
from car_agent.sim.world import Simulator, Truth

__all__ = [
    "REGIMES",
    "CameraParams",
    "CarParams",
    "InfractionEvent",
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
    "VirtualClock",
    "get_track",
    "load_track_file",
    "make_sim",
    "parse_speed",
    "track_from_spec",
]
