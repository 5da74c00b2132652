"""The steps both studies share: collect data, clean it, train a model, drive a run, search a fastest lap.

Each is a step function (`study.graph`): ``fn(params, deps, out) -> result``, a pure function of its JSON
parameters and its dependencies' folders, writing into `out`. They are the project's own parts, not
copies: recording is `drivelab.sim.record.record_session` (the car's drive loop in virtual time),
on-policy runs and searches are `drivelab.sim.run.run_headless` and `drivelab.core.runs.fastest_safe_lap`,
training is `trainer.runs.train_run`.

`collect`     the simulator's expert on a speed plan ("expert" driver), or a model at a target lap time held
              lap by lap by the pace law (the paper's operator raising the throttle), for `frames` frames.
              `noise` {sd_deg, tau_s}: recovery data by noise injection — the servo wanders by that
              Ornstein-Uhlenbeck process (the car's servo jitter, raised) while the recorded steering, the
              label, is the driver's own clean command.
              Folder: ``data/`` (a recorded session). Result: frames, laps, lap times, infractions.
`clean`       the paper's cleaning: every frame captured in the `erase_before_s` before a wall hit (Donkey's
              default 5 s) and in the `hold_s` after it (the car held at the wall and put back) is erased.
              Folder: ``erased.npy`` (one bool per frame). Result: frames, erased, kept.
`train`       one model (`trainer.runs.train_run`) on collected-and-cleaned data. Folder: ``model/``, a model
              artifact (card.json, model.onnx, weights.pt). Result: the card's metrics and model id.
`drive`       one on-policy run (`RunSpec` without its model id; dep ``model``). Folder: ``sessions/<run>``
              when `keep_session`. Result: the `RunResult`.
`search`      the fastest-safe-lap search (`SearchSpec` without its model id; dep ``model``). Result: the
              `SearchResult`; the steps' sessions are deleted unless `keep_sessions`.
`tune_throttle`  the constant throttle at which the simulator's expert, steering at constant throttle, laps in
              `lap_time_s` (the paper tuned its constant throttle to each speed's lap time): a secant search
              on log lap time. Result: the throttle, the lap time it gave, every try.

`open_data(deps, prefix)` opens a step's collected sessions with their erase masks applied, as the trainer's
`RecordSet`s, from the dependency folders (never from paths stored in files).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

STEP_VERSION = "1"
SESSION = "data"  # the collected session's folder (its session id) inside a collect step's folder
HZ = 20.0


# ---- collect and clean -------------------------------------------------------------------------------------


def _sim_config(params: dict[str, Any]) -> Any:
    """The world of a collect step; `noise` {sd_deg, tau_s} injects steering noise at the servo."""
    from drivelab.sim.config import SimConfig
    from drivelab.sim.physics import CarParams
    from drivelab.sim.variance import parse_variance

    noise = params.get("noise")
    car = CarParams()
    if noise:
        car = dataclasses.replace(
            car, servo_jitter=math.radians(float(noise["sd_deg"])), servo_jitter_tau=float(noise["tau_s"])
        )
    return SimConfig(
        track=params["track"], seed=int(params["seed"]), variance=parse_variance(params["variance"]), car=car
    )


def _lap_stats(lap_times: list[float]) -> dict[str, Any]:
    flying = lap_times[1:]  # lap 1 is a standing start
    return {
        "lap_times_s": [round(t, 4) for t in lap_times],
        "lap_time_mean_s": float(np.mean(flying)) if flying else None,
        "lap_time_sd_s": float(np.std(flying, ddof=1)) if len(flying) > 1 else None,
    }


def collect(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Record `frames` frames of driving data (module docstring)."""
    from car_agent.drive import DelayConfig
    from drivelab.core.recording import SessionLabels
    from drivelab.sim.record import RecordPlan, record_session
    from drivelab.sim.teacher import SpeedPlan, parse_speed

    frames = int(params["frames"])
    driver = params["driver"]
    label = params.get("speed_label")
    if driver == "expert":
        speed = params["speed"]
        plan_speed = parse_speed(speed) if isinstance(speed, str) else SpeedPlan(float(speed))
        rec = record_session(
            out,
            RecordPlan(seconds=frames / HZ, car_id="study"),
            config=_sim_config(params),
            speed=plan_speed,
            delay=DelayConfig(compute="nominal", nominal_compute_s=float(params["compute_ms"]) / 1000.0),
            session_id=SESSION,
            labels=SessionLabels(name=params.get("name"), speed_label=label),
            settings={"study_step": "collect", **params},
            recorded_by="drivelab study",
        )
        return {
            "driver": driver,
            "frames": rec.frames,
            "sim_time_s": rec.sim_time_s,
            "wall_s_recording": rec.wall_time_s,
            "laps": len(rec.lap_times_s),
            "infractions": rec.infractions,
            **_lap_stats(rec.lap_times_s),
        }
    if driver != "model":
        raise ValueError(f"driver must be expert or model, got {driver!r}")
    from drivelab.core.runs import LapTimeSpeed, ModelPilot, RunSpec
    from drivelab.sim.record import load_model
    from drivelab.sim.run import run_headless

    model_dir = deps["model"].path / "model"
    pilot = load_model(model_dir)
    lap_time = float(params["lap_time_s"])
    laps = max(1, math.ceil(frames / (lap_time * HZ)))
    spec = RunSpec(
        pilot=ModelPilot(model_id=pilot.model_id),
        speed=LapTimeSpeed(target_s=lap_time),
        laps=laps,
        compute_ms=float(params["compute_ms"]),
        track=params["track"],
        seed=int(params["seed"]),
        variance=params["variance"],
        name=params.get("name"),
    )
    car = _sim_config(params).car
    result = run_headless(spec, out, model=pilot, session_id=SESSION, car_id="study", car=car)
    lap_times = ([result.out_lap.lap_time_s] if result.out_lap is not None else []) + [
        lap.lap_time_s for lap in result.laps
    ]
    return {
        "driver": driver,
        "frames": result.frames,
        "sim_time_s": result.sim_time_s,
        "laps": len(result.laps),
        "infractions": result.infractions + result.uncounted_infractions,
        "throttle_per_lap": result.throttle_per_lap,
        "turns": [t.model_dump(mode="json") for t in result.turns],
        **_lap_stats(lap_times),
    }


def clean(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Erase the frames before (and during the hold after) each wall hit (module docstring)."""
    from drivelab.core.events import EventKind
    from drivelab.core.recording import SessionReader

    reader = SessionReader(deps["data"].path / SESSION)
    try:
        cols = reader.telemetry()
        events = reader.events()
    finally:
        reader.close()
    t = cols["capture_time"]
    erased = np.zeros(len(t), dtype=bool)
    before, hold = float(params["erase_before_s"]), float(params.get("hold_s", 1.0))
    hits = [e for e in events if e.kind == EventKind.INFRACTION and e.time is not None]
    for e in hits:
        assert e.time is not None
        erased |= (t >= e.time - before) & (t <= e.time + hold)
    np.save(out / "erased.npy", erased)
    return {
        "frames": len(t),
        "erased": int(erased.sum()),
        "kept": int((~erased).sum()),
        "infractions": len(hits),
    }


def open_data(deps: dict[str, Any], names: list[tuple[str, str | None]]) -> list[Any]:
    """RecordSets of (collect dep, clean dep or None) pairs, with each clean step's erase mask applied."""
    from trainer.sources import open_session

    out = []
    for data, cleaned in names:
        rs = open_session(deps[data].path / SESSION, "steering")
        if cleaned is not None:
            erased = np.load(deps[cleaned].path / "erased.npy")
            if len(erased) != len(rs):
                rs.close()
                raise ValueError(f"{cleaned}: {len(erased)} erase flags for {len(rs)} frames")
            rs = dataclasses.replace(rs, deleted=rs.deleted | erased)
        out.append(rs)
    return out


def data_pairs(deps: dict[str, Any]) -> list[tuple[str, str | None]]:
    """The (collect, clean) dependency names of a step that lists them as data0/clean0, data1/clean1, ..."""
    pairs = []
    i = 0
    while f"data{i}" in deps:
        pairs.append((f"data{i}", f"clean{i}" if f"clean{i}" in deps else None))
        i += 1
    return pairs


# ---- train -------------------------------------------------------------------------------------------------


def train_spec(params: dict[str, Any], sources: list[Any]) -> Any:
    """The trainer's RunSpec of a train step's params, over `sources` (their folders, for the card)."""
    from trainer.datasets import DatasetConfig
    from trainer.runs import RunSpec
    from trainer.splits import SplitConfig
    from trainer.training import TrainConfig

    t = params["train"]
    return RunSpec(
        data=tuple(s.path for s in sources),
        architecture=params["architecture"],
        dataset=DatasetConfig(**params["dataset"]),
        split=SplitConfig(**params["split"]),
        train=TrainConfig(
            batch_size=int(t["batch_size"]),
            max_epochs=int(t["max_epochs"]),
            patience=int(t["patience"]),
            learning_rate=float(t["learning_rate"]),
            seed=int(t.get("seed", 0)),
            device=str(t.get("device", "auto")),
            threads=int(t.get("threads", 1)),
        ),
        speed=params.get("speed_label"),
        name=params.get("name"),
    )


def train(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Train one model on the data0/clean0, ... dependencies (module docstring)."""
    from trainer.runs import train_run

    sources = open_data(deps, data_pairs(deps))
    try:
        card = train_run(train_spec(params, sources), out / "model", sources=sources, progress=False)
    finally:
        for s in sources:
            s.close()
    return {"model_id": card["model_id"], "metrics": card["metrics"], "architecture": params["architecture"]}


# ---- drive -------------------------------------------------------------------------------------------------


def _model_spec(cls: Any, params: dict[str, Any], deps: dict[str, Any]) -> tuple[Any, Path | None]:
    spec = dict(params["spec"])
    model_dir = deps["model"].path / "model" if "model" in deps else None
    if model_dir is not None:
        from drivelab.sim.record import load_model

        spec["pilot"] = {"kind": "model", "model_id": load_model(model_dir).model_id}
    return cls.model_validate(spec), model_dir


def drive(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """One on-policy run of the model dependency (or the teacher when there is none)."""
    from drivelab.core.runs import RunSpec
    from drivelab.sim.record import load_model
    from drivelab.sim.run import run_headless

    spec, model_dir = _model_spec(RunSpec, params, deps)
    model = load_model(model_dir) if model_dir is not None else None
    result = run_headless(spec, out / "sessions", model=model, session_id="run", car_id="study")
    if not params.get("keep_session", False):
        shutil.rmtree(out / "sessions", ignore_errors=True)
    return {"run": result.model_dump(mode="json")}


def search(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """The fastest-safe-lap search of the model dependency (module docstring)."""
    from drivelab.core.runs import SearchSpec, fastest_safe_lap
    from drivelab.sim.record import load_model
    from drivelab.sim.run import run_headless

    spec, model_dir = _model_spec(SearchSpec, params, deps)
    sessions = out / "sessions"
    count = 0

    def execute(run_spec: Any) -> Any:
        nonlocal count
        count += 1
        model = load_model(model_dir) if model_dir is not None else None  # a fresh pilot: no frame history
        return run_headless(run_spec, sessions, model=model, session_id=f"run-{count:03d}", car_id="study")

    result = fastest_safe_lap(spec, execute)
    if not params.get("keep_sessions", False):
        shutil.rmtree(sessions, ignore_errors=True)
    return {"search": result.model_dump(mode="json")}


def tune_throttle(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """The constant throttle giving `lap_time_s` with the expert steering (module docstring)."""
    from drivelab.core.runs import RunSpec, TeacherPilot, ThrottleSpeed
    from drivelab.sim.run import initial_throttle, run_headless
    from drivelab.sim.tracks import get_track

    target = float(params["lap_time_s"])
    laps = int(params.get("laps", 2))
    tries: list[dict[str, Any]] = []

    def lap_time(throttle: float) -> float:
        spec = RunSpec(
            pilot=TeacherPilot(),
            speed=ThrottleSpeed(throttle=throttle),
            laps=laps,
            compute_ms=float(params["compute_ms"]),
            track=params["track"],
            seed=int(params["seed"]),
            variance=params["variance"],
        )
        r = run_headless(spec, out / "sessions", session_id=f"try-{len(tries):02d}", car_id="study")
        times = [lap.lap_time_s for lap in r.laps]
        t = float(np.mean(times)) if times else math.inf
        tries.append({"throttle": round(throttle, 4), "lap_time_s": t, "infractions": r.infractions})
        return t

    x0 = min(0.95, max(0.06, initial_throttle(target, get_track(params["track"]).length)))
    y0 = lap_time(x0)
    x1 = min(0.95, max(0.06, x0 * (1.05 if y0 > target else 0.95)))
    y1 = lap_time(x1)
    for _ in range(int(params.get("max_tries", 8)) - 2):
        if abs(y1 - target) <= float(params.get("tolerance_s", 0.1)) or not math.isfinite(y1):
            break
        # secant on log lap time against log throttle (lap time ~ throttle^-k)
        if math.isfinite(y0) and y0 != y1 and x0 != x1:
            k = (math.log(y1) - math.log(y0)) / (math.log(x1) - math.log(x0))
            x2 = (
                x1 * math.exp((math.log(target) - math.log(y1)) / k)
                if k < 0
                else x1 * (1.05 if y1 > target else 0.95)
            )
        else:
            x2 = x1 * (1.05 if y1 > target else 0.95)
        x0, y0, x1 = x1, y1, min(0.95, max(0.06, x2))
        y1 = lap_time(x1)
    best = min(tries, key=lambda t: abs(t["lap_time_s"] - target))
    with contextlib.suppress(OSError):
        shutil.rmtree(out / "sessions")
    return {
        "throttle": best["throttle"],
        "lap_time_s": best["lap_time_s"],
        "target_s": target,
        "tries": tries,
    }
