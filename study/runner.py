"""Run a study's steps: skip what the cache has, submit what is ready, commit what finishes.

`run_steps(steps, cache, executor)` hashes every step, loads the finished ones from the cache, and keeps the
executor's workers busy with steps whose dependencies are done, in the order given (the study lists its
slow stages first where that shortens the whole run). A finished step is committed to the cache at once,
so a crash or Ctrl-C loses only the steps running at that moment; a restart recomputes nothing already
committed. A failed step is reported (`StepFailed` with the worker's traceback in its ``log.txt``) and the
steps below it are not run; the others go on, and `run_steps` raises `StudyIncomplete` at the end.

Progress: one tqdm bar per stage (steps done of the stage's total, cached steps counted at the start, an
ETA from the stage's rate), and optionally JSON lines (`ProgressLog`): ``start`` (stages and totals),
``step`` (key, stage, status ``cached`` | ``done`` | ``failed``, wall_s), ``done`` / ``error``.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from study.errors import StepFailed, StudyError
from study.executors import LOG_FILE, Executor, StepCall, StepError
from study.graph import Cache, Step, StepOutput, hashes, order


class StudyIncomplete(StudyError):
    """Some steps failed (or the run was stopped); `outputs` holds every step that did finish."""

    def __init__(self, message: str, outputs: dict[str, StepOutput], failed: list[StepFailed]) -> None:
        super().__init__(message)
        self.outputs = outputs
        self.failed = failed


class ProgressLog:
    """Appends one JSON object per line and flushes it, so another process (the server's job) can tail it."""

    def __init__(self, path: str | Path | None) -> None:
        self._f: IO[str] | None = open(path, "a", encoding="utf-8") if path else None  # noqa: SIM115
        self._lock = threading.Lock()

    def write(self, event: str, **fields: Any) -> None:
        if self._f is not None:
            with self._lock:
                self._f.write(json.dumps({"event": event, "time": time.time(), **fields}) + "\n")
                self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


@dataclass
class _Stage:
    total: int
    done: int = 0
    bar: Any = None


@dataclass
class RunStats:
    """What one `run_steps` call did."""

    cached: int = 0
    computed: int = 0
    failed: int = 0
    wall_s: float = 0.0
    per_stage_s: dict[str, float] = field(default_factory=dict)  # compute seconds summed over its steps


def run_steps(
    steps: Sequence[Step],
    cache: Cache,
    executor: Executor,
    *,
    log: ProgressLog | None = None,
    bars: bool = True,
    stop: threading.Event | None = None,
    on_step: Callable[[StepOutput], None] | None = None,
    threads: int = 1,
) -> tuple[dict[str, StepOutput], RunStats]:
    """Every step's output, by key (module docstring). Raises StudyIncomplete when a step failed or `stop`
    was set; StudyError on a bad graph."""
    ordered = order(steps)
    digests = hashes(ordered)
    cache.clear_partial()
    log = log or ProgressLog(None)
    stats = RunStats()
    started = time.perf_counter()
    stages: dict[str, _Stage] = {}
    for s in ordered:
        stages.setdefault(s.stage, _Stage(0)).total += 1
    outputs: dict[str, StepOutput] = {}
    for s in ordered:
        out = cache.load(s, digests[s.key])
        if out is not None:
            outputs[s.key] = out
            stages[s.stage].done += 1
            stats.cached += 1
    log.write(
        "start",
        stages={k: {"total": v.total, "cached": v.done} for k, v in stages.items()},
        executor=executor.describe(),
    )
    if bars:
        from tqdm import tqdm

        for i, (name, st) in enumerate(stages.items()):
            st.bar = tqdm(
                total=st.total,
                initial=st.done,
                desc=f"{name:<10}",
                position=i,
                unit="step",
                file=sys.stderr,
                dynamic_ncols=True,
                leave=True,
            )
    for s in ordered:
        if s.key in outputs:
            log.write("step", key=s.key, stage=s.stage, status="cached")
    failed: list[StepFailed] = []
    blocked: set[str] = set()
    running: dict[Future[dict[str, Any]], tuple[Step, Path, float]] = {}
    pending = [s for s in ordered if s.key not in outputs]
    stop = stop or threading.Event()
    try:
        while pending or running:
            if stop.is_set():
                raise KeyboardInterrupt
            # Submit every ready step while workers are free (and keep one queued per worker, so no worker
            # waits for the scheduler between steps).
            for s in list(pending):
                if len(running) >= 2 * executor.workers:
                    break
                if any(d in blocked for d in s.deps.values()):
                    pending.remove(s)
                    blocked.add(s.key)
                    log.write("step", key=s.key, stage=s.stage, status="skipped")
                    continue
                if not all(d in outputs for d in s.deps.values()):
                    continue
                pending.remove(s)
                partial = cache.partial(s, digests[s.key])
                call = StepCall(
                    key=s.key,
                    fn=s.fn,
                    params=dict(s.params),
                    deps={n: (str(outputs[d].path), outputs[d].result) for n, d in s.deps.items()},
                    out=str(partial),
                    threads=threads,
                )
                running[executor.submit(call)] = (s, partial, time.perf_counter())
            if not running:
                if pending:  # everything left waits on a failed step
                    for s in pending:
                        blocked.add(s.key)
                        log.write("step", key=s.key, stage=s.stage, status="skipped")
                    pending = []
                break
            finished, _ = wait(list(running), timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in finished:
                s, partial, t0 = running.pop(fut)
                try:
                    result = fut.result()
                except StepError as exc:
                    err = StepFailed(s.key, f"{exc.message} (log: {partial / LOG_FILE})")
                    failed.append(err)
                    blocked.add(s.key)
                    stats.failed += 1
                    log.write("step", key=s.key, stage=s.stage, status="failed", error=exc.message)
                    continue
                except Exception as exc:
                    err = StepFailed(s.key, f"the worker died: {type(exc).__name__}: {exc}")
                    failed.append(err)
                    blocked.add(s.key)
                    stats.failed += 1
                    log.write("step", key=s.key, stage=s.stage, status="failed", error=str(err))
                    continue
                deps = {n: digests[d] for n, d in s.deps.items()}
                try:
                    out = cache.commit(s, digests[s.key], partial, result, deps)
                except (TypeError, ValueError) as exc:  # a result that is not JSON: this step failed
                    err = StepFailed(s.key, f"its result is not JSON: {exc} (log: {partial / LOG_FILE})")
                    failed.append(err)
                    blocked.add(s.key)
                    stats.failed += 1
                    log.write("step", key=s.key, stage=s.stage, status="failed", error=str(err))
                    continue
                outputs[s.key] = out
                stats.computed += 1
                wall = float(result.get("wall_s", time.perf_counter() - t0))
                stats.per_stage_s[s.stage] = stats.per_stage_s.get(s.stage, 0.0) + wall
                st = stages[s.stage]
                st.done += 1
                if st.bar is not None:
                    st.bar.update(1)
                log.write("step", key=s.key, stage=s.stage, status="done", wall_s=wall)
                if on_step is not None:
                    on_step(out)
    except KeyboardInterrupt:
        executor.close(cancel=True)
        stats.wall_s = time.perf_counter() - started
        _close_bars(stages)
        log.write("stopped", done=len(outputs), total=len(ordered))
        raise StudyIncomplete(
            f"stopped: {len(outputs)} of {len(ordered)} steps are done and cached; run the same command "
            "again to go on",
            outputs,
            failed,
        ) from None
    finally:
        _close_bars(stages)
    stats.wall_s = time.perf_counter() - started
    if failed:
        lines = "\n  ".join(str(f) for f in failed)
        skipped = len(blocked) - len(failed)
        raise StudyIncomplete(
            f"{len(failed)} step(s) failed and {skipped} step(s) below them were not run:\n  {lines}",
            outputs,
            failed,
        )
    return outputs, stats


def _close_bars(stages: dict[str, _Stage]) -> None:
    for st in stages.values():
        if st.bar is not None:
            st.bar.close()
            st.bar = None
