"""The remote-user pilot: drives with the latest `drive` message from the dashboard, keyboard or gamepad."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from drivelab.core.types import STOP, Command, Observation


class RemoteUserPilot:
    """Returns the operator's latest steering and throttle; STOP when none arrived for `timeout_s`."""

    name = "user"

    def __init__(self, timeout_s: float = 0.5, now: Callable[[], float] = time.monotonic) -> None:
        self.timeout_s = timeout_s
        self._now = now
        self._lock = threading.Lock()
        self._latest = STOP
        self._received_at: float | None = None

    def update(self, steering: float, throttle: float) -> None:
        """Take a new command from the operator (any thread)."""
        with self._lock:
            self._latest = Command(steering, throttle).clamped()
            self._received_at = self._now()

    def current(self) -> Command:
        """The operator's command now: the latest one while fresh, else STOP."""
        with self._lock:
            if self._received_at is None or self._now() - self._received_at > self.timeout_s:
                return STOP
            return self._latest

    def __call__(self, obs: Observation) -> Command:
        return self.current()
