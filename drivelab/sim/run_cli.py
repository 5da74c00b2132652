"""`drivelab run` and `drivelab search`: evaluation runs and the fastest-safe-lap search, headless.

The server's run job runs these as subprocesses; keep this contract stable:

    drivelab run    --spec FILE.json | (--throttle T | --teacher-speed M | --lap-time S) [--start X]
                    [--model DIR] [--predictive] [--delay-ms MS] [--compute-ms MS|measured] [--pipelined]
                    [--laps N] [--track NAME] [--seed N] [--variance all|none|LIST] [--max-infractions N]
                    [--name TEXT] [--tag TAG ...]
                    [--sessions-dir DIR | --data-dir DIR] [--session-id ID] [--car-id ID]
                    [--progress FILE.jsonl] [--json] [--quiet]
    drivelab search --spec FILE.json | --variable throttle|teacher_speed|lap_time --start X --step D
                    [--limit X] [--max-steps N] [--laps-per-step N] [--regular-hits N] [--step-back N]
                    [--final-laps N] and the same pilot, delay, track, seed, variance, label, folder and
                    output flags

--spec holds a `drivelab.core.runs.RunSpec` (`SearchSpec` for search) as JSON, and then no spec flag may be
given; a model pilot's artifact is --model DIR (folder or .zip), loaded under the spec's model_id. Without
--spec the pilot is the model of --model, else the teacher, and a model pilot's model_id is its card's.
Sessions go into --sessions-dir, else <--data-dir>/sessions (default $DRIVELAB_DATA_DIR or .drivelab).

Output: --json prints the `RunResult` (`SearchResult`) JSON as the last stdout line; otherwise a table.
--progress appends JSON lines: {"event": "start", ...}, {"event": "progress", "laps", "laps_total",
"lap_times_s", "infractions", "frames", "sim_time_s", "wall_s", "fraction"} (search: plus "step" and
"value"), search only {"event": "step", "step": SearchStep}, then {"event": "done", "result": ...} or
{"event": "error", "message": ...}. A progress bar goes to stderr unless --quiet.
Exit codes: 0 done (run: all laps driven; search: finished), 1 not done (stopped by SIGINT/SIGTERM, the
sim-time limit, --max-infractions, or a failed write), 2 bad flags or spec.

Only the standard library is imported here; the simulator, pilots and OpenCV load when a command runs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

DEFAULT_DATA_DIR = ".drivelab"
_SPEED_FLAGS = ("throttle", "teacher_speed", "lap_time", "start")
_RUN_FLAGS = ("delay_ms", "compute_ms", "laps", "track", "seed", "max_infractions", "name")
_SEARCH_FLAGS = (
    "variable",
    "start",
    "step",
    "limit",
    "max_steps",
    "laps_per_step",
    "regular_hits",
    "step_back",
    "final_laps",
)


def add_commands(subparsers: Any) -> None:
    """`drivelab run` and `drivelab search`."""
    run = subparsers.add_parser(
        "run",
        help="an evaluation run on the simulated car, headless in virtual time",
        description="Drive a run spec (pilot, pace, delay, laps, track, seed) on the simulated car through "
        "the car's drive loop and ONNX pilot, record it as an ordinary session, and report its flying laps, "
        "infractions and mean clean-lap time (derived from the session's events; docs/evaluate.md).",
    )
    run.add_argument("--spec", help="a RunSpec JSON file (then no spec flags)")
    pace = run.add_mutually_exclusive_group()
    pace.add_argument("--throttle", type=float, help="constant throttle in (0, 1] (the paper's setup)")
    pace.add_argument("--teacher-speed", type=float, help="the teacher's speed plan, m/s (teacher only)")
    pace.add_argument("--lap-time", type=float, help="target lap time s, held lap by lap")
    run.add_argument("--start", type=float, help="--lap-time: the first throttle (model) or speed (teacher)")
    run.add_argument("--laps", type=int, help="flying laps to count (default 10; the out lap is extra)")
    run.add_argument("--max-infractions", type=int, help="stop once this many wall hits")
    _common(run)
    run.set_defaults(func=cmd_run)

    search = subparsers.add_parser(
        "search",
        help="the paper's fastest-safe-lap search, headless in virtual time",
        description="Raise the pace in steps of a few laps until wall hits are regular, step back, drive "
        "--final-laps laps there, and report their mean clean-lap time (docs/fastest-lap.md).",
    )
    search.add_argument("--spec", help="a SearchSpec JSON file (then no spec flags)")
    search.add_argument("--variable", choices=["throttle", "teacher_speed", "lap_time"], help="what to raise")
    search.add_argument("--start", type=float, help="the first (slowest) value")
    search.add_argument("--step", type=float, help="the step (lap_time: seconds taken off)")
    search.add_argument("--limit", type=float, help="the fastest value to try (default: 1, 6 m/s, 2 s)")
    search.add_argument("--max-steps", type=int, help="at most this many steps (default 30)")
    search.add_argument("--laps-per-step", type=int, help="flying laps per step (default 3)")
    search.add_argument("--regular-hits", type=int, help="wall hits in a step that are regular (default 2)")
    search.add_argument("--step-back", type=int, help="steps back from the failing one (default 1)")
    search.add_argument("--final-laps", type=int, help="laps at the chosen pace (default 25)")
    _common(search)
    search.set_defaults(func=cmd_search)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="model artifact folder or .zip: the pilot (default: the teacher)")
    p.add_argument("--predictive", action="store_true", default=None, help="teacher: predictive option")
    p.add_argument("--delay-ms", type=float, help="artificial delay, ms (default 0)")
    p.add_argument("--compute-ms", help="nominal compute time ms (default 24), or 'measured'")
    p.add_argument(
        "--pipelined", action="store_true", default=None, help="pipelined, not one frame at a time"
    )
    p.add_argument("--track", help="track name (default tartu17)")
    p.add_argument("--seed", type=int, help="simulator seed (default 0)")
    p.add_argument(
        "--variance",
        help="the simulator's lab variance, drawn from the seed: all (default), none, or a comma-separated "
        "list of compute, lighting, start_pose, friction, servo, battery, pace",
    )
    p.add_argument("--name", help="run name (one line)")
    p.add_argument("--tag", action="append", default=None, help="a tag (repeat for more)")
    p.add_argument("--sessions-dir", help="where the sessions go (default <data dir>/sessions)")
    p.add_argument(
        "--data-dir",
        default=os.environ.get("DRIVELAB_DATA_DIR", DEFAULT_DATA_DIR),
        help=f"the server's data folder (default $DRIVELAB_DATA_DIR or {DEFAULT_DATA_DIR})",
    )
    p.add_argument("--session-id", help="run: the session's id (default: a new one)")
    p.add_argument("--car-id", default="sim-run", help="car id stored with the session(s) (sim-run)")
    p.add_argument("--progress", help="append JSON-lines progress to this file")
    p.add_argument("--json", action="store_true", help="print the result JSON as the last stdout line")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


# ---- building the spec -------------------------------------------------------------------------------------


class _BadFlags(ValueError):
    pass


def _given(args: argparse.Namespace, names: tuple[str, ...]) -> list[str]:
    return [n for n in names if getattr(args, n, None) is not None]


def _settings(args: argparse.Namespace, model_id: str | None) -> dict[str, Any]:
    """The spec fields run and search share, from the flags (defaults left to the spec)."""
    out: dict[str, Any] = {
        "pilot": {"kind": "model", "model_id": model_id}
        if model_id is not None
        else {"kind": "teacher", "predictive": bool(args.predictive)}
    }
    if model_id is not None and args.predictive:
        raise _BadFlags("--predictive is the teacher's option; a model pilot has none")
    if args.delay_ms is not None:
        out["delay_ms"] = args.delay_ms
    if args.compute_ms is not None:
        if args.compute_ms == "measured":
            out["compute_ms"] = None
        else:
            try:
                out["compute_ms"] = float(args.compute_ms)
            except ValueError:
                raise _BadFlags(
                    f"--compute-ms: a number of ms or 'measured', got {args.compute_ms!r}"
                ) from None
    for flag in ("pipelined", "track", "seed", "variance", "name"):
        if getattr(args, flag) is not None:
            out[flag] = getattr(args, flag)
    if args.tag is not None:
        out["tags"] = args.tag
    return out


def _read_spec(path: str) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise _BadFlags(f"--spec {path}: {exc}") from None


def _load(args: argparse.Namespace, model_id: str | None) -> Any:
    """The OnnxPilot of --model (under `model_id` when the spec names one), or None."""
    if not args.model:
        return None
    from drivelab.sim.errors import RecordError
    from drivelab.sim.record import load_model

    try:
        model = load_model(args.model) if model_id is None else _load_as(args.model, model_id)
    except RecordError as exc:
        raise _BadFlags(str(exc)) from None
    return model


def _load_as(path: str, model_id: str) -> Any:
    from car_agent.pilots.onnx import ModelLoadError, load_model_dir
    from drivelab.sim.errors import RecordError

    try:
        return load_model_dir(path, model_id=model_id)
    except ModelLoadError as exc:
        raise RecordError(str(exc)) from None


def _spec_from_file(args: argparse.Namespace, cls: Any, flags: tuple[str, ...]) -> tuple[Any, Any]:
    given = _given(
        args,
        (*flags, "predictive", "pipelined", "tag", "compute_ms", "delay_ms", "track", "seed", "variance"),
    )
    if given:
        raise _BadFlags(
            f"--spec is the whole spec: drop {', '.join('--' + g.replace('_', '-') for g in given)}"
        )
    spec = cls.model_validate(_read_spec(args.spec))
    model_id = getattr(spec.pilot, "model_id", None)
    if model_id is not None and not args.model:
        raise _BadFlags(f"the spec's pilot is model {model_id!r}: give its artifact with --model DIR")
    return spec, _load(args, model_id)


def build_run_spec(args: argparse.Namespace) -> tuple[Any, Any]:
    """(RunSpec, OnnxPilot | None) from the flags or --spec; _BadFlags or pydantic's ValidationError."""
    from drivelab.core.runs import RunSpec

    if args.spec:
        return _spec_from_file(args, RunSpec, _SPEED_FLAGS + _RUN_FLAGS)
    model = _load(args, None)
    fields = _settings(args, model.model_id if model is not None else None)
    if args.throttle is not None:
        fields["speed"] = {"kind": "throttle", "throttle": args.throttle}
    elif args.teacher_speed is not None:
        fields["speed"] = {"kind": "teacher_speed", "m_s": args.teacher_speed}
    elif args.lap_time is not None:
        fields["speed"] = {"kind": "lap_time", "target_s": args.lap_time, "start": args.start}
    else:
        raise _BadFlags("give the pace: --throttle T, --teacher-speed M or --lap-time S (or --spec FILE)")
    if args.start is not None and args.lap_time is None:
        raise _BadFlags("--start is the first pace of a --lap-time run")
    fields["laps"] = args.laps if args.laps is not None else 10
    if args.max_infractions is not None:
        fields["max_infractions"] = args.max_infractions
    return RunSpec.model_validate(fields), model


def build_search_spec(args: argparse.Namespace) -> tuple[Any, Any]:
    """(SearchSpec, OnnxPilot | None) from the flags or --spec."""
    from drivelab.core.runs import SearchSpec

    if args.spec:
        return _spec_from_file(args, SearchSpec, (*_SEARCH_FLAGS, "name"))
    model = _load(args, None)
    fields = _settings(args, model.model_id if model is not None else None)
    missing = [f"--{n}" for n in ("variable", "start", "step") if getattr(args, n) is None]
    if missing:
        raise _BadFlags(f"give {', '.join(missing)} (or --spec FILE)")
    for name in _SEARCH_FLAGS:
        if getattr(args, name) is not None:
            fields[name] = getattr(args, name)
    return SearchSpec.model_validate(fields), model


# ---- output ------------------------------------------------------------------------------------------------


class _Out:
    """Progress: JSON lines to --progress, a bar to stderr (a line per lap, at most one a second else)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.quiet = args.quiet
        self.file: IO[str] | None = None
        if args.progress:
            try:
                self.file = open(args.progress, "a", buffering=1, encoding="utf-8")  # noqa: SIM115
            except OSError as exc:
                raise _BadFlags(f"--progress {args.progress}: {exc}") from None
        self._shown = (0.0, -1)

    def emit(self, event: dict[str, Any]) -> None:
        if self.file is not None:
            self.file.write(json.dumps(event) + "\n")

    def progress(self, p: dict[str, Any], prefix: str = "") -> None:
        self.emit({"event": "progress", **p})
        now = time.monotonic()
        if self.quiet or (p["laps"] == self._shown[1] and now - self._shown[0] < 1.0):
            return
        self._shown = (now, p["laps"])
        filled = round(20 * p["fraction"])
        print(
            f"{prefix}[{'#' * filled}{'.' * (20 - filled)}] {p['laps']}/{p['laps_total']} laps, "
            f"{p['infractions']} wall hits, {p['sim_time_s']:.0f} s sim in {p['wall_s']:.1f} s",
            file=sys.stderr,
        )

    def fail(self, exc: BaseException, code: int) -> int:
        self.emit({"event": "error", "message": str(exc)})
        print(f"error: {exc}", file=sys.stderr)
        return code

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


@contextmanager
def _signals(stop: threading.Event) -> Iterator[None]:
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _sessions_dir(args: argparse.Namespace) -> Path:
    return Path(args.sessions_dir) if args.sessions_dir else Path(args.data_dir) / "sessions"


def _inf(x: float | None, fmt: str = "{:.3f}") -> str:
    return "inf" if x is None else fmt.format(x)


def run_table(result: Any) -> str:
    """A RunResult as a readable table."""
    lines = [f"{'lap':>4} {'time s':>8} {'hits':>5} {'clean':>6}"]
    for lap in result.laps:
        lines.append(
            f"{lap.lap:>4} {lap.lap_time_s:>8.3f} {lap.infractions:>5} {'yes' if lap.clean else 'no':>6}"
        )
    per10 = "-" if result.infractions_per_10_laps is None else f"{result.infractions_per_10_laps:.1f}"
    mean = "none (no clean lap)" if result.mean_clean_lap_s is None else f"{result.mean_clean_lap_s:.3f} s"
    rtf = result.realtime_factor or 0.0
    lines += [
        f"session {result.session_id}: {len(result.laps)}/{result.spec.laps} laps, {result.clean_laps} "
        f"clean, {result.infractions} infractions ({per10} per 10 laps), mean clean lap {mean}",
        f"{result.drive_time_s:.1f} s sim in {result.wall_s:.2f} s wall ({rtf:.0f}x real time)",
    ]
    if result.detail:
        lines.append(f"not completed: {result.detail}")
    return "\n".join(lines)


def step_line(step: Any) -> str:
    times = " ".join(f"{t:.2f}" for t in step.lap_times_s) or "-"
    hits = step.infractions + step.uncounted_infractions
    mean = _inf(step.mean_clean_lap_s)
    return f"{step.index:>4} {step.value:>8.4g} {step.verdict:>8} {hits:>5}  {mean:>14}  [{times}]"


def search_table(result: Any) -> str:
    lines = [f"{'step':>4} {'value':>8} {'verdict':>8} {'hits':>5}  mean clean lap  [lap times s]"]
    lines += [step_line(s) for s in result.steps]
    lines.append(result.stop_reason)
    if result.final is not None:
        lines.append(f"final run at {result.chosen_value:g} ({result.spec.final_laps} laps):")
        lines.append(run_table(result.final))
    lines.append(f"fastest safe lap: {_inf(result.fastest_safe_lap_s)} s")
    return "\n".join(lines)


# ---- the commands ------------------------------------------------------------------------------------------


def _prepare(args: argparse.Namespace, build: Callable[[argparse.Namespace], tuple[Any, Any]]) -> Any:
    from pydantic import ValidationError

    try:
        return build(args)
    except ValidationError as exc:
        raise _BadFlags(f"invalid spec: {exc}") from None


def _with_out(args: argparse.Namespace, body: Callable[[argparse.Namespace, _Out], int]) -> int:
    """body(args, out) with the command's outputs open (exit 2 when they cannot be opened), then closed."""
    try:
        out = _Out(args)
    except _BadFlags as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        return body(args, out)
    finally:
        out.close()


def _done(args: argparse.Namespace, out: _Out, result: Any, table: str) -> None:
    """The `done` event, the result's table on stdout, and (with --json) its JSON line after it."""
    data = result.model_dump(mode="json")
    out.emit({"event": "done", "result": data})
    print(table)
    if args.json:
        print(json.dumps(data))


def cmd_run(args: argparse.Namespace) -> int:
    """`drivelab run`: drive one spec; exit 0 when all its laps were driven."""
    return _with_out(args, _run)


def _run(args: argparse.Namespace, out: _Out) -> int:
    try:
        spec, model = _prepare(args, build_run_spec)
    except _BadFlags as exc:
        return out.fail(exc, 2)
    from drivelab.core.errors import DrivelabError
    from drivelab.core.runs import RunSpecError
    from drivelab.sim.run import run_headless

    stop = threading.Event()
    out.emit({"event": "start", "spec": spec.model_dump(mode="json")})
    try:
        with _signals(stop):
            result = run_headless(
                spec,
                _sessions_dir(args),
                model,
                stop,
                lambda p: out.progress(p.to_dict()),
                session_id=args.session_id,
                car_id=args.car_id,
            )
    except RunSpecError as exc:
        return out.fail(exc, 2)
    except (DrivelabError, OSError) as exc:
        return out.fail(exc, 1)
    _done(args, out, result, run_table(result))
    return 0 if result.completed else 1


def cmd_search(args: argparse.Namespace) -> int:
    """`drivelab search`: the fastest-safe-lap search; exit 0 when it finished."""
    return _with_out(args, _search)


def _search(args: argparse.Namespace, out: _Out) -> int:
    try:
        spec, model = _prepare(args, build_search_spec)
        if args.session_id:
            raise _BadFlags("--session-id names one session; a search records one per step")
    except _BadFlags as exc:
        return out.fail(exc, 2)
    from drivelab.core.errors import DrivelabError
    from drivelab.core.runs import RunSpec, RunSpecError, SearchStep, fastest_safe_lap
    from drivelab.sim.run import run_headless

    stop = threading.Event()
    where = {"step": 0, "value": spec.start}

    class _Stopped(Exception):
        pass

    def execute(run_spec: RunSpec) -> Any:
        if stop.is_set():
            raise _Stopped
        value = run_spec.speed.model_dump()
        where["value"] = next(v for k, v in value.items() if k in ("throttle", "m_s", "target_s"))
        result = run_headless(
            run_spec,
            _sessions_dir(args),
            model,
            stop,
            lambda p: out.progress({**p.to_dict(), **where}, prefix=f"step {where['step']} "),
            car_id=args.car_id,
        )
        if stop.is_set():
            raise _Stopped
        return result

    def on_step(step: SearchStep) -> None:
        out.emit({"event": "step", "step": step.model_dump(mode="json")})
        where["step"] = step.index + 1
        if not args.quiet:
            print(step_line(step), file=sys.stderr)

    out.emit({"event": "start", "spec": spec.model_dump(mode="json")})
    try:
        with _signals(stop):
            result = fastest_safe_lap(spec, execute, on_step)
    except _Stopped:
        return out.fail(RuntimeError("stopped by a signal before the search finished"), 1)
    except RunSpecError as exc:
        return out.fail(exc, 2)
    except (DrivelabError, OSError) as exc:
        return out.fail(exc, 1)
    _done(args, out, result, search_table(result))
    return 0
