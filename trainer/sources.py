"""Where training records come from: recorded sessions, Donkey tubs, or records built in memory.

Every source becomes a `RecordSet`: telemetry columns (segment, seq, capture time, steering label,
throttle, deleted mark) plus lazy access to each frame's JPEG. Datasets are built on RecordSets only,
so they never parse a file format themselves (sessions go through `drivelab.core.recording`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from trainer.errors import SourceError, TubError

SourceKind = Literal["session", "tub", "memory"]
LabelField = Literal["steering", "label"]


@dataclass(frozen=True)
class MemoryRecord:
    """One record for an in-memory RecordSet (synthetic and test data)."""

    segment: str
    seq: int
    capture_time: float
    steering: float
    throttle: float
    deleted: bool
    jpeg: bytes


@dataclass
class RecordSet:
    """Telemetry columns of one recording (n records, deleted ones included) and its JPEGs by index."""

    source_id: str
    kind: SourceKind
    path: str | None
    segment: np.ndarray  # (n,) object: segment name of each record
    seq: np.ndarray  # (n,) int64
    capture_time: np.ndarray  # (n,) float64, seconds
    steering: np.ndarray  # (n,) float64: the label column the dataset trains on
    throttle: np.ndarray  # (n,) float64
    deleted: np.ndarray  # (n,) bool
    read_jpeg: Callable[[int], bytes]
    label_field: LabelField = "steering"
    _close: Callable[[], None] = field(default=lambda: None, repr=False)

    def __len__(self) -> int:
        return len(self.seq)

    def jpeg(self, i: int) -> bytes:
        """JPEG bytes of record i."""
        return self.read_jpeg(i)

    def close(self) -> None:
        """Release files held for JPEG access; safe to call twice."""
        self._close()
        self._close = lambda: None

    def __enter__(self) -> RecordSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> dict[str, Any]:
        """What a model card records about this source."""
        return {
            "id": self.source_id,
            "kind": self.kind,
            "path": self.path,
            "records": len(self),
            "deleted": int(self.deleted.sum()),
            "segments": list(dict.fromkeys(str(s) for s in self.segment)),
            "label_field": self.label_field,
        }


def from_records(source_id: str, records: Sequence[MemoryRecord]) -> RecordSet:
    """A RecordSet over records held in memory."""
    jpegs = [r.jpeg for r in records]
    return RecordSet(
        source_id=source_id,
        kind="memory",
        path=None,
        segment=np.array([r.segment for r in records], dtype=object),
        seq=np.array([r.seq for r in records], dtype=np.int64),
        capture_time=np.array([r.capture_time for r in records], dtype=np.float64),
        steering=np.array([r.steering for r in records], dtype=np.float64),
        throttle=np.array([r.throttle for r in records], dtype=np.float64),
        deleted=np.array([r.deleted for r in records], dtype=bool),
        read_jpeg=jpegs.__getitem__,
    )


def open_tub(path: str | Path) -> RecordSet:
    """A Donkey tub v2 folder as a RecordSet (user/angle is the label); raises SourceError."""
    from trainer.tub import ANGLE_KEY, THROTTLE_KEY, read_tub

    try:
        tub = read_tub(path)
    except TubError as exc:
        raise SourceError(str(exc)) from exc
    recs = tub.records
    return RecordSet(
        source_id=f"tub:{Path(path).resolve().name}",
        kind="tub",
        path=str(Path(path).resolve()),
        segment=np.array([r.session_id for r in recs], dtype=object),
        seq=np.array([r.index for r in recs], dtype=np.int64),
        capture_time=np.array([r.timestamp_ms / 1000.0 for r in recs], dtype=np.float64),
        steering=np.array([r.values[ANGLE_KEY] for r in recs], dtype=np.float64),
        throttle=np.array([r.values[THROTTLE_KEY] for r in recs], dtype=np.float64),
        deleted=np.array([r.index in tub.deleted for r in recs], dtype=bool),
        read_jpeg=lambda i: tub.jpeg(recs[i]),
    )


def open_session(path: str | Path, label_field: LabelField = "steering") -> RecordSet:
    """A recorded session as a RecordSet; `label_field` picks the applied steering or the teacher label."""
    from drivelab.core.recording import RecordingError, SessionReader

    try:
        reader = SessionReader(path)
        cols = reader.telemetry()
    except RecordingError as exc:
        raise SourceError(f"{path}: {exc}") from exc
    labels = cols[label_field]
    usable = ~cols["deleted"]

    def read_jpeg(i: int) -> bytes:
        try:
            return reader.jpeg(i)
        except (RecordingError, OSError) as exc:  # a damaged record: a trainer error naming the frame
            raise SourceError(f"{path}: frame {i}: {exc}") from exc

    if np.isnan(labels[usable]).any():
        reader.close()
        raise SourceError(f"{path}: some kept frames have no {label_field!r}; pick another label field")
    return RecordSet(
        source_id=f"session:{reader.meta.session_id}",
        kind="session",
        path=str(Path(path).resolve()),
        segment=cols["segment"],
        seq=cols["seq"],
        capture_time=cols["capture_time"],
        steering=np.nan_to_num(labels),
        throttle=cols["throttle"],
        deleted=cols["deleted"],
        read_jpeg=read_jpeg,
        label_field=label_field,
        _close=reader.close,
    )


def open_source(path: str | Path, label_field: LabelField = "steering") -> RecordSet:
    """Open a session folder or a Donkey tub folder, whichever `path` holds."""
    p = Path(path)
    if (p / "manifest.json").is_file():
        if label_field != "steering":
            raise SourceError(f"{p}: a Donkey tub has only user/angle, so label_field must be 'steering'")
        return open_tub(p)
    if (p / "session.json").is_file():
        return open_session(p, label_field)
    raise SourceError(f"{p}: neither a recorded session (session.json) nor a Donkey tub (manifest.json)")
