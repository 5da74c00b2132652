"""A car's control state for tests: one set of defaults, each test saying only what it changes."""

from __future__ import annotations

from typing import Any

from drivelab.core import wire

DEFAULTS: dict[str, Any] = {
    "mode": "user",
    "armed": True,
    "estopped": False,
    "throttle": 0.3,
    "steering_trim": 0.0,
    "artificial_delay_ms": 0.0,
    "recording": False,
    "model_id": None,
    "link_ok": True,
}


def car_state(**changes: Any) -> wire.CarState:
    """An armed, linked car in user mode at throttle 0.3, with `changes` applied (validated)."""
    return wire.CarState.model_validate({**DEFAULTS, **changes})
