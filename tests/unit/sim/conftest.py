"""Shared helpers of the simulator tests."""

from __future__ import annotations

import cv2
import pytest

cv2.setNumThreads(1)


@pytest.fixture(scope="session")
def tartu17():  # type: ignore[no-untyped-def]
    from car_agent.sim import get_track

    return get_track("tartu17")
