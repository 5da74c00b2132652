"""Drive the simulated car with the teacher through the real drive loop for N laps.

This is what `drivelab sim drive`, `drivelab sim preview`, the benchmark and the tests run.

The loop is `car_agent.drive.DriveLoop` with a `VirtualClock`: the delay pipeline is exactly the car agent's.
Compute time is nominal by default (the paper's 24 ms on a Raspberry Pi 4): a measured compute time would make
virtual-time runs depend on the host's speed, and no longer a pure function of the seed. With the world's
`variance.compute` on (the default) each frame's nominal compute time is drawn with the paper's spread (mean
24 ms, p99 40 ms), seeded from the world's seed (`drivelab.sim.variance.lab_delay`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from car_agent.drive import DelayConfig, DriveLoop, StepRecord
from drivelab.sim.backend import SimBackend, VirtualClock
from drivelab.sim.config import SimConfig
from drivelab.sim.events import InfractionEvent, LapEvent, SimEvent
from drivelab.sim.teacher import SpeedPlan, Teacher
from drivelab.sim.variance import lab_delay
from drivelab.sim.world import Simulator

SECONDS_PER_LAP_LIMIT = 120.0  # a run gives up after this much sim time per lap asked for


@dataclass
class DriveResult:
    """Laps, infractions and loop figures of one run."""

    laps: list[LapEvent]
    infractions: list[InfractionEvent]
    sim_time_s: float
    wall_time_s: float
    frames: int
    loop: dict[str, float | int]
    completed: bool  # False when the sim-time limit ran out before the laps were done
    samples: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # t, x, y, yaw, v

    @property
    def lap_times(self) -> list[float]:
        return [lap.lap_time for lap in self.laps]

    @property
    def flying_lap_times(self) -> list[float]:
        """Lap times from lap 2 on (lap 1 is a standing start); lap 1 alone when it is the only one."""
        times = self.lap_times
        return times[1:] if len(times) > 1 else times

    def to_dict(self) -> dict[str, Any]:
        flying = self.flying_lap_times
        return {
            "laps": [
                {"lap": e.lap, "lap_time_s": round(e.lap_time, 3), "infractions": e.infractions}
                for e in self.laps
            ],
            "lap_time_mean_s": round(float(np.mean(flying)), 3) if flying else None,
            "lap_time_median_s": round(float(np.median(flying)), 3) if flying else None,
            "infractions": len(self.infractions),
            "infraction_events": [e.to_dict() for e in self.infractions],
            "completed": self.completed,
            "sim_time_s": round(self.sim_time_s, 3),
            "wall_time_s": round(self.wall_time_s, 3),
            "frames": self.frames,
            "realtime_factor": round(self.sim_time_s / max(self.wall_time_s, 1e-9), 1),
            "loop": self.loop,
        }


def drive_laps(
    laps: int,
    *,
    config: SimConfig | None = None,
    plan: SpeedPlan | str = "fast",
    delay: DelayConfig | None = None,
    predictive: bool = False,
    on_event: Callable[[SimEvent], None] | None = None,
    sample_every: int = 0,
    on_frame: Callable[[StepRecord], None] | None = None,
) -> DriveResult:
    """Drive `laps` laps with the teacher in virtual time; `sample_every` > 0 samples the pose every n."""
    if laps < 1:
        raise ValueError(f"laps must be >= 1, got {laps}")
    config = config or SimConfig()
    delay = lab_delay(delay or DelayConfig(compute="nominal"), config)
    sim = Simulator(config)
    backend = SimBackend(sim)
    clock = VirtualClock(sim)
    latency = (delay.nominal_compute_s if delay.compute == "nominal" else 0.0) + delay.artificial_delay_s
    teacher = Teacher(sim, plan, predictive=predictive, latency_s=latency)
    stop = threading.Event()
    laps_seen: list[LapEvent] = []
    hits: list[InfractionEvent] = []
    samples: list[tuple[float, float, float, float, float]] = []
    decisions = 0

    def sink(record: StepRecord) -> None:
        nonlocal decisions
        decisions += 1
        for event in sim.drain_events():
            if isinstance(event, LapEvent):
                laps_seen.append(event)
            elif isinstance(event, InfractionEvent):  # not the turn (near-miss) events
                hits.append(event)
            if on_event is not None:
                on_event(event)
        if sample_every and decisions % sample_every == 0:
            car = sim.car
            samples.append((sim.time, car.x, car.y, car.yaw, car.v))
        if on_frame is not None:
            on_frame(record)
        if len(laps_seen) >= laps:
            stop.set()

    loop = DriveLoop(backend, teacher, clock, delay=delay, sinks=[sink])
    t0 = time.perf_counter()
    stats = loop.run(stop, until=laps * SECONDS_PER_LAP_LIMIT)
    wall = time.perf_counter() - t0
    for event in sim.drain_events():
        if isinstance(event, LapEvent):
            laps_seen.append(event)
        elif isinstance(event, InfractionEvent):
            hits.append(event)
    backend.close()
    return DriveResult(
        laps=laps_seen[:laps],
        infractions=hits,
        sim_time_s=sim.time,
        wall_time_s=wall,
        frames=stats.frames,
        loop=stats.summary(),
        completed=len(laps_seen) >= laps,
        samples=samples,
    )
