"""The study runner's errors: one base under `DrivelabError`."""

from __future__ import annotations

from drivelab.core.errors import DrivelabError


class StudyError(DrivelabError):
    """A study could not be configured, run or reported; the message says what and why."""

    http_status = 422


class StudyConfigError(StudyError, ValueError):
    """A study config (file or flags) is invalid."""


class StepFailed(StudyError):
    """A step raised: its key, and the error it raised as text (the worker's traceback is in its log)."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"step {key} failed: {message}")
        self.key = key
        self.message = message
