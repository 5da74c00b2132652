"""A real lab's variance (drivelab/sim/variance.py, car_agent/compute_time.py): each source seeded, switchable
and independent of the others; the compute-time distribution; the world it draws; seed variance of laps."""

from __future__ import annotations

import math
import time
from dataclasses import fields, replace

import numpy as np
import pytest

from car_agent.compute_time import ComputeTimes, lognormal_sigma
from car_agent.drive import DelayConfig, StepRecord
from drivelab.core.types import Observation
from drivelab.core.variance import VARIANCE_SOURCES, variance_sources, variance_text
from drivelab.sim import SimConfig, SimConfigError, Simulator, Teacher, get_track
from drivelab.sim.session import drive_laps
from drivelab.sim.variance import (
    FRICTION_CLEAN,
    FRICTION_DUST,
    SOURCES,
    FrictionField,
    FrictionPatch,
    LabVariance,
    draw_lab,
    lab_delay,
    parse_variance,
    source_rng,
    source_seed,
)

NONE = LabVariance.none()
DRAWN = ("start_pose", "friction", "servo", "battery", "compute")  # what draw_lab draws


def only(*names: str) -> LabVariance:
    return LabVariance(**{n: n in names for n in SOURCES})


def config(seed: int = 0, variance: LabVariance | None = None) -> SimConfig:
    return SimConfig(seed=seed, variance=variance or LabVariance()).with_effects(False)


# ---- switches and seeds ------------------------------------------------------------------------------------


def test_switches_parse_and_describe_round_trip() -> None:
    assert parse_variance("all") == LabVariance() and parse_variance(" None ") == NONE
    v = parse_variance("pace, compute")
    assert v.enabled == ("compute", "pace") and v.describe() == "compute,pace"
    assert (
        parse_variance(v.describe()) == v and LabVariance().describe() == "all" and NONE.describe() == "none"
    )
    assert SOURCES == VARIANCE_SOURCES and variance_text(variance_sources("servo,battery")) == "servo,battery"
    for bad in ("", "warp", "compute,warp", ","):
        with pytest.raises(SimConfigError, match="variance must be all, none or"):
            parse_variance(bad)
    with pytest.raises(SimConfigError, match=r"LabVariance\.servo must be true or false"):
        LabVariance(servo=1)  # type: ignore[arg-type]
    with pytest.raises(SimConfigError, match=r"SimConfig\.variance must be a LabVariance"):
        SimConfig(variance="all")  # type: ignore[arg-type]


def test_source_generators_are_stable_and_independent() -> None:
    # crc32 of the name and numpy's SeedSequence: the same in every process (hash() would not be)
    assert source_seed(0, "compute") == 9097161268865725573
    a, b = source_rng(5, "friction").random(4), source_rng(5, "friction").random(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, source_rng(6, "friction").random(4))  # another seed
    assert not np.array_equal(a, source_rng(5, "servo").random(4))  # another source
    assert len({source_seed(s, n) for s in range(4) for n in SOURCES}) == 4 * len(SOURCES)
    with pytest.raises(SimConfigError, match="unknown variance source"):
        source_rng(0, "weather")


def _draws(seed: int, variance: LabVariance) -> dict[str, object]:
    d = draw_lab(config(seed, variance), get_track("tartu17").room)
    return {
        "start_pose": d.start,
        "friction": None if d.friction is None else d.friction.patches,
        "servo": None if d.servo_trim_deg is None else (d.servo_trim_deg, d.servo_backlash_deg),
        "battery": d.start_charge_fraction,
        "compute": d.compute_seed,
    }


def test_each_source_draws_the_same_whatever_the_other_switches() -> None:
    all_on = _draws(3, LabVariance())
    assert all(all_on[name] is not None for name in DRAWN)
    assert _draws(3, NONE) == dict.fromkeys(DRAWN)
    for name in DRAWN:
        alone = _draws(3, only(name))
        assert alone[name] == all_on[name], name  # its draw does not depend on the others' switches
        assert all(alone[other] is None for other in DRAWN if other != name)
        without = _draws(3, replace(LabVariance(), **{name: False}))
        assert without[name] is None and all(without[o] == all_on[o] for o in DRAWN if o != name)
    assert _draws(4, LabVariance()) != all_on  # another seed, other draws


# ---- the world they make -----------------------------------------------------------------------------------


def test_none_is_the_noise_free_world_of_the_seed() -> None:
    sim = Simulator(config(2, NONE))
    assert sim.params == SimConfig().car and sim.lab.friction is None and sim.lab.start is None
    x, y, h = sim.track.pose_at(0.0)
    truth = sim.truth()
    assert (truth.x, truth.y, truth.yaw, truth.odometer) == (x, y, h, 0.0)  # exactly on the line
    a = drive_laps(2, config=config(2, NONE), plan="fast")
    b = drive_laps(2, config=config(2, NONE), plan="fast")
    assert a.lap_times == b.lap_times and a.loop["compute_ms_p50"] == 24.0  # a function of the seed alone


def test_each_source_changes_only_its_part_of_the_world() -> None:
    base = SimConfig().car
    changed = {f.name for f in fields(base)}

    def diff(sim: Simulator) -> set[str]:
        return {n for n in changed if getattr(sim.params, n) != getattr(base, n)}

    servo = Simulator(config(1, only("servo")))
    assert diff(servo) == {"servo_trim_deg", "servo_backlash_deg"}
    assert abs(servo.params.servo_trim_deg) <= 1.0 and 0.5 <= servo.params.servo_backlash_deg <= 2.0
    assert servo.truth().wheel_angle == pytest.approx(math.radians(servo.params.servo_trim_deg))
    battery = Simulator(config(1, only("battery")))
    assert diff(battery) == {"start_charge"} and 0.7 <= battery.truth().state_of_charge <= 1.0
    for name in ("start_pose", "friction", "compute", "lighting", "pace"):
        assert diff(Simulator(config(1, only(name)))) == set(), name
    on_line = Simulator(config(1, only("friction"))).truth()
    assert (on_line.lateral, on_line.heading_error) == (0.0, 0.0)
    assert Simulator(config(1, only("start_pose"))).truth().lateral != 0.0


def test_the_car_is_put_down_on_the_track_facing_forward() -> None:
    edge = SimConfig().car.body_width / 2
    seen = []
    for seed in range(40):
        sim = Simulator(config(seed, only("start_pose")))
        t, start = sim.truth(), sim.lab.start
        assert start is not None
        assert abs(t.lateral - start.across_m) < 1e-9 and abs(t.lateral) <= 0.03
        assert abs(math.degrees(t.heading_error) - start.yaw_deg) < 1e-6 and abs(start.yaw_deg) <= 3.0
        assert abs(math.remainder(t.progress, sim.track.length)) <= 0.05 + 1e-9
        assert t.odometer == pytest.approx(start.along_m)  # a whole out lap whichever side of the line
        reach = edge * abs(math.cos(t.heading_error)) + 0.15 * abs(math.sin(t.heading_error))
        assert abs(t.lateral) + reach < sim.track.width / 2 - 0.15  # far inside the edges
        seen.append((start.along_m, start.across_m, start.yaw_deg))
    spread = np.ptp(np.array(seen), axis=0)
    assert spread[0] > 0.07 and spread[1] > 0.04 and spread[2] > 4.0  # the whole documented range is used


def test_friction_field_is_in_range_and_looked_up_in_constant_time() -> None:
    room = get_track("tartu17").room
    kinds = set()
    for seed in range(6):
        field = FrictionField.draw(room, source_rng(seed, "friction"))
        values = np.unique(field.grid)
        assert FRICTION_DUST[0] <= values.min() and values.max() <= FRICTION_CLEAN[1]
        assert 1.0 in values and len(field.patches) >= 5  # most of the floor is plain
        kinds |= {p.kind for p in field.patches}
        last = field.patches[-1]  # painted last, so whole: its centre reads its value
        assert field.mu_scale(last.x, last.y) == last.mu_scale
        assert field.mu_scale(room.xmin - 5.0, room.ymax + 5.0) == field.grid[-1, 0]  # clamped to the room
    assert kinds == {"dust", "clean"}

    def lookup_s(field: FrictionField) -> float:
        xs = np.random.default_rng(1).uniform(room.xmin, room.xmax, 20_000).tolist()
        best = math.inf
        for _ in range(5):
            t0 = time.perf_counter()
            for x in xs:
                field.mu_scale(x, 1.0)
            best = min(best, time.perf_counter() - t0)
        return best

    one = FrictionField(room, [FrictionPatch("dust", 0.0, 0.0, 0.3, 0.9)])
    rng = np.random.default_rng(0)
    many = [FrictionPatch("clean", float(x), float(y), 0.2, 1.05) for x, y in rng.uniform(-3, 3, (400, 2))]
    assert lookup_s(FrictionField(room, many)) < 2.0 * lookup_s(one)  # O(1): independent of the patches


def test_the_floors_grip_reaches_the_tyres_exactly_where_the_car_drives_on_a_patch() -> None:
    blank = np.zeros((1, 1, 3), np.uint8)
    first_touches = []
    for seed in range(3):
        plain, patchy = Simulator(config(seed, NONE)), Simulator(config(seed, only("friction")))
        field = patchy.lab.friction
        assert field is not None
        teachers = [Teacher(sim, "fast") for sim in (plain, patchy)]
        first_touch = None
        for k in range(1600):  # 8 s of the teacher, deciding every 50 ms
            if k % 10 == 0:
                for sim, teacher in zip((plain, patchy), teachers, strict=True):
                    sim.actuate(teacher(Observation(blank, sim.time, k // 10 + 1)))
            same = (plain.car.x, plain.car.y, plain.car.yaw) == (patchy.car.x, patchy.car.y, patchy.car.yaw)
            if first_touch is None:
                assert same, (seed, k)  # the same world until the car first drives onto a patch
                if field.mu_scale(plain.car.x, plain.car.y) != 1.0:
                    first_touch = k
            plain.step(plain.params.dt)
            patchy.step(patchy.params.dt)
        assert first_touch is not None and plain.car.x != patchy.car.x  # and another one after it
        first_touches.append(first_touch)
    assert len(set(first_touches)) == len(first_touches)  # each seed's floor has its own patches


# ---- compute time ------------------------------------------------------------------------------------------


def test_compute_time_has_the_papers_mean_and_99th_percentile() -> None:
    assert lognormal_sigma() == pytest.approx(0.2311, abs=1e-4)
    assert type(ComputeTimes(7).draw(0.024)) is float  # a plain float, as a measured time is
    times = ComputeTimes(7)
    ms = np.array([times.draw(0.024) for _ in range(100_000)]) * 1000.0
    assert abs(ms.mean() - 24.0) < 1.0 and abs(np.percentile(ms, 99) - 40.0) < 2.0
    assert ms.min() > 0.0 and ms.std() > 4.0
    slow = ComputeTimes(7)
    ms50 = np.array([slow.draw(0.050) for _ in range(100_000)]) * 1000.0  # another nominal: scaled
    assert abs(ms50.mean() - 50.0) < 2.0 and abs(np.percentile(ms50, 99) - 50.0 * 40 / 24) < 4.0
    again = ComputeTimes(7)
    assert [again.draw(0.024) for _ in range(600)] == pytest.approx(ms[:600] / 1000.0, rel=1e-12)
    other = ComputeTimes(8)
    assert [other.draw(0.024) for _ in range(5)] != pytest.approx(ms[:5] / 1000.0)
    with pytest.raises(ValueError, match="p99 / mean"):
        lognormal_sigma(0.9)
    with pytest.raises(ValueError, match="seed"):
        ComputeTimes(-1)


def test_delay_config_validates_the_spread() -> None:
    with pytest.raises(ValueError, match="compute_spread"):
        DelayConfig(compute_spread=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="seed"):
        DelayConfig(seed=-1)
    nominal = DelayConfig(compute="nominal")
    on = lab_delay(nominal, config(3))
    assert on.compute_spread and on.seed == source_seed(3, "compute")
    assert not lab_delay(replace(nominal, compute_spread=True), config(3, NONE)).compute_spread
    assert not lab_delay(DelayConfig(compute="measured"), config(3)).compute_spread


def _compute_times(seed: int, variance: LabVariance) -> list[float]:
    seen: list[float] = []

    def grab(record: StepRecord) -> None:
        seen.append(record.compute_s)

    drive_laps(1, config=config(seed, variance), plan="expert", on_frame=grab)
    return seen


def test_the_drive_loop_draws_compute_times_per_frame_from_the_seed() -> None:
    constant = _compute_times(0, NONE)
    assert np.ptp(constant) < 1e-12 and constant[0] == pytest.approx(0.024)  # virtual clock rounding
    drawn = _compute_times(0, only("compute"))
    assert len(drawn) > 150 and abs(np.mean(drawn) - 0.024) < 0.0015 and np.std(drawn) > 0.003
    assert _compute_times(0, only("compute")) == drawn  # deterministic per seed
    assert _compute_times(1, only("compute")) != drawn


# ---- seed variance -----------------------------------------------------------------------------------------


def _flying(seed: int, variance: LabVariance, plan: str = "expert") -> list[float]:
    return drive_laps(3, config=config(seed, variance), plan=plan).lap_times[1:]


def test_lap_times_spread_across_seeds_with_the_labs_variance() -> None:
    # measured (expert, the sd of 8 seeds' mean of 2 flying laps): 0.005 s without variance, 0.036 s with
    # this module's sources (mostly servo trim and backlash), 0.44 s with all on (the operator's pace)
    quiet = [t for s in range(4) for t in _flying(s, NONE)]
    drawn_here = only("start_pose", "friction", "servo", "battery", "compute")
    mine = [np.mean(_flying(s, drawn_here)) for s in range(4)]
    everything = [np.mean(_flying(s, LabVariance())) for s in range(4)]
    assert np.std(quiet) < 0.02
    assert np.std(mine) > 0.01
    assert np.std(everything) > 0.1


def test_hit_counts_differ_across_seeds_at_a_marginal_setting() -> None:
    # measured: the plain teacher at the expert speed, 3 laps, 4 seeds: 30 ms delay gives 2, 0, 5, 1 hits
    # with all variance on and 0, 0, 0, 0 without; 40 ms gives 5, 2, 6, 4 and 3, 3, 3, 3
    counts = {}
    for delay_ms in (30.0, 40.0):
        delay = DelayConfig(compute="nominal", artificial_delay_s=delay_ms / 1000.0)
        counts[delay_ms] = [
            len(drive_laps(3, config=config(s), plan="expert", delay=delay).infractions) for s in range(4)
        ]
    assert any(len(set(c)) > 1 for c in counts.values()), counts
