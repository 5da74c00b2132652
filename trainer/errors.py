"""The trainer's exceptions, one tree so callers can catch exactly what they can handle.

Errors::

    TrainerError
    ├── TubError            a Donkey tub that is missing, corrupt or partial
    ├── SourceError         a recording that cannot be opened as training data
    ├── DatasetError        a dataset that cannot be built (no samples, bad crop, unknown frames, ...)
    ├── SplitError          a split that cannot be made (too few samples for the folds, bad fraction, ...)
    ├── ModelError          an architecture that cannot be built for the given input shape
    ├── ArtifactError       a run folder or card.json that does not satisfy the model artifact contract
    └── EvaluationError     runs or data that cannot be evaluated together
"""

from __future__ import annotations


class TrainerError(Exception):
    """Base of every trainer error."""


class TubError(TrainerError):
    """A Donkey Car tub v2 folder that is missing, corrupt or partial."""


class SourceError(TrainerError):
    """A recording (session or tub) that cannot be opened as training data."""


class DatasetError(TrainerError):
    """A dataset that cannot be built from the given records and configuration."""


class SplitError(TrainerError):
    """A train/validation split that cannot be made."""


class ModelError(TrainerError):
    """An architecture that cannot be built for the requested input."""


class ArtifactError(TrainerError):
    """A run folder or card.json that breaks the model artifact contract."""


class EvaluationError(TrainerError):
    """Runs and data that cannot be evaluated together."""
