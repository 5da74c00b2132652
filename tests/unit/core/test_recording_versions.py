"""Sessions written by older formats still open: the first landing's format 1 (a kept fixture), upgrades."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from drivelab.core import recording as rec
from drivelab.core.events import EventKind
from drivelab.core.wire import FrameHeader
from tests.fixture_paths import RECORDING_V1, RECORDING_V2


def _copy_v1(tmp_path: Path) -> Path:
    path = tmp_path / "v1"
    shutil.copytree(RECORDING_V1, path)
    return path


def test_a_format_1_session_reads_as_it_was_written(tmp_path: Path) -> None:
    path = _copy_v1(tmp_path)
    with rec.SessionReader(path) as r:
        assert r.meta.session_id == "s20261216-120000-v1v1v1" and r.meta.throttle == 0.3
        assert len(r) == 12 and r.deleted == {2, 3, 9} and r.events() == []
        f = r[5]
        assert (f.segment, f.seq, f.mode) == ("a1b2c3d4e5f60718", 105, "teacher")
        assert (f.steering, f.label, f.pilot_steering, f.latency_ms) == (-0.2, -0.15, -0.2, None)
        assert f.pose == pytest.approx((1.3, 0.5, 0.05))
        assert r[3].pose is None and r[4].pilot_steering is None and r[0].type == "frame"
        assert [x.segment for x in r][7:9] == ["a1b2c3d4e5f60718", "0f1e2d3c4b5a6978"]
        assert r.jpeg(0)[:2] == b"\xff\xd8" and r.torn_bytes == 0
        cols = r.telemetry()
        assert cols["deleted"].nonzero()[0].tolist() == [2, 3, 9] and cols["seq"][8] == 0


def test_marks_on_a_format_1_session_start_from_its_deleted_json(tmp_path: Path) -> None:
    path = _copy_v1(tmp_path)
    assert rec.restore(path, [3]) == {2, 9}
    assert rec.mark_deleted(path, [0, 1]) == {0, 1, 2, 9}
    assert (path / rec.DELETED_FILE).exists()  # never rewritten: the events say what changed since
    with rec.SessionReader(path) as r:
        assert [e.kind for e in r.events()] == [EventKind.RESTORE, EventKind.DELETE]


def test_resuming_a_format_1_session_upgrades_it_in_place(tmp_path: Path) -> None:
    path = _copy_v1(tmp_path)
    with rec.SessionWriter.open(path) as w:
        assert w.count == 12 and w.last_seq("0f1e2d3c4b5a6978") == 3
        h = FrameHeader(seq=4, capture_time=51.0, steering=0.1, throttle=0.3, mode="teacher")
        assert w.append(h, b"\xff\xd8new", segment="0f1e2d3c4b5a6978", wall_time=1797422401.0) == 12
    assert rec.read_meta(path).to_json()["format_version"] == rec.FORMAT_VERSION
    with rec.SessionReader(path) as r:
        assert len(r) == 13 and r.deleted == {2, 3, 9} and r[12].seq == 4 and r[11].seq == 3


def test_a_session_from_a_newer_format_is_refused_clearly(tmp_path: Path) -> None:
    path = _copy_v1(tmp_path)
    meta = (path / rec.META_FILE).read_text().replace('"format_version": 1', '"format_version": 99')
    (path / rec.META_FILE).write_text(meta)
    with pytest.raises(rec.RecordingError, match="reads formats 1 to"):
        rec.SessionReader(path)


def test_a_format_2_session_reads_with_its_events_and_marks(tmp_path: Path) -> None:
    with rec.SessionReader(RECORDING_V2) as r:
        assert len(r) == 6 and r.deleted == {1}
        assert [f.seq for f in r] == [1, 2, 3, 4, 5, 6] and r[4].label == pytest.approx(0.45)
        lap, delete = r.events()
        assert (lap.kind, lap.source, lap.eseq, lap.lap, lap.segment) == (
            "lap",
            "sim",
            1,
            1,
            "b00700000000000b",
        )
        assert (delete.kind, delete.ranges, delete.segment) == ("delete", ((1, 2),), None)


def test_a_field_added_to_the_frame_header_is_stored_served_and_read_with_no_other_change(
    tmp_path: Path,
) -> None:
    # battery_v came with format 3: older sessions read it as unknown; new ones store it as the car sent it
    with rec.SessionReader(RECORDING_V2) as r:
        assert r[0].battery_v is None and bool(np.isnan(r.telemetry()["battery_v"]).all())
    meta = rec.SessionMeta(session_id="s3", car_id="c", created_at=0.0, source="live")
    with rec.SessionWriter.create(tmp_path / "s3", meta) as w:
        h = FrameHeader(seq=1, capture_time=1.0, steering=0.0, throttle=0.2, mode="user", battery_v=7.9)
        w.append(h, b"\xff\xd8x", segment="b", wall_time=1.0)
    with rec.SessionReader(tmp_path / "s3") as r:
        assert r[0].battery_v == 7.9 and r.telemetry()["battery_v"].tolist() == [7.9]
        assert r.meta.to_json()["format_version"] == rec.FORMAT_VERSION >= 3


def test_session_json_before_format_4_reads_its_notes_object_as_provenance(tmp_path: Path) -> None:
    # format 4 added the operator's metadata; the older "notes" object held machine facts (tub, repair)
    with rec.SessionReader(RECORDING_V2) as r:
        m = r.meta
        assert (m.name, m.notes, m.tags, m.speed_label, m.provenance) == (None, "", (), None, {})
        assert (m.teacher_speed_m_s, m.pipelined, m.track) == (None, None, None)
    path = _copy_v1(tmp_path)
    raw = (path / rec.META_FILE).read_text().replace('"notes": {}', '"notes": {"tub": {"path": "/t"}}')
    (path / rec.META_FILE).write_text(raw.replace('"format_version": 1', '"format_version": 3'))
    assert rec.read_meta(path).provenance == {"tub": {"path": "/t"}} and rec.read_meta(path).notes == ""
    with rec.SessionWriter.open(path):  # resuming upgrades session.json to the current format
        pass
    data = rec.read_meta(path).to_json()
    assert data["format_version"] == rec.FORMAT_VERSION == 5
    assert data["provenance"] == {"tub": {"path": "/t"}} and data["notes"] == "" and data["tags"] == []
