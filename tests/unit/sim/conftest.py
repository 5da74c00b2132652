"""Shared fixtures of the simulator tests."""

from __future__ import annotations

import pytest

from drivelab.sim import Track, get_track


@pytest.fixture(scope="session")
def tartu17() -> Track:
    return get_track("tartu17")
