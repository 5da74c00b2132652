"""The safety guard: the one place that decides whether the car may move, and the watchdog that stops it.

`GuardedBackend` wraps any backend. Every command passes through it; unless the car is armed, not
e-stopped and hears the server's heartbeat, the actuators get STOP instead. A watchdog thread stops the
car by itself (calling `backend.stop()` from its own thread, so a blocked drive loop or a stalled pilot
cannot keep a command on the actuators) and latches: after a missed heartbeat or a stall the car stays
stopped until the link is back *and* the operator re-arms.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

from drivelab.core.errors import DrivelabError
from drivelab.core.types import STOP, CarBackend, Command, Observation

log = logging.getLogger(__name__)


class GuardError(DrivelabError, RuntimeError):
    """A request the guard refuses (e.g. arming while the server's heartbeat is missing)."""


class GuardedBackend:
    """A CarBackend that applies STOP unless armed, not e-stopped and linked; adds the steering trim and caps
    |throttle| at `max_throttle`."""

    def __init__(
        self,
        backend: CarBackend,
        *,
        heartbeat: Callable[[], float | None],
        heartbeat_timeout_s: float = 0.5,
        stall_timeout_s: float = 0.5,
        expected_cycle_s: Callable[[], float] = lambda: 0.05,
        on_trip: Callable[[str], None] = lambda reason: None,
        now: Callable[[], float] = time.monotonic,
        check_every_s: float = 0.01,
    ) -> None:
        self.backend = backend
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.stall_timeout_s = stall_timeout_s
        self.steering_trim = 0.0
        self.max_throttle = 1.0  # the car's cap on |throttle|: every mode, every command (set_max_throttle)
        self.armed = False
        self.estopped = False
        self.stop_reason: str | None = "not armed"
        self.trips = 0
        self._heartbeat = heartbeat
        self._expected_cycle_s = expected_cycle_s
        self._on_trip = on_trip
        self._now = now
        self._check_every_s = check_every_s
        self._lock = threading.Lock()  # serialises apply and stop, so a stop cannot be overwritten
        self._last_apply: float | None = None
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    # ---- state ------------------------------------------------------------------------------------------

    def link_ok(self) -> bool:
        """True while the last server heartbeat is fresher than the timeout."""
        beat = self._heartbeat()
        return beat is not None and self._now() - beat <= self.heartbeat_timeout_s

    def allowed(self) -> bool:
        """May the car move right now?"""
        return self.armed and not self.estopped and self.link_ok()

    def set_max_throttle(self, max_throttle: float) -> None:
        """Cap |throttle| at actuation from the next command on (every mode, the teacher and the remote user
        alike); GuardError outside [0, 1]. The cap only ever lowers a command's throttle, never raises it."""
        if not (math.isfinite(max_throttle) and 0.0 <= max_throttle <= 1.0):
            raise GuardError(f"max throttle must be within [0, 1], got {max_throttle!r}")
        self.max_throttle = float(max_throttle)

    def arm(self) -> None:
        """Clear the e-stop and watchdog latches; refused without a live link."""
        if not self.link_ok():
            raise GuardError("cannot arm: no heartbeat from the server")
        self._last_apply = None  # a stall before arming is not a stall of the armed car
        self.estopped = False
        self.armed = True
        self.stop_reason = None
        log.info("armed")

    def estop(self) -> None:
        """Stop now and latch until `arm()`."""
        self.estopped = True
        self.armed = False
        self.stop_reason = "estop"
        self.stop()
        log.warning("E-STOP")

    def trip(self, reason: str) -> None:
        """Stop and latch (disarm) because of a fault; reported through on_trip."""
        was_armed = self.armed
        self.armed = False
        self.stop_reason = reason
        self.stop()
        if was_armed:
            self.trips += 1
            log.warning("%s; car stopped until re-armed", reason)
            try:
                self._on_trip(reason)
            except Exception:
                log.exception("on_trip callback failed")

    # ---- CarBackend -------------------------------------------------------------------------------------

    def read(self) -> Observation:
        return self.backend.read()

    def apply(self, command: Command) -> Command:
        with self._lock:
            self._last_apply = self._now()
            if not self.allowed():
                return self.backend.apply(STOP)
            trimmed = Command(command.steering + self.steering_trim, command.throttle).clamped()
            cap = self.max_throttle  # read once: the link thread may lower it while this frame is applied
            return self.backend.apply(Command(trimmed.steering, max(-cap, min(cap, trimmed.throttle))))

    def stop(self) -> None:
        """Stop the actuators; if the drive loop holds the lock (blocked in apply), stop without it."""
        if self._lock.acquire(timeout=0.05):
            try:
                self.backend.stop()
            finally:
                self._lock.release()
        else:
            self.backend.stop()

    def close(self) -> None:
        self.close_watchdog()
        self.stop()
        self.backend.close()

    # ---- watchdog ---------------------------------------------------------------------------------------

    def start_watchdog(self) -> None:
        """Start the thread that trips on a missed heartbeat or a stalled drive loop."""
        self._thread = threading.Thread(target=self._watch, name="car-watchdog", daemon=True)
        self._thread.start()

    def close_watchdog(self) -> None:
        self._closing.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)

    def check(self) -> None:
        """One watchdog check (the thread calls this every `check_every_s`)."""
        if not self.armed:
            return
        now = self._now()
        beat = self._heartbeat()
        # Trip two check periods early, so that the stop lands within the timeout despite thread scheduling.
        if beat is None or now - beat > self.heartbeat_timeout_s - 2 * self._check_every_s:
            age = "never" if beat is None else f"{now - beat:.2f} s"
            self.trip(f"watchdog: no server heartbeat ({age})")
            return
        last = self._last_apply
        budget = self.stall_timeout_s + self._expected_cycle_s()
        if last is not None and now - last > budget:
            self.trip(f"watchdog: drive loop stalled ({now - last:.2f} s without a command)")

    def _watch(self) -> None:
        while not self._closing.wait(self._check_every_s):
            try:
                self.check()
            except Exception:  # the watchdog must outlive any bug in a callback
                log.exception("watchdog check failed; stopping the car")
                self.backend.stop()
