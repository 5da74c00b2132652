"""A real lab stack for the dashboard tests: `drivelab server` and `drivelab car --backend sim` as processes.

The server runs on an ephemeral loopback port with its own data dir; its operator token is read from
`<data dir>/tokens.json` (server/auth.py), the car's token is asked from `POST /api/cars/{id}/token`.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from server.cli import stop_process

REPO = Path(__file__).resolve().parents[2]
CAR_ID = "sim-1"
START_TIMEOUT_S = 60.0


class StackError(RuntimeError):
    """The server or the car did not come up; carries both logs."""


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _drivelab(*args: str) -> list[str]:
    return [sys.executable, "-m", "drivelab.cli", *args]


@dataclass
class LiveStack:
    """The running server and simulated car, with what a test needs to reach them."""

    base_url: str
    operator_token: str
    car_id: str
    data_dir: Path
    log_dir: Path
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    server_cmd: list[str] = field(default_factory=list)
    restarts: int = 0

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.operator_token}"}

    def dashboard_url(self, token: str | None = None) -> str:
        return f"{self.base_url}/#token={self.operator_token if token is None else token}"

    def get(self, path: str) -> Any:
        r = httpx.get(f"{self.base_url}{path}", headers=self.headers, timeout=10)
        r.raise_for_status()
        return r.json()

    def post(self, path: str, body: dict[str, Any] | None = None) -> Any:
        r = httpx.post(f"{self.base_url}{path}", headers=self.headers, json=body, timeout=10)
        r.raise_for_status()
        return r.json()

    def car(self, car_id: str | None = None) -> dict[str, Any]:
        """The server's CarPublic of car_id (default: the stack's car)."""
        car: dict[str, Any] = self.get(f"/api/cars/{car_id or self.car_id}")
        return car

    def start_car(self, car_id: str) -> subprocess.Popen[bytes]:
        """Start `drivelab car --backend sim` as car_id; return once the server has its frames."""
        token = self.post(f"/api/cars/{car_id}/token")["token"]
        cmd = _drivelab("car", "--server", self.base_url, "--token", token, "--backend", "sim")
        proc = _spawn([*cmd, "--car-id", car_id], self.log_dir / f"car-{car_id}.log")
        self.procs.append(proc)
        _wait(
            self,
            f"frames from {car_id}",
            lambda: (c := self.car(car_id))["connected"] and c["last_seq"] is not None,
        )
        return proc

    def stop_server(self) -> None:
        """Stop the server process (the cars keep running and try to reconnect)."""
        server = self.procs[0]
        stop_process(server, 10.0)

    def start_server(self) -> None:
        """Start the server again on the same port and data dir; return once it answers."""
        self.restarts += 1
        self.procs[0] = _spawn(self.server_cmd, self.log_dir / f"server-{self.restarts}.log")
        health = f"{self.base_url}/api/health"
        _wait(self, "server health", lambda: httpx.get(health, timeout=1).status_code == 200)

    def stop_car(self, proc: subprocess.Popen[bytes]) -> None:
        stop_process(proc, 10.0)
        self.procs.remove(proc)

    def command(self, body: dict[str, Any]) -> None:
        """Send a car command over REST and require the car's ack (tests put the car in a known state)."""
        result = self.post(f"/api/cars/{self.car_id}/commands", body)
        if result["status"] != "acked":
            raise StackError(f"{body} was not acked: {result}")

    def logs(self) -> str:
        parts = []
        for path in sorted(self.log_dir.glob("*.log")):
            parts.append(f"--- {path.name} ---\n{path.read_text(errors='replace')[-4000:]}")
        return "\n".join(parts)

    def stop(self) -> None:
        for proc in reversed(self.procs):
            stop_process(proc, 10.0)
        self.procs.clear()


def _spawn(cmd: list[str], log_path: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log_path, "wb") as log:
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)


def _wait(stack: LiveStack, what: str, ready: Any, timeout_s: float = START_TIMEOUT_S) -> Any:
    """Poll ready() until it returns a truthy value; any process exit or the deadline raises StackError."""
    deadline = time.monotonic() + timeout_s
    while True:
        for proc in stack.procs:
            if proc.poll() is not None:
                raise StackError(
                    f"{proc.args!r} exited with {proc.returncode} before {what}:\n{stack.logs()}"
                )
        try:
            value = ready()
        except (httpx.TransportError, httpx.HTTPStatusError, OSError, ValueError, KeyError):
            value = None
        if value:
            return value
        if time.monotonic() > deadline:
            raise StackError(f"no {what} within {timeout_s:.0f} s:\n{stack.logs()}")
        time.sleep(0.1)


def start_stack(root: Path, car_id: str = CAR_ID) -> LiveStack:
    """Start the server, then the simulated car; return once the car streams frames."""
    data_dir, log_dir = root / "data", root / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    server_cmd = _drivelab("server", "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir))
    stack = LiveStack(base_url, "", car_id, data_dir, log_dir, server_cmd=server_cmd)
    stack.procs.append(_spawn(server_cmd, log_dir / "server.log"))
    try:
        _wait(
            stack, "server health", lambda: httpx.get(f"{base_url}/api/health", timeout=1).status_code == 200
        )
        stack.operator_token = json.loads((data_dir / "tokens.json").read_text())["operator"]
        stack.start_car(car_id)
    except BaseException:
        stack.stop()
        raise
    return stack
