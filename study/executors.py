"""Where steps run: local worker processes (the default), or Ray tasks (`study.ray_executor`).

An executor takes a `StepCall` (the function's name, its parameters, its dependencies' folders and results,
the empty folder to write into) and returns a `concurrent.futures.Future` of the step's result dict. The
runner (`study.runner`) owns the cache and the order; an executor only runs what it is given.

`LocalExecutor` is a process pool of `workers` spawned processes (spawn, not fork: torch and OpenCV
threads do not survive a fork). Each worker limits torch, OpenCV and the BLAS/OpenMP pools to
`threads` threads, so `workers × threads` is what the study asks of the machine, and so a step's numbers
do not depend on how many cores the machine has.

Inside a worker, `execute` runs the step with its stdout and stderr going to ``log.txt`` in the step's
folder, and turns an exception into `StepError` carrying the traceback text, so one failed step is
reported and logged without taking the pool down.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import time
import traceback
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

LOG_FILE = "log.txt"


class StepError(Exception):
    """A step raised in a worker: its message and its traceback (picklable: only strings)."""

    def __init__(self, message: str, trace: str) -> None:
        super().__init__(message)
        self.message = message
        self.trace = trace

    def __reduce__(self) -> tuple[Any, ...]:
        return (StepError, (self.message, self.trace))


@dataclass(frozen=True)
class StepCall:
    """What a worker needs to run one step; plain data, so it pickles and travels."""

    key: str
    fn: str
    params: dict[str, Any]
    deps: dict[str, tuple[str, dict[str, Any]]]  # name -> (folder, result)
    out: str  # the empty folder to write into
    threads: int = 1


class Executor(Protocol):
    """Runs steps somewhere; `describe()` is one line for the report."""

    workers: int

    def submit(self, call: StepCall) -> Future[dict[str, Any]]: ...

    def close(self, cancel: bool = False) -> None: ...

    def describe(self) -> str: ...


def limit_threads(threads: int) -> None:
    """Hold this process's numeric libraries to `threads` threads (called before any step runs)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    with contextlib.suppress(ImportError):
        import cv2

        cv2.setNumThreads(threads)
    with contextlib.suppress(ImportError):
        import torch

        torch.set_num_threads(threads)


def execute(call: StepCall) -> dict[str, Any]:
    """Run one step here (in a worker); its output goes to ``log.txt`` in its folder. Raises StepError."""
    from study.graph import StepOutput, resolve_fn

    limit_threads(call.threads)
    out = Path(call.out)
    deps = {name: StepOutput(name, Path(path), result) for name, (path, result) in call.deps.items()}
    started = time.perf_counter()
    with (
        open(out / LOG_FILE, "a", encoding="utf-8") as log,
        contextlib.redirect_stdout(log),
        contextlib.redirect_stderr(log),
    ):
        try:
            fn = resolve_fn(call.fn)
            result = fn(dict(call.params), deps, out)
        except Exception as exc:
            trace = traceback.format_exc()
            log.write(trace)
            raise StepError(f"{type(exc).__name__}: {exc}", trace) from None
    if not isinstance(result, dict):
        raise StepError(f"{call.fn} returned {type(result).__name__}, not a dict", "")
    return {**result, "wall_s": round(time.perf_counter() - started, 3)}


def _init_worker(threads: int) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the run and terminates the workers, so a
    # worker never dies half-way through writing by its own KeyboardInterrupt.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_threads(threads)


class LocalExecutor:
    """`workers` spawned processes on this machine (module docstring)."""

    def __init__(self, workers: int | None = None, threads: int = 1) -> None:
        self.workers = max(1, workers or os.cpu_count() or 1)
        self.threads = max(1, threads)
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.threads,),
        )

    def submit(self, call: StepCall) -> Future[dict[str, Any]]:
        return self._pool.submit(execute, call)

    def close(self, cancel: bool = False) -> None:
        if cancel:
            # Cancel what has not started, then stop the workers running a step now (Ctrl-C, a cancelled job):
            # their partial folders are cleared on the next start.
            procs = list(getattr(self._pool, "_processes", {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                with contextlib.suppress(Exception):
                    p.terminate()
            for p in procs:
                with contextlib.suppress(Exception):
                    p.join(timeout=5)
        else:
            self._pool.shutdown(wait=True)

    def describe(self) -> str:
        return f"local: {self.workers} worker process(es) × {self.threads} thread(s)"
