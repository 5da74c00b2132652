"""Runs a CarAgent on a thread against a server (the integration tests' real one), plus REST helpers."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import httpx

from car_agent.agent import AgentConfig, CarAgent
from car_agent.link import LinkConfig
from drivelab.core.types import CarBackend, Command, Observation, Pilot


class SteadyTeacher:
    """A teacher that always asks for the same command, and can be made to hang (a stalled pilot)."""

    name = "teacher"

    def __init__(self, steering: float = 0.2, throttle: float = 0.3) -> None:
        self.command = Command(steering, throttle)
        self.hang = threading.Event()
        self.release = threading.Event()

    def __call__(self, obs: Observation) -> Command:
        if self.hang.is_set():
            self.release.wait(10.0)
        return self.command


@contextmanager
def car_running(
    base_url: str,
    token: str,
    car: CarBackend,
    *,
    car_id: str,
    teacher: Pilot | None = None,
    label_from_teacher: bool = False,
    **config: Any,
) -> Iterator[CarAgent]:
    """Start the agent on a thread; stop it (and check it stopped) on exit."""
    cfg = AgentConfig(car_id=car_id, backend=config.pop("backend", "fake"), **config)
    link = LinkConfig(server=base_url, token=token, backoff_initial_s=0.05, backoff_max_s=0.3)
    agent = CarAgent(cfg, car, link, teacher=teacher, label_from_teacher=label_from_teacher)
    stop = threading.Event()
    thread = threading.Thread(target=agent.run, args=(stop,), name=f"car-{car_id}")
    thread.start()
    try:
        yield agent
    finally:
        stop.set()
        thread.join(10.0)
        assert not thread.is_alive(), "the car agent did not stop"


def wait_until(pred: Callable[[], Any], timeout: float = 10.0, what: str = "condition") -> Any:
    """Poll `pred` until it returns something truthy; fail after `timeout`."""
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def car_public(base_url: str, headers: dict[str, str], car_id: str) -> dict[str, Any] | None:
    r = httpx.get(f"{base_url}/api/cars/{car_id}", headers=headers, timeout=5)
    return r.json() if r.status_code == 200 else None


def command(base_url: str, headers: dict[str, str], car_id: str, body: dict[str, Any]) -> dict[str, Any]:
    r = httpx.post(f"{base_url}/api/cars/{car_id}/commands", json=body, headers=headers, timeout=10)
    r.raise_for_status()
    return dict(r.json())
