"""Errors of the simulator, as one tree.

drivelab.core.errors.DrivelabError
└── SimError
    ├── TrackError        a track file or spec is malformed, not closed, or overlaps itself
    ├── SimConfigError    a simulator, physics or camera parameter is out of range
    └── RecordError       headless recording could not write its session (drivelab/sim/record.py)
"""

from __future__ import annotations

from drivelab.core.errors import DrivelabError


class SimError(DrivelabError):
    """Base of every error the simulator raises on purpose."""


class TrackError(SimError):
    """A track spec or JSON file is invalid; the message names the file, the field and what is wrong."""


class SimConfigError(SimError, ValueError):
    """A simulator, physics or camera parameter is out of its documented range."""


class RecordError(SimError):
    """Headless recording failed: the session folder exists, a write failed, or the model is unusable."""
