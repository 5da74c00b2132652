"""drivelab.viz.layout: what it logs reads back (Rerun's own reader) as the frames and events it was given."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import rerun as rr

from drivelab.core.events import Event, EventKind, EventSource, StoredEvent
from drivelab.core.recording import StoredFrame
from drivelab.core.wire import FrameHeader
from drivelab.viz import layout
from drivelab.viz.layout import ENTITY, FRAME_SERIES, TIMELINES
from tests.rrd_helpers import read_rrd, rrd_verify

JPEG = b"\xff\xd8\xff\xe0" + b"x" * 40


def _headers(n: int) -> list[FrameHeader]:
    return [
        FrameHeader(
            seq=10 + i,
            capture_time=5.0 + 0.05 * i,
            steering=round(-0.5 + 0.1 * i, 3),
            throttle=0.3,
            pilot_steering=None if i % 2 else 0.01 * i,
            label=0.02 * i,
            mode="teacher",
            compute_ms=1.5 + i,
            latency_ms=30.0 + i,
            speed=1.2,
        )
        for i in range(n)
    ]


def test_entity_paths_carry_no_car_name_and_escape_model_ids() -> None:
    assert ENTITY.steering_label == "steering/label"
    assert ENTITY.compute_ms == "latency/compute_ms"
    assert TIMELINES.frame == "frame" and TIMELINES.capture_time == "capture_time"
    assert ENTITY.replay_prediction("m1") == "replay/m1/prediction"
    assert ENTITY.replay_label_shift(100) == "replay/label_shift_100"
    # a model id with path characters stays one entity-path component
    assert ENTITY.replay_running_mae("a/b:c").count("/") == 3


@pytest.mark.parametrize("columnar", [False, True])
def test_frames_and_events_read_back(tmp_path: Path, columnar: bool) -> None:
    out = tmp_path / "t.rrd"
    rec = layout.new_recording(layout.APPLICATION_ID, "rec-1")
    rec.save(out, default_blueprint=layout.blueprint())
    headers = _headers(6)
    deleted = [i in (2, 3) for i in range(6)]
    if columnar:
        layout.log_frames(rec, headers, [JPEG] * 6, deleted=deleted)
    else:
        for h, d in zip(headers, deleted, strict=True):
            layout.log_frame(rec, h, JPEG, deleted=d)
    layout.log_event(rec, Event(kind=EventKind.LAP, source=EventSource.SIM, seq=13, lap=1, lap_time_s=12.25))
    layout.log_event(
        rec, Event(kind=EventKind.INFRACTION, source=EventSource.DETECTOR, detail="wall"), frame=14
    )
    stored = StoredEvent(
        kind=EventKind.MODE, source=EventSource.OPERATOR, data={"mode": "pilot"}, wall_time=1e9
    )
    layout.log_event(rec, stored)
    with pytest.raises(ValueError, match="no frame"):
        layout.log_event(rec, Event(kind=EventKind.NOTE, source=EventSource.OPERATOR))
    rec.disconnect()

    assert rrd_verify(out).returncode == 0
    got = read_rrd(out)
    assert (got.application_id, got.recording_id, got.blueprints) == ("drivelab", "rec-1", 1)
    for s in FRAME_SERIES:
        want = [(h.seq, float(getattr(h, s.field))) for h in headers if getattr(h, s.field) is not None]
        assert got.series(s.entity) == want, s.entity  # float64 both ways: exact
        assert got.static[s.entity]["SeriesLines:names"] == [s.name]
    assert got.series(ENTITY.deleted) == [(10 + i, 1.0 if deleted[i] else 0.0) for i in range(6)]
    camera = got.temporal[ENTITY.camera]
    assert [r.times["frame"] for r in camera] == [h.seq for h in headers]
    assert bytes(camera[0].values["EncodedImage:blob"][0]) == JPEG
    assert camera[1].times["capture_time"] == pytest.approx(5.05)

    # chunks of different timelines may come in any order: find each line by its kind
    texts = {r.values["TextLog:text"][0].split()[0]: r for r in got.texts()}
    lap, infraction, mode = texts["lap"], texts["infraction"], texts["mode"]
    assert len(texts) == 3
    assert lap.times["frame"] == 13 and "lap 1 12.250 s" in lap.values["TextLog:text"][0]
    assert infraction.times["frame"] == 14 and infraction.values["TextLog:level"] == ["WARN"]
    assert "frame" not in mode.times and mode.times["wall_time"] == pytest.approx(1e9)
    assert "mode=pilot" in mode.values["TextLog:text"][0]
    assert got.series(ENTITY.lap_time) == [(13, 12.25)]


def test_stored_frames_are_on_the_wall_time_timeline(tmp_path: Path) -> None:
    out = tmp_path / "w.rrd"
    rec = layout.new_recording(layout.APPLICATION_ID, "rec-2")
    rec.save(out)
    h = _headers(1)[0]
    layout.log_frame(rec, StoredFrame(**h.model_dump(), segment="boot", wall_time=1.7e9), None)
    rec.disconnect()
    got = read_rrd(out)
    assert ENTITY.camera not in got.temporal  # no JPEG given: no image
    (row,) = got.temporal[ENTITY.steering_applied]
    assert row.times == {"frame": 10, "capture_time": pytest.approx(5.0), "wall_time": pytest.approx(1.7e9)}


def test_a_batch_with_gaps_reads_back_frame_by_frame(tmp_path: Path) -> None:
    """log_frames of frames without a JPEG (None or empty), with series missing, with wall times: every row on
    its own frame; a capture time past the duration timeline's range takes its batch off that timeline."""
    out = tmp_path / "g.rrd"
    rec = layout.new_recording(layout.APPLICATION_ID, "rec-3")
    rec.save(out)
    headers = [
        StoredFrame(**h.model_dump(), segment="b", wall_time=1.7e9 + i) for i, h in enumerate(_headers(5))
    ]
    layout.log_frames(rec, headers, [JPEG, None, b"", JPEG + b"3", JPEG + b"4"])
    late = _headers(1)[0].model_copy(update={"seq": 99, "capture_time": 1e11})  # ~3,170 years of car clock
    layout.log_frames(rec, [headers[0].model_copy(update={"seq": 98}), late])
    rec.disconnect()

    assert rrd_verify(out).returncode == 0
    got = read_rrd(out)
    camera = got.temporal[ENTITY.camera]
    assert [(r.times["frame"], bytes(r.values["EncodedImage:blob"][0])) for r in camera] == [
        (10, JPEG),
        (13, JPEG + b"3"),
        (14, JPEG + b"4"),
    ]
    assert all(r.values["EncodedImage:media_type"] == ["image/jpeg"] for r in camera)
    assert camera[1].times == {
        "frame": 13,
        "capture_time": pytest.approx(5.15),
        "wall_time": pytest.approx(1.7e9 + 3),
    }
    assert got.series(ENTITY.steering_pilot) == [(10, 0.0), (12, 0.02), (14, 0.04), (98, 0.0), (99, 0.0)]
    rows = {r.times["frame"]: r.times for r in got.temporal[ENTITY.steering_applied]}
    assert sorted(rows) == [10, 11, 12, 13, 14, 98, 99]
    assert rows[11]["wall_time"] == pytest.approx(1.7e9 + 1)
    assert rows[98] == {"frame": 98} and rows[99] == {"frame": 99}  # neither timeline fits the whole batch
    with pytest.raises(ValueError, match="2 JPEGs for 5 frames"):
        layout.log_frames(rec, headers, [JPEG, JPEG])


def test_frames_one_at_a_time_read_back_as_the_batch(tmp_path: Path) -> None:
    """The live path (one frame, no deletion mark: log_frame's own branch) logs what log_frames logs of the
    whole batch, row for row; a capture time past the duration timeline's range leaves that frame off it."""
    headers: list[FrameHeader] = [
        StoredFrame(**h.model_dump(), segment="b", wall_time=1.7e9 + i) for i, h in enumerate(_headers(3))
    ]
    headers += _headers(5)[3:]  # live headers: no wall time
    jpegs = [JPEG, None, b"", JPEG + b"3", JPEG + b"4"]

    def logged(name: str, log: Callable[[rr.RecordingStream], None]) -> dict[str, list[tuple[object, ...]]]:
        out = tmp_path / f"{name}.rrd"
        rec = layout.new_recording(layout.APPLICATION_ID, name)
        rec.save(out)
        log(rec)
        rec.disconnect()
        rows = read_rrd(out).temporal
        return {e: sorted((sorted(r.times.items()), sorted(r.values.items())) for r in rows[e]) for e in rows}

    def one_by_one(rec: rr.RecordingStream) -> None:
        for h, j in zip(headers, jpegs, strict=True):
            layout.log_frame(rec, h, j)

    def batches(rec: rr.RecordingStream) -> None:  # stored frames and live ones: their timelines differ
        layout.log_frames(rec, headers[:3], jpegs[:3])
        layout.log_frames(rec, headers[3:], jpegs[3:])

    single, batched = logged("single", one_by_one), logged("batched", batches)
    assert single == batched
    assert sorted(single) == sorted(
        [ENTITY.camera, *(s.entity for s in FRAME_SERIES if s.field != "pilot_throttle")]
    )
    late = _headers(1)[0].model_copy(update={"capture_time": 1e11})
    got = logged("late", lambda rec: layout.log_frame(rec, late, JPEG))
    assert [times for times, _ in got[ENTITY.camera]] == [[("frame", 10)]]


def test_markdown_table_escapes_cells() -> None:
    text = layout.markdown_table([{"a": "x|y", "b": 1.5}, {"a": None}], ["a", "b"])
    assert text.splitlines() == ["| a | b |", "|---|---|", "| x\\|y | 1.500 |", "|  |  |"]
