"""The lap-time tuner on a fake hub: a car whose pace follows its throttle and fades with time."""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import Callable
from typing import Any, cast

from drivelab.core import wire
from drivelab.core.events import Event, EventKind, EventSource
from server.hub import CarHub, CarLink, CommandResult
from server.tuner import LapTimeTuner
from tests.car_states import car_state

LAP_M = 17.0


class FakeHub:
    """What the tuner uses of CarHub: cars, listeners, record_event, broadcast_cars and command (acked at
    once, the car's state updated as a car would)."""

    def __init__(self, state: wire.CarState) -> None:
        self.cars = {"c": CarLink("c", connected=True, state=state)}
        self.events: list[Event] = []
        self.commands: list[tuple[wire.AnyCommand, EventSource, str]] = []
        self.frame_listeners: list[Callable[[str, wire.FrameHeader], None]] = []
        self.event_listeners: list[Callable[[str, Event], None]] = []

    def add_event_listener(self, fn: Callable[[str, Event], None]) -> None:
        self.event_listeners.append(fn)

    def add_frame_listener(self, fn: Callable[[str, wire.FrameHeader], None]) -> None:
        self.frame_listeners.append(fn)

    def record_event(self, car_id: str, event: Event) -> None:
        self.events.append(event)

    def broadcast_cars(self) -> None:
        pass

    async def command(self, car_id: str, command: wire.AnyCommand, **kw: Any) -> CommandResult:
        self.commands.append((command, kw["source"], kw["detail"]))
        link = self.cars[car_id]
        assert link.state is not None
        fields = command.model_dump(exclude={"kind"}, exclude_none=True)
        link.state = link.state.model_copy(update=fields)
        return CommandResult(f"t{len(self.commands)}", "acked")

    @property
    def state(self) -> wire.CarState:
        state = self.cars["c"].state
        assert state is not None
        return state


def driving(**kw: Any) -> wire.CarState:
    """The teacher steering at a constant throttle 0.35 (teacher speed 1.2 m/s when on its plan)."""
    base: dict[str, Any] = dict(
        mode="teacher",
        throttle=0.35,
        teacher_speed_m_s=1.2,
        teacher_throttle="constant",
        throttle_source="constant",
    )
    return car_state(**{**base, **kw})


class Car:
    """Speed follows the throttle (or the teacher's speed) at once and fades 0.1 % per lap (the battery)."""

    def __init__(self, hub: FakeHub, tuner: LapTimeTuner) -> None:
        self.hub, self.tuner = hub, tuner
        self.t, self.seq, self.lap, self.along = 100.0, 0, 0, 0.0
        self.lap_started = self.t
        self.lap_times: list[float] = []
        self.top_speed = float("inf")  # what the car can reach at all (its max throttle, a flat battery)

    def speed(self) -> float:
        st = self.hub.state
        fade = 1.0 - 0.001 * self.lap
        if st.throttle_source == "speed_plan":
            return min((st.teacher_speed_m_s or 0.0) * 0.97, self.top_speed) * fade
        return max(0.0, 4.0 * (min(st.throttle, st.max_throttle) - 0.08)) * fade

    async def drive(self, laps: int, *, stop_in_lap: int | None = None) -> None:
        target = self.lap + laps
        while self.lap < target:
            self.t += 0.05
            self.seq += 1
            v = 0.0 if (stop_in_lap == self.lap and 40 < self.seq % 1000 < 60) else self.speed()
            self.along += v * 0.05
            header = wire.FrameHeader(
                seq=self.seq, capture_time=self.t, steering=0.0, throttle=0.3, mode="teacher"
            )
            header = header.model_copy(update={"speed": v})
            for fn in self.hub.frame_listeners:
                fn("c", header)
            if self.along >= LAP_M:
                self.along -= LAP_M
                self.lap += 1
                self.lap_times.append(self.t - self.lap_started)
                lap = Event(
                    kind=EventKind.LAP,
                    source=EventSource.SIM,
                    time=self.t,
                    lap=self.lap,
                    lap_time_s=self.t - self.lap_started,
                    data={"infractions": 0},
                )
                self.lap_started = self.t
                for fn2 in self.hub.event_listeners:
                    fn2("c", lap)
            await asyncio.sleep(0)  # the tuner's commands run on the loop


def setup(state: wire.CarState) -> tuple[FakeHub, LapTimeTuner, Car]:
    hub = FakeHub(state)
    tuner = LapTimeTuner(cast(CarHub, hub))
    return hub, tuner, Car(hub, tuner)


def test_a_target_lap_time_is_reached_from_a_slow_throttle_and_held_as_the_pace_fades() -> None:
    async def run() -> None:
        hub, tuner, car = setup(driving(throttle=0.30))  # 0.30 laps in ~19.3 s; the target needs ~0.40
        tuner.set_target("c", lap_time_s=13.0)
        await car.drive(40)
        late = car.lap_times[8:]
        assert all(abs(t / 13.0 - 1) <= 0.03 for t in late), late
        assert car.lap_times[1] > 13.0 * 1.2  # it started far off
        made = [c for c, _, _ in hub.commands]
        assert made and all(isinstance(c, wire.SetThrottle) for c in made)
        assert all(
            src == EventSource.SERVER and detail.startswith("tuner: ") for _, src, detail in hub.commands
        )
        steps = [b.throttle - a.throttle for a, b in itertools.pairwise(made)]  # type: ignore[union-attr]
        assert max(abs(s) for s in steps) <= 0.03 + 1e-9  # bounded steps
        assert any("projected lap" in d for _, _, d in hub.commands)  # corrected within a lap too
        public = tuner.target("c")
        assert public is not None and public.status == "holding" and public.controls == "throttle"
        assert public.adjustments == len(made)
        assert hub.cars["c"].target == public  # what CarPublic shows

    asyncio.run(run())


def test_never_above_the_cars_max_throttle_and_it_says_so() -> None:
    async def run() -> None:
        hub, tuner, car = setup(driving(throttle=0.35, max_throttle=0.38))
        tuner.set_target("c", lap_time_s=11.0)  # needs ~0.47
        await car.drive(15)
        assert max(c.throttle for c, _, _ in hub.commands) <= 0.38  # type: ignore[union-attr]
        public = tuner.target("c")
        assert public is not None and "max throttle" in public.reason

    asyncio.run(run())


def test_the_teacher_speed_plan_is_adjusted_through_teacher_speed() -> None:
    async def run() -> None:
        hub, tuner, car = setup(driving(teacher_throttle="speed_plan", throttle_source="speed_plan"))
        tuner.set_target("c", speed_m_s=1.5)
        await car.drive(25)
        assert hub.commands and all(isinstance(c, wire.SetPilotOptions) for c, _, _ in hub.commands)
        mean = LAP_M / car.lap_times[-1]
        assert abs(mean / 1.5 - 1) < 0.03
        assert hub.state.teacher_speed_m_s is not None and hub.state.teacher_speed_m_s > 1.5  # it loses 3 %

    asyncio.run(run())


def test_the_teacher_speed_is_not_wound_up_past_what_the_car_reaches() -> None:
    """A car held back (its max throttle) cannot follow a higher teacher speed: raising it without end only
    stored up a lurch for the moment the limit went (a review saw 1.14 -> 2.84 m/s, then wall hits)."""

    async def run() -> None:
        hub, tuner, car = setup(driving(teacher_throttle="speed_plan", throttle_source="speed_plan"))
        car.top_speed = 1.3
        tuner.set_target("c", lap_time_s=LAP_M / 2.0)  # 2 m/s: out of its reach
        await car.drive(30)
        assert hub.state.teacher_speed_m_s is not None
        assert hub.state.teacher_speed_m_s <= 1.3 + 2 * tuner.settings.max_speed_step_m_s
        public = tuner.target("c")
        assert public is not None and "cannot go further" in public.reason, public.reason

    asyncio.run(run())


def test_it_stops_adjusting_and_says_why_when_the_car_is_stopped_or_gone() -> None:
    async def run() -> None:
        hub, tuner, car = setup(driving(throttle=0.30))
        tuner.set_target("c", lap_time_s=13.0)
        await car.drive(3)
        link = hub.cars["c"]
        cases: list[tuple[dict[str, Any], str]] = [
            ({"state": driving(throttle=0.30, estopped=True, armed=False, stop_reason="estop")}, "e-stopped"),
            ({"state": driving(throttle=0.30, armed=False, stop_reason="watchdog")}, "stopped (watchdog)"),
            ({"state": driving(mode="user", throttle=0.30, throttle_source="user")}, "mode user"),
            ({"connected": False}, "disconnected"),
        ]
        for change, why in cases:
            link.state, link.connected = driving(throttle=0.30), True
            await car.drive(2)
            before = len(hub.commands)
            for name, value in change.items():
                setattr(link, name, value)
            await car.drive(3)
            public = tuner.target("c")
            assert public is not None and public.status == "paused" and why in public.reason, public
            assert len(hub.commands) == before  # nothing sent while paused
            assert any(e.source == EventSource.SERVER and why in e.detail for e in hub.events)
        link.state, link.connected = driving(throttle=0.30), True
        await car.drive(3)
        assert tuner.target("c").status != "paused"  # type: ignore[union-attr]

    asyncio.run(run())


def test_a_lap_with_a_stop_in_it_is_not_judged_and_clearing_the_target_stops_it() -> None:
    async def run() -> None:
        hub, tuner, car = setup(driving(throttle=0.40))
        tuner.set_target("c", lap_time_s=13.0)
        await car.drive(3)
        sent = len(hub.commands)
        await car.drive(1, stop_in_lap=car.lap)
        public = tuner.target("c")
        assert public is not None and "not judged" in public.reason
        assert len(hub.commands) == sent
        tuner.set_target("c")
        assert tuner.target("c") is None and hub.cars["c"].target is None
        await car.drive(3)
        assert len(hub.commands) == sent
        assert [e.detail for e in hub.events if e.source == EventSource.OPERATOR][-1] == "target cleared"

    asyncio.run(run())


def test_hostile_lap_streams_stay_bounded_and_raise_nothing() -> None:
    """Crossings dated after every frame waited in an unbounded list (100k of them: 143 MB); crossings at
    one instant divided by a zero distance on every event."""
    from server.tuner import MAX_PENDING_LAPS

    async def run() -> None:
        hub, tuner, car = setup(driving(teacher_throttle="speed_plan", throttle_source="speed_plan"))
        tuner.set_target("c", speed_m_s=1.5)
        await car.drive(3)
        state = tuner._cars["c"]
        for k in range(5000):  # far ahead of the car's frames
            lap = Event(
                kind=EventKind.LAP, source=EventSource.SIM, time=1e6 + k, lap=100 + k, lap_time_s=10.0
            )
            for fn in hub.event_listeners:
                fn("c", lap)
        assert len(state.pending) <= MAX_PENDING_LAPS
        same = Event(kind=EventKind.LAP, source=EventSource.SIM, time=car.t, lap=1, lap_time_s=10.0)
        state.pending.clear()
        for _ in range(50):  # at the car's latest frame, again and again
            for fn in hub.event_listeners:
                fn("c", same)
        await car.drive(2)  # and it goes on tuning
        public = tuner.target("c")
        assert public is not None and public.status in ("holding", "waiting")

    asyncio.run(run())
