"""The trainer's exceptions, one tree so callers can catch exactly what they can handle.

Errors::

    drivelab.core.errors.DrivelabError
    └── TrainerError
        ├── TubError            a Donkey tub that is missing, corrupt or partial
        ├── SourceError         a recording that cannot be opened as training data
        ├── SelectionError      sessions that cannot be selected as asked, or disagree on their speed label
        ├── DatasetError        a dataset that cannot be built (no samples, bad crop, unknown frames, ...)
        ├── SplitError          a split that cannot be made (too few samples for the folds, bad fraction)
        ├── ModelError          an architecture that cannot be built for the given input shape
        ├── RunError            a run folder that cannot be written, or whose model does not match its card
        └── EvaluationError     runs or data that cannot be evaluated together
"""

from __future__ import annotations

from drivelab.core.errors import DrivelabError


class TrainerError(DrivelabError):
    """Base of every trainer error."""


class TubError(TrainerError):
    """A Donkey Car tub v2 folder that is missing, corrupt or partial."""


class SourceError(TrainerError):
    """A recording (session or tub) that cannot be opened as training data."""


class SelectionError(TrainerError):
    """Sessions that cannot be selected by their metadata as asked, or whose speed labels disagree."""


class DatasetError(TrainerError):
    """A dataset that cannot be built from the given records and configuration."""


class SplitError(TrainerError):
    """A train/validation split that cannot be made."""


class ModelError(TrainerError):
    """An architecture that cannot be built for the requested input."""


class RunError(TrainerError):
    """A run folder that cannot be written, or a model that breaks the artifact contract."""


class EvaluationError(TrainerError):
    """Runs and data that cannot be evaluated together."""
