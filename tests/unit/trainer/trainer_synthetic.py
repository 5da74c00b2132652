"""Trainer test data: the donkeycar-written fixture tub and synthetic recordings that label themselves."""

from __future__ import annotations

import cv2
import numpy as np

from tests.fixture_paths import DONKEY_TUB_V2
from trainer.sources import MemoryRecord, RecordSet, from_records

FIXTURE_TUB = DONKEY_TUB_V2  # written by donkeycar 5.3 (tests/fixtures/README.md)


def jpeg_of_value(value: int, shape: tuple[int, int] = (16, 16)) -> bytes:
    """A flat grey JPEG of `value` (decodes back to value within +-1)."""
    img = np.full((*shape, 3), value % 256, dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert ok
    return buf.tobytes()


def self_labelled(
    n: int,
    *,
    deleted: tuple[int, ...] = (),
    segment_breaks: tuple[int, ...] = (),
    seq_gaps: tuple[int, ...] = (),
    shape: tuple[int, int] = (16, 16),
    source_id: str = "synthetic",
) -> RecordSet:
    """n records whose steering label is index/1000 and whose pixels are index % 256.

    segment_breaks: indexes that start a new segment; seq_gaps: indexes whose seq jumps by 2
    (a dropped frame).
    """
    records = []
    segment, seq = 0, 0
    for i in range(n):
        if i in segment_breaks:
            segment, seq = segment + 1, 0
        seq += 2 if i in seq_gaps else 1
        records.append(
            MemoryRecord(
                f"seg{segment}", seq, 0.05 * i, i / 1000.0, 0.3, i in deleted, jpeg_of_value(i, shape)
            )
        )
    return from_records(source_id, records)
