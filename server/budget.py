"""Per-car budgets: what one car may cost the server, so that one car can never slow the others.

A car's messages pass a `RateBudget` (token buckets for messages and bytes per second) before the server
does any work on them. A car over its budget is throttled: its socket is not read until the budget refills,
which is backpressure on that car alone (TCP fills up on its side). A car that stays over budget for
`close_after_s` is closed with CLOSE_RATE_LIMITED. `LogLimiter` keeps one car's chatter from filling the log.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

CLOSE_RATE_LIMITED = 4429  # websocket close code: the car stayed over its message or byte budget


@dataclass(frozen=True)
class BudgetSettings:
    """A car's allowance. The defaults are ~20x an honest car: 20 frames/s of ~10 KB, a ping a second,
    a few events; a car sending 1 MiB frames gets about 8 of them a second."""

    messages_per_s: float = 400.0
    message_burst: float = 800.0
    bytes_per_s: float = 8 * 1024 * 1024
    byte_burst: float = 16 * 1024 * 1024
    close_after_s: float = 5.0  # continuously over budget this long: closed


class RateLimited(Exception):
    """The car stayed over its budget for close_after_s."""


class RateBudget:
    """Token buckets for one car's messages and bytes; `charge` says how long to wait before reading on."""

    def __init__(self, settings: BudgetSettings, clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._clock = clock
        self._messages = settings.message_burst
        self._bytes = settings.byte_burst
        self._at = clock()
        self._over_since: float | None = None
        self.throttled_s = 0.0  # total time this car was made to wait

    def charge(self, nbytes: int) -> float:
        """Take one message of `nbytes` from the buckets; returns the seconds to wait (0 within budget).

        Raises RateLimited when the car has been over budget for close_after_s without a break."""
        s = self.settings
        now = self._clock()
        dt = now - self._at
        self._at = now
        self._messages = min(s.message_burst, self._messages + dt * s.messages_per_s) - 1.0
        self._bytes = min(s.byte_burst, self._bytes + dt * s.bytes_per_s) - nbytes
        wait = max(-self._messages / s.messages_per_s, -self._bytes / s.bytes_per_s, 0.0)
        if wait <= 0.0:
            self._over_since = None
            return 0.0
        if self._over_since is None:
            self._over_since = now
        elif now - self._over_since >= s.close_after_s:
            raise RateLimited(
                f"over its budget for {now - self._over_since:.1f} s "
                f"({s.messages_per_s:.0f} messages/s, {s.bytes_per_s / 1e6:.1f} MB/s)"
            )
        self.throttled_s += wait
        return wait


class LogLimiter:
    """At most `lines` log lines per `period_s` for one source; the rest are counted and summarised."""

    def __init__(self, log: logging.Logger, lines: int = 20, period_s: float = 10.0) -> None:
        self.log = log
        self.lines = lines
        self.period_s = period_s
        self._window = -float("inf")
        self._count = 0
        self._suppressed = 0

    def info(self, msg: str, *args: object) -> None:
        self._emit(logging.INFO, msg, *args)

    def warning(self, msg: str, *args: object) -> None:
        self._emit(logging.WARNING, msg, *args)

    def _emit(self, level: int, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._window >= self.period_s:
            if self._suppressed:
                self.log.log(
                    level, "(%d similar lines suppressed in %.0f s)", self._suppressed, self.period_s
                )
            self._window, self._count, self._suppressed = now, 0, 0
        if self._count < self.lines:
            self._count += 1
            self.log.log(level, msg, *args)
        else:
            self._suppressed += 1
