"""The headless executor (drivelab.sim.run): results equal the recorded session's events, determinism, the
lap-time law, the safety stop, the search finding a measured limit, and errors.

A measured fact the search test relies on (tartu17, seed 0, nominal 24 ms compute, no delay, no lab
variance): the teacher steering at constant throttle drives clean flying laps at 0.5, 0.6 and 0.7 (9.47,
8.02, 7.21 s) and hits walls at 0.8 (two in three laps): its fastest safe throttle in steps of 0.1 is 0.7.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import onnx
import pytest
from onnx import TensorProto, helper

from car_agent.pilots.onnx import OnnxPilot, load_model_dir
from drivelab.core.events import EventKind, EventSource
from drivelab.core.recording import SessionReader, read_meta
from drivelab.core.runs import (
    ModelPilot,
    RunResult,
    RunSpec,
    RunSpecError,
    SearchSpec,
    TeacherPilot,
    fastest_safe_lap,
    results_from_events,
)
from drivelab.sim.run import run_headless
from tests.unit.car.onnx_models import card_for

WALL_TIMES = {"wall_s", "realtime_factor", "started_at", "finished_at", "session_id"}


def constant_steering_model(path: Path, steering: float, model_id: str = "m-const") -> OnnxPilot:
    """A real ONNX artifact whose steering is `steering` whatever it sees (it drives into a wall)."""
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["m"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Reshape", ["m", "col"], ["m2"]),
        helper.make_node("Mul", ["m2", "zero"], ["z"]),
        helper.make_node("Add", ["z", "c"], ["steer"]),
    ]
    inits = [
        helper.make_tensor("col", TensorProto.INT64, [2], [-1, 1]),
        helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
        helper.make_tensor("c", TensorProto.FLOAT, [1, 1], [steering]),
    ]
    graph = helper.make_graph(
        nodes,
        "const",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 120, 160, 3])],
        [helper.make_tensor_value_info("steer", TensorProto.FLOAT, ["batch", 1])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    data = model.SerializeToString()
    path.mkdir(parents=True)
    (path / "model.onnx").write_bytes(data)
    (path / "card.json").write_text(json.dumps(card_for(data, model_id=model_id)))
    return load_model_dir(path)


def teacher_spec(**kw: object) -> RunSpec:
    fields: dict[str, object] = {"pilot": {"kind": "teacher"}, "speed": {"kind": "throttle", "throttle": 0.6}}
    fields.update({"laps": 2, **kw})
    return RunSpec.model_validate(fields)


def test_results_equal_the_recorded_sessions_events(tmp_path: Path) -> None:
    spec = teacher_spec(speed={"kind": "teacher_speed", "m_s": 1.6}, delay_ms=150, laps=3, tags=["d150"])
    progress: list[int] = []
    result = run_headless(spec, tmp_path, on_progress=lambda p: progress.append(p.laps))
    assert result.completed and len(result.laps) == 3 and result.infractions > 0  # 150 ms at 1.6 m/s: hits
    session = tmp_path / result.session_id
    events = SessionReader(session).events()
    laps = [e for e in events if e.kind == EventKind.LAP]
    hits = [e for e in events if e.kind == EventKind.INFRACTION]
    assert len(laps) == 4  # the out lap and three flying laps
    derived = results_from_events(events)
    assert derived.laps == result.laps and derived.out_lap == result.out_lap
    assert [x.lap_time_s for x in result.laps] == [e.lap_time_s for e in laps[1:]]
    assert result.infractions + result.uncounted_infractions == len(hits)
    assert [x.infractions for x in result.laps] == [
        e.data["infractions"] for e in laps[1:]
    ]  # the sim's count
    meta = read_meta(session)
    assert RunResult.model_validate(meta.provenance["run"]) == result  # the session carries its result
    assert (meta.teacher_speed_m_s, meta.artificial_delay_ms, meta.tags) == (1.6, 150.0, ("d150",))
    assert progress[-1] == 3 and progress == sorted(progress)
    assert result.frames == result.decisions > 0  # each recorded frame is a decided one
    assert result.realtime_factor is not None and result.realtime_factor > 1.0


def test_same_spec_and_seed_same_result(tmp_path: Path) -> None:
    spec = teacher_spec(seed=7, delay_ms=50, pipelined=True)
    a = run_headless(spec, tmp_path / "a")
    b = run_headless(spec, tmp_path / "b")
    assert a.model_dump(exclude=WALL_TIMES) == b.model_dump(exclude=WALL_TIMES)
    other = run_headless(spec.model_copy(update={"seed": 8}), tmp_path / "c")
    assert [x.lap_time_s for x in other.laps] != [x.lap_time_s for x in a.laps]


def test_the_specs_variance_switches_the_world(tmp_path: Path) -> None:
    assert teacher_spec().variance == "all" and teacher_spec(variance=" Servo, PACE").variance == "servo,pace"
    with pytest.raises(ValueError, match="variance must be all, none or"):
        teacher_spec(variance="servo,rain")
    search = SearchSpec(pilot=TeacherPilot(), variable="throttle", start=0.5, step=0.1, variance="none")
    assert search.run_spec(0.6, 2).variance == "none"  # every step of a search drives the same lab
    quiet = run_headless(teacher_spec(variance="none", laps=1), tmp_path / "a")
    meta = read_meta(tmp_path / "a" / quiet.session_id)
    assert meta.provenance["lab"]["variance"] == "none" and meta.provenance["lab"]["start_pose"] is None
    assert quiet.spec.variance == "none"


def test_lap_time_target_is_held_with_the_tuners_law(tmp_path: Path) -> None:
    # no lab variance: the operator's wandering pace would hide the law's lap-by-lap steps
    spec = teacher_spec(speed={"kind": "lap_time", "target_s": 11.0, "start": 1.3}, laps=5, variance="none")
    result = run_headless(spec, tmp_path)
    speeds = result.teacher_speed_per_lap
    assert speeds is not None and result.throttle_per_lap is None
    # the out lap is not judged: lap 2 (the first counted) drives at the start too; then +0.1 m/s at most
    assert speeds[:2] == pytest.approx([1.3, 1.4])
    assert all(b >= a for a, b in itertools.pairwise(speeds))
    assert abs(result.laps[-1].lap_time_s / 11.0 - 1.0) < 0.01
    changes = [
        e
        for e in SessionReader(tmp_path / result.session_id).events()
        if e.kind == EventKind.PILOT_OPTIONS and e.source == EventSource.SERVER
    ]
    assert [e.data["teacher_speed_m_s"] for e in changes][: len(speeds) - 1] == pytest.approx(speeds[1:])


def test_max_infractions_stops_a_crashing_model(tmp_path: Path) -> None:
    model = constant_steering_model(tmp_path / "m", 1.0)
    spec = RunSpec(
        pilot=ModelPilot(model_id="m-const"),
        speed={"kind": "throttle", "throttle": 0.4},  # type: ignore[arg-type]
        laps=3,
        max_infractions=3,
    )
    result = run_headless(spec, tmp_path / "sessions", model)
    assert not result.completed and "max_infractions 3" in result.detail
    assert result.laps == [] and result.mean_clean_lap_s is None and result.uncounted_infractions == 3
    assert result.model_id == "m-const"
    meta = read_meta(tmp_path / "sessions" / result.session_id)
    assert (meta.mode, meta.model_id, meta.throttle) == ("pilot_steering", "m-const", 0.4)


def test_search_finds_the_teachers_measured_throttle_limit(tmp_path: Path) -> None:
    spec = SearchSpec(
        pilot=TeacherPilot(), variable="throttle", start=0.5, step=0.1, final_laps=2, variance="none"
    )
    result = fastest_safe_lap(spec, lambda s: run_headless(s, tmp_path))
    assert [(s.value, s.verdict) for s in result.steps] == [
        (0.5, "clean"),
        (0.6, "clean"),
        (0.7, "clean"),
        (0.8, "regular"),
    ]
    assert result.chosen_value == 0.7 and result.final is not None and result.final.infractions == 0
    assert result.fastest_safe_lap_s == pytest.approx(7.21, abs=0.02)  # run.THROTTLE_LAP_TIMES at 0.7


def test_search_of_a_pilot_that_never_laps_clean_is_infinity(tmp_path: Path) -> None:
    model = constant_steering_model(tmp_path / "m", -1.0)
    spec = SearchSpec(pilot=ModelPilot(model_id="m-const"), variable="throttle", start=0.3, step=0.1)
    result = fastest_safe_lap(spec, lambda s: run_headless(s, tmp_path / "sessions", model))
    assert [s.verdict for s in result.steps] == ["regular"]
    assert (result.fastest_safe_lap_s, result.final, result.chosen_value) == (None, None, None)


def test_errors(tmp_path: Path) -> None:
    model = constant_steering_model(tmp_path / "m", 0.0)
    with pytest.raises(RunSpecError, match="unknown track 'moon'"):
        run_headless(teacher_spec(track="moon"), tmp_path)
    model_spec = teacher_spec(pilot={"kind": "model", "model_id": "m-other"})
    with pytest.raises(RunSpecError, match="give its ONNX model artifact"):
        run_headless(model_spec, tmp_path)
    with pytest.raises(RunSpecError, match="but the artifact is 'm-const'"):
        run_headless(model_spec, tmp_path, model)
    with pytest.raises(RunSpecError, match="drives without a model"):
        run_headless(teacher_spec(), tmp_path, model)
    assert not any(tmp_path.glob("s*"))  # nothing was recorded


def test_initial_throttle_follows_the_measured_table() -> None:
    from drivelab.sim.run import initial_throttle

    assert initial_throttle(9.57, 17.0) == pytest.approx(0.5, abs=0.005)
    assert 0.5 < initial_throttle(8.5, 17.0) < 0.6
    assert initial_throttle(5.0, 17.0) == 0.7  # faster than the table: its fastest throttle
