"""Operator commands over REST: each outcome, kept per car (bounded) so it can be read back or waited on.

A command is sent to its car through the hub (`CarHub.post_command`) and settled by the car's ack: `acked`,
`failed` (the car refused it and said why, or disconnected) or `timeout` (no ack in time). Most commands
settle within the hub's command timeout while the REST request waits. A long command (a model load:
download, checks, warm-up) is answered at once as `pending` and settled by a task of its own, with its own
timeout; `GET /api/cars/{id}/commands/{command_id}?wait=` reads it, or waits for it to settle.

Memory is bounded: the last `per_car` commands of each car are kept (a pending one that is pushed out still
settles; its record is simply gone), and `close()` cancels the tasks still waiting at shutdown.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

from drivelab.core import wire

DEFAULT_PER_CAR = 64
# Commands whose ack may take longer than a REST request should wait: answered 202 and settled later.
LONG_COMMANDS: tuple[type[wire.AnyCommand], ...] = (wire.LoadModel,)


class CommandStatus(StrEnum):
    PENDING = "pending"
    ACKED = "acked"
    FAILED = "failed"
    TIMEOUT = "timeout"


@dataclass
class CommandRecord:
    """One command sent to a car and what became of it."""

    command_id: str
    car_id: str
    kind: str
    sent_at: float  # unix seconds
    status: CommandStatus = CommandStatus.PENDING
    detail: str | None = None  # the car's reason for a failure, or what timed out
    finished_at: float | None = None
    settled: asyncio.Event = field(default_factory=asyncio.Event, repr=False)


class CommandLog:
    """The recent commands of every car, by id; lives on the event loop (not thread-safe)."""

    def __init__(self, per_car: int = DEFAULT_PER_CAR) -> None:
        if per_car < 1:
            raise ValueError("per_car must be at least 1")
        self.per_car = per_car
        self._cars: dict[str, OrderedDict[str, CommandRecord]] = {}
        self._tasks: set[asyncio.Task[CommandRecord]] = set()

    def add(self, car_id: str, command_id: str, kind: str) -> CommandRecord:
        """A new pending command; the car's oldest record goes when it has `per_car` already."""
        records = self._cars.setdefault(car_id, OrderedDict())
        record = CommandRecord(command_id, car_id, kind, time.time())
        records[command_id] = record
        while len(records) > self.per_car:
            records.popitem(last=False)
        return record

    def get(self, car_id: str, command_id: str) -> CommandRecord | None:
        records = self._cars.get(car_id)
        return None if records is None else records.get(command_id)

    def recent(self, car_id: str) -> list[CommandRecord]:
        """The car's kept commands, newest first."""
        return list(reversed(self._cars.get(car_id, {}).values()))

    async def settle(
        self,
        record: CommandRecord,
        ack: asyncio.Future[wire.Ack],
        timeout_s: float,
        on_timeout: Callable[[], None] = lambda: None,
    ) -> CommandRecord:
        """Wait up to timeout_s for the car's ack and record the outcome (`on_timeout` forgets the ack)."""
        try:
            result = await asyncio.wait_for(asyncio.shield(ack), timeout_s)
        except TimeoutError:
            on_timeout()
            self._finish(record, CommandStatus.TIMEOUT, f"no ack from {record.car_id} within {timeout_s:g} s")
        else:
            if result.ok:
                self._finish(record, CommandStatus.ACKED, None)
            else:
                self._finish(record, CommandStatus.FAILED, result.error or "refused by the car")
        return record

    def follow(
        self,
        record: CommandRecord,
        ack: asyncio.Future[wire.Ack],
        timeout_s: float,
        on_timeout: Callable[[], None] = lambda: None,
    ) -> None:
        """Settle a long command in the background (see settle)."""
        task = asyncio.get_running_loop().create_task(self.settle(record, ack, timeout_s, on_timeout))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def wait(self, record: CommandRecord, timeout_s: float) -> CommandRecord:
        """The record once settled, or as it is after timeout_s."""
        if timeout_s > 0 and record.status is CommandStatus.PENDING:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(record.settled.wait(), timeout_s)
        return record

    def close(self) -> None:
        """Cancel the background settles (at shutdown)."""
        for task in list(self._tasks):
            task.cancel()
        self._tasks.clear()

    @staticmethod
    def _finish(record: CommandRecord, status: CommandStatus, detail: str | None) -> None:
        record.status, record.detail, record.finished_at = status, detail, time.time()
        record.settled.set()
