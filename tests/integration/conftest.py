"""Integration fixtures: a real drivelab server (uvicorn on 127.0.0.1, ephemeral port, SQLite in tmp_path).

Fixtures (stable interface; other parts' integration tests use them):

- ``live_server`` -> LiveServer: the server in a background thread of this process, started per test.
- ``server_factory`` -> callable(**settings_overrides) -> LiveServer: more servers, or custom settings
  (e.g. ``server_factory(heartbeat_interval_s=0.05)``); each one is stopped at teardown.
- ``server_process`` -> callable(data_dir: Path | None = None) -> ServerProcess: the server as a separate
  ``python -m server.cli`` process (``drivelab server``), for crash tests: ``.kill9()``, ``.stop()``.

LiveServer and ServerProcess both offer:
    base_url          "http://127.0.0.1:<port>"
    ws_url            "ws://127.0.0.1:<port>"
    data_dir          Path of the server's data dir
    operator_token    str; ``headers`` = {"Authorization": "Bearer <operator token>"}
    car_token(car_id) the car's websocket token (created on first request)
    car_url(car_id)   "ws://127.0.0.1:<port>/ws/car?token=<car token>"
    viewer_url()      "ws://127.0.0.1:<port>/ws/viewer?token=<operator token>"
    settings          the ServerSettings it runs with (LiveServer only: ``app`` is the FastAPI app)
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.cli import stop_process
from server.runner import ThreadedServer
from server.settings import ServerSettings

REPO = Path(__file__).resolve().parents[2]


@dataclass
class _Endpoints:
    base_url: str
    ws_url: str
    data_dir: Path
    operator_token: str
    _car_tokens: dict[str, str] = field(default_factory=dict)

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.operator_token}"}

    def car_token(self, car_id: str) -> str:
        """The car's token, asked from the server (which generates it on first request)."""
        if car_id not in self._car_tokens:
            r = httpx.post(f"{self.base_url}/api/cars/{car_id}/token", headers=self.headers, timeout=10)
            r.raise_for_status()
            self._car_tokens[car_id] = r.json()["token"]
        return self._car_tokens[car_id]

    def car_url(self, car_id: str) -> str:
        return f"{self.ws_url}/ws/car?token={self.car_token(car_id)}"

    def viewer_url(self) -> str:
        return f"{self.ws_url}/ws/viewer?token={self.operator_token}"


@dataclass
class LiveServer(_Endpoints):
    settings: ServerSettings | None = None
    app: Any = None
    _threaded: ThreadedServer | None = None

    def stop(self) -> None:
        if self._threaded is not None:
            self._threaded.stop()
            self._threaded = None


def _start_threaded(data_dir: Path, **overrides: Any) -> LiveServer:
    settings = ServerSettings(host="127.0.0.1", port=0, data_dir=data_dir, **overrides)
    threaded = ThreadedServer(settings).start()
    base = f"127.0.0.1:{threaded.port}"
    return LiveServer(
        base_url=f"http://{base}",
        ws_url=f"ws://{base}",
        data_dir=data_dir,
        operator_token=threaded.app.state.tokens.operator_token,
        settings=settings,
        app=threaded.app,
        _threaded=threaded,
    )


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[Callable[..., LiveServer]]:
    started: list[LiveServer] = []

    def start(**overrides: Any) -> LiveServer:
        data_dir = overrides.pop("data_dir", None) or tmp_path / f"server-{len(started)}"
        server = _start_threaded(Path(data_dir), **overrides)
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture
def live_server(server_factory: Callable[..., LiveServer]) -> LiveServer:
    return server_factory()


@dataclass
class ServerProcess(_Endpoints):
    proc: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None

    def kill9(self) -> None:
        """SIGKILL: no shutdown code runs (what a crash or power cut leaves behind)."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc, 10.0)

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path else ""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def server_process(tmp_path: Path) -> Iterator[Callable[..., ServerProcess]]:
    procs: list[ServerProcess] = []

    def spawn(data_dir: Path | None = None, timeout_s: float = 30.0) -> ServerProcess:
        data_dir = data_dir or tmp_path / "server-process"
        port = _free_port()
        log_path = tmp_path / f"server-process-{len(procs)}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        cmd = [sys.executable, "-m", "server.cli", "--host", "127.0.0.1", "--port", str(port)]
        cmd += ["--data-dir", str(data_dir)]
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        base = f"127.0.0.1:{port}"
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with {proc.returncode}:\n{log_path.read_text()}")
            try:
                if httpx.get(f"http://{base}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"server did not start:\n{log_path.read_text()}")
            time.sleep(0.05)
        token = json.loads((data_dir / "tokens.json").read_text())["operator"]
        sp = ServerProcess(f"http://{base}", f"ws://{base}", data_dir, token, proc=proc, log_path=log_path)
        procs.append(sp)
        return sp

    yield spawn
    for sp in procs:
        sp.stop()
