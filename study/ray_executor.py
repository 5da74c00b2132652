"""Steps as Ray tasks: `drivelab study ... --ray ADDRESS`, on a local Ray instance or on a cluster.

`RayExecutor` is an `Executor` (`study.executors`) that runs each `StepCall` as one Ray task. Nothing but
Ray's object store moves the files, so the machines need no shared filesystem:

- each dependency folder (a finished step in the study's cache, on the driver) is packed into one
  uncompressed tar and put into the object store once; every task that needs that folder gets the same
  object (the folder is immutable once committed, so the object is cached by its path);
- the task unpacks its dependencies into a temporary folder on its worker, runs `study.executors.execute`
  on a `StepCall` whose paths point there (the step's output in ``log.txt`` as on the local executor), packs
  its output folder and returns those bytes with the result (or with the error and its traceback);
- the driver unpacks the bytes into the step's folder of ``.partial/`` and resolves the Future, and the
  runner commits the step as it does for local workers.

A step is a pure function of its parameters and its dependencies' files (seeded, `threads` threads), and
the task runs the same code on the same bytes, so a seed gives the same results as on the local executor.

Addresses: ``"local"`` starts a Ray instance on this machine for this run (``num_cpus = workers ×
threads``) and stops it on `close`; ``"auto"`` joins a running cluster (``RAY_ADDRESS``, or a head started on
this machine by ``ray start --head``); ``"ray://host:port"`` connects through Ray Client, ``"host:port"`` to
a cluster's GCS directly (from one of its nodes). Where this process has already called ``ray.init`` that
connection is used as it is (and left open on `close`).

Each task asks for ``num_cpus = threads`` and, when the step's parameters ask for ``device: cuda``, for one
GPU. Every worker must be able to import this project (``drivelab`` installed on every node, or a
``runtime_env`` with a ``working_dir``); on a local instance the workers are this machine's processes and
share this interpreter and its path. Ray is an optional extra: ``pip install 'drivelab[cluster]'``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import socket
import tarfile
import tempfile
import threading
import traceback
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from study.errors import StudyError
from study.executors import StepCall, StepError, execute

INSTALL_HINT = "pip install 'drivelab[cluster]'"
CONNECT_TIMEOUT_S = 5.0  # for the address to answer at all
MAX_RETRIES = 1  # a task whose worker process died (killed, out of memory) is run once more
WAIT_ERRORS = 5  # consecutive failed ray.wait calls (a second apart) before the pending steps are lost


class RayWorkerLost(Exception):
    """A Ray task ended without a result of its step: its worker died or the cluster lost it."""


def pack(folder: str | os.PathLike[str]) -> bytes:
    """A folder as an uncompressed tar (its contents at the top level)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for entry in sorted(Path(folder).iterdir()):
            tar.add(entry, arcname=entry.name)
    return buf.getvalue()


def unpack(data: bytes, folder: str | os.PathLike[str]) -> None:
    """Unpack what `pack` made into `folder` (created if missing); refuses paths that leave it."""
    dest = Path(folder)
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        if hasattr(tarfile, "data_filter"):
            tar.extractall(dest, filter="data")
        else:  # Python < 3.11.4: check the names by hand
            root = dest.resolve()
            for m in tar.getmembers():
                if not (root / m.name).resolve().is_relative_to(root) or m.issym() or m.islnk():
                    raise ValueError(f"refusing to unpack {m.name!r}")
            tar.extractall(dest)


def wants_cuda(params: dict[str, Any]) -> bool:
    """Whether a step's parameters ask for CUDA: ``device`` at the top or in ``train`` starts with cuda."""
    devices = [params.get("device")]
    if isinstance(params.get("train"), dict):
        devices.append(params["train"].get("device"))
    return any(isinstance(d, str) and d.startswith("cuda") for d in devices)


def run_packed(call: StepCall, names: list[str], *blobs: bytes) -> dict[str, Any]:
    """The Ray task (module docstring): unpack the dependencies `names` (one tar each in `blobs`) into a
    temporary folder, run the step there, and return its result or error with its output folder packed."""
    tmp = Path(tempfile.mkdtemp(prefix="drivelab-step-"))
    try:
        out = tmp / "out"
        out.mkdir()
        deps: dict[str, tuple[str, dict[str, Any]]] = {}
        try:
            for name, blob in zip(names, blobs, strict=True):
                folder = tmp / "deps" / name
                unpack(blob, folder)
                deps[name] = (str(folder), call.deps[name][1])
            local = StepCall(call.key, call.fn, call.params, deps, str(out), call.threads)
            result = execute(local)
        except StepError as exc:
            return {"ok": False, "message": exc.message, "trace": exc.trace, "files": pack(out)}
        except Exception as exc:  # unpacking, a full disk: not the step's own error, but reported alike
            return {
                "ok": False,
                "message": f"on the Ray worker: {type(exc).__name__}: {exc}",
                "trace": traceback.format_exc(),
                "files": pack(out),
            }
        return {"ok": True, "result": result, "files": pack(out)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise StudyError(f"running steps on Ray needs Ray installed: {INSTALL_HINT}") from None
    return ray


class RayExecutor:
    """Steps as Ray tasks, their files through the object store (module docstring)."""

    def __init__(
        self,
        address: str,
        workers: int | None = None,
        threads: int = 1,
        *,
        runtime_env: dict[str, Any] | None = None,
    ) -> None:
        ray = _import_ray()
        self._ray = ray
        self.address = address.strip() or "auto"
        self.threads = max(1, threads)
        if workers is not None and workers < 1:
            raise StudyError("a Ray executor needs at least one worker")
        self._owned = False
        if ray.is_initialized():
            where = "this process's Ray connection"
        else:
            kwargs: dict[str, Any] = {
                "log_to_driver": False,  # a step's output is in its log.txt; the console keeps the bars
                "logging_level": logging.WARNING,
            }
            if runtime_env is not None:
                kwargs["runtime_env"] = runtime_env
            if self.address == "local":
                cpus = (workers or os.cpu_count() or 1) * self.threads
                kwargs.update(address="local", num_cpus=cpus, include_dashboard=False)
                where = f"a local Ray instance ({cpus} CPU(s))"
            else:
                _check_port(self.address)
                kwargs["address"] = self.address
                where = f"the Ray cluster at {self.address}"
            try:
                ray.init(**kwargs)
            except Exception as exc:
                with contextlib.suppress(Exception):
                    ray.shutdown()
                raise StudyError(f"cannot reach a Ray cluster at {self.address}: {_one_line(exc)}") from None
            self._owned = True
        try:
            resources = ray.cluster_resources()
        except Exception as exc:
            self._shutdown()
            raise StudyError(f"cannot reach a Ray cluster at {self.address}: {_one_line(exc)}") from None
        self.cluster_cpus = float(resources.get("CPU", 0.0))
        self.cluster_gpus = float(resources.get("GPU", 0.0))
        self.workers = max(1, workers or int(self.cluster_cpus // self.threads))
        self._where = where
        self._task = ray.remote(run_packed)
        self._lock = threading.Lock()
        self._blobs: dict[str, Any] = {}  # dependency folder -> ObjectRef of its tar
        self.folders_put = 0  # dependency folders put into the object store so far
        self._pending: dict[Any, tuple[StepCall, Future[dict[str, Any]]]] = {}
        self._closed = False
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._monitor = threading.Thread(target=self._watch, name="ray-executor", daemon=True)
        self._monitor.start()

    # ---- the Executor protocol -----------------------------------------------------------------------------

    def submit(self, call: StepCall) -> Future[dict[str, Any]]:
        if self._closed:
            raise StudyError("the Ray executor is closed")
        fut: Future[dict[str, Any]] = Future()
        threads = max(self.threads, call.threads)
        if threads > self.cluster_cpus and threads > self._refresh()[0]:  # a task Ray could never place
            msg = (
                f"{call.key} asks for {threads} CPU(s) (threads), but the Ray cluster at {self.address} has "
                f"{self.cluster_cpus:g}"
            )
            fut.set_exception(StepError(msg, ""))
            return fut
        gpus = 0
        if wants_cuda(call.params):
            if self.cluster_gpus <= 0 and self._refresh()[1] <= 0:
                msg = f"{call.key} asks for device cuda, but the Ray cluster at {self.address} has no GPU"
                fut.set_exception(StepError(msg, ""))
                return fut
            gpus = 1
        names = sorted(call.deps)
        try:
            refs = [self._blob(call.deps[n][0]) for n in names]
        except OSError as exc:
            fut.set_exception(StepError(f"cannot pack a dependency of {call.key}: {exc}", ""))
            return fut
        task = self._task.options(
            num_cpus=threads, num_gpus=gpus, max_retries=MAX_RETRIES, name=call.key.replace("/", ".")
        )
        ref = task.remote(call, names, *refs)
        with self._lock:
            self._pending[ref] = (call, fut)
        self._wake.set()
        return fut

    def close(self, cancel: bool = False) -> None:
        """Wait for the running steps (or with `cancel`, cancel them: force-kill the running tasks, drop the
        queued ones), then leave the cluster (and stop the instance when this executor started it)."""
        if self._closed:
            return
        self._closed = True
        if cancel:
            with self._lock:
                pending = list(self._pending.items())
                self._pending.clear()
            for ref, (_, fut) in pending:
                with contextlib.suppress(Exception):
                    self._ray.cancel(ref, force=True)
                fut.cancel()
        else:
            while True:
                with self._lock:
                    if not self._pending:
                        break
                self._wake.set()
                self._stop.wait(0.1)
        self._stop.set()
        self._wake.set()
        self._monitor.join(timeout=10)
        self._blobs.clear()
        self._shutdown()

    def describe(self) -> str:
        gpus = f", {self.cluster_gpus:g} GPU(s)" if self.cluster_gpus else ""
        return (
            f"ray: {self._where}, {self.workers} worker(s) × {self.threads} thread(s) "
            f"of {self.cluster_cpus:g} CPU(s){gpus}"
        )

    # ---- inside -------------------------------------------------------------------------------------------

    def _refresh(self) -> tuple[float, float]:
        """The cluster's CPUs and GPUs now (an autoscaling cluster grows)."""
        with contextlib.suppress(Exception):
            resources = self._ray.cluster_resources()
            self.cluster_cpus = float(resources.get("CPU", 0.0))
            self.cluster_gpus = float(resources.get("GPU", 0.0))
        return self.cluster_cpus, self.cluster_gpus

    def _blob(self, folder: str) -> Any:
        """The object holding a dependency folder's tar, put into the object store on first use."""
        key = str(Path(folder).resolve())
        with self._lock:
            ref = self._blobs.get(key)
        if ref is None:
            ref = self._ray.put(pack(key))
            with self._lock:
                if key not in self._blobs:
                    self._blobs[key] = ref
                    self.folders_put += 1
                ref = self._blobs[key]
        return ref

    def _watch(self) -> None:
        """Resolve each step's Future as its task finishes (a thread of the driver)."""
        errors = 0
        while not self._stop.is_set():
            with self._lock:
                refs = list(self._pending)
            if not refs:
                self._wake.wait(0.5)
                self._wake.clear()
                continue
            try:
                ready, _ = self._ray.wait(refs, num_returns=1, timeout=0.5)
                errors = 0
            except Exception as exc:  # the connection to the cluster failed: try again, then give up on them
                errors += 1
                if errors < WAIT_ERRORS:
                    self._stop.wait(1.0)
                    continue
                with self._lock:
                    lost = [self._pending.pop(ref) for ref in refs if ref in self._pending]
                for _, fut in lost:
                    fut.set_exception(RayWorkerLost(f"lost the Ray cluster: {_one_line(exc)}"))
                errors = 0
                continue
            for ref in ready:
                with self._lock:
                    entry = self._pending.pop(ref, None)
                if entry is not None:
                    self._finish(ref, *entry)

    def _finish(self, ref: Any, call: StepCall, fut: Future[dict[str, Any]]) -> None:
        try:
            value = self._ray.get(ref)
        except self._ray.exceptions.TaskCancelledError:
            fut.cancel()
            return
        except Exception as exc:
            fut.set_exception(RayWorkerLost(f"{type(exc).__name__}: {_one_line(exc)}"))
            return
        try:
            unpack(value["files"], call.out)
        except Exception as exc:
            fut.set_exception(StepError(f"cannot unpack the files of {call.key}: {exc}", ""))
            return
        if value["ok"]:
            fut.set_result(value["result"])
        else:
            fut.set_exception(StepError(value["message"], value["trace"]))

    def _shutdown(self) -> None:
        if self._owned:
            self._owned = False
            with contextlib.suppress(Exception):
                self._ray.shutdown()


def _check_port(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """A StudyError at once when a "host:port" or "ray://host:port" address does not answer (Ray itself
    waits a minute or more for a GCS that is not there)."""
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return  # "auto", a name Ray resolves itself: Ray says what is wrong
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise StudyError(f"cannot reach a Ray cluster at {address}: {hostport}: {exc}") from None


def _one_line(exc: BaseException, limit: int = 400) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


__all__ = ["RayExecutor", "RayWorkerLost", "pack", "run_packed", "unpack", "wants_cuda"]
