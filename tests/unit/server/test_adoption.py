"""Adopting a session folder: the row it gets (server.adoption.session_row)."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivelab.core import recording as rec
from drivelab.core.wire import FrameHeader
from server.adoption import session_row

JPEG = b"\xff\xd8" + bytes(50) + b"\xff\xd9"


def _write(path: Path, frames: list[tuple[str, float]]) -> None:
    meta = rec.SessionMeta(session_id=path.name, car_id="car-1", created_at=1.7e9, source="sim")
    with rec.SessionWriter.create(path, meta) as w:
        seqs: dict[str, int] = {}
        for segment, t in frames:
            seqs[segment] = seqs.get(segment, 0) + 1
            h = FrameHeader(seq=seqs[segment], capture_time=t, steering=0.0, throttle=0.0, mode="user")
            w.append(h, JPEG, segment=segment, wall_time=1.7e9 + t)
        w.sync()


def test_an_adopted_session_of_two_boots_has_their_spans_summed(tmp_path: Path) -> None:
    path = tmp_path / "s-two-boots"
    _write(path, [("b1", 100.0 + 0.05 * i) for i in range(21)] + [("b2", 3.0 + 0.05 * i) for i in range(11)])
    row = session_row(path)
    assert row.frame_count == 32
    assert row.duration_s == pytest.approx(1.0 + 0.5)


def test_an_adopted_session_of_one_boot_spans_its_capture_times(tmp_path: Path) -> None:
    path = tmp_path / "s-one-boot"
    _write(path, [("b1", 7.0 + 0.05 * i) for i in range(41)])
    row = session_row(path)
    assert row.duration_s == pytest.approx(2.0)


def test_symlinks_and_folders_of_a_taken_id_are_reported_not_adopted(tmp_path: Path) -> None:
    from server.adoption import unregistered
    from server.db import DELETED, Database

    sessions, trash = tmp_path / "sessions", tmp_path / "trash"
    sessions.mkdir()
    outside = tmp_path / "elsewhere" / "s-link"
    _write(outside, [("b1", 1.0), ("b1", 1.05)])
    (sessions / "s-link").symlink_to(outside)
    _write(sessions / "s-taken", [("b1", 1.0), ("b1", 1.05)])
    _write(sessions / "s-new", [("b1", 1.0), ("b1", 1.05)])
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    row = session_row(sessions / "s-taken")
    row.status, row.path = DELETED, str(trash / "s-taken")  # the registered s-taken is in the trash
    db.add_session(row)
    folders, problems = unregistered(db, sessions)
    assert [p.name for p in folders] == ["s-new"]
    why = {p.folder: p.detail for p in problems}
    assert "symbolic link" in why["s-link"]
    assert "taken by a deleted session" in why["s-taken"]
    db.close()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mode", {"x": 1}),
        ("model_id", [1, 2]),
        ("track", "t" * 5000),
        ("throttle", "nan"),
        ("throttle", "0.3"),
        ("created_at", True),
        ("car_id", 7),
        ("created_at", None),
        ("throttle", 12345),
        ("artificial_delay_ms", -5),
        ("teacher_speed_m_s", 1e308),
        ("format_version", True),
        ("provenance", [["a", 1]]),
        ("deep", "NESTED"),
    ],
)
def test_a_hostile_session_json_is_reported_and_the_others_adopted(
    field: str, value: object, tmp_path: Path
) -> None:
    """A folder whose session.json holds a dict for its mode (or a 200k-deep array) used to stop the server
    at start-up (sqlite could not bind the dict; RecursionError)."""
    import json

    from server.adoption import adopt_all
    from server.db import Database

    sessions = tmp_path / "sessions"
    _write(sessions / "s-bad", [("b1", 1.0), ("b1", 1.05)])
    _write(sessions / "s-good", [("b1", 1.0), ("b1", 1.05)])
    meta_path = sessions / "s-bad" / rec.META_FILE
    if value == "NESTED":
        text = meta_path.read_text().rstrip().rstrip("}") + ', "deep": ' + "[" * 200_000 + "]" * 200_000 + "}"
        meta_path.write_text(text)
    else:
        meta = json.loads(meta_path.read_text())
        meta[field] = value
        meta_path.write_text(json.dumps(meta))
    with pytest.raises(rec.RecordingError):
        rec.read_meta(sessions / "s-bad")
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    report = adopt_all(db, sessions)
    assert [r.id for r in report.adopted] == ["s-good"]
    assert [p.folder for p in report.problems] == ["s-bad"]
    db.close()


def test_a_folder_holding_a_symlink_is_reported_and_a_clock_step_back_is_not_a_negative_duration(
    tmp_path: Path,
) -> None:
    from server.adoption import unregistered
    from server.db import Database

    sessions = tmp_path / "sessions"
    _write(sessions / "s-evlink", [("b1", 1.0), ("b1", 1.05)])
    outside = tmp_path / "outside.dlrec"
    (sessions / "s-evlink" / rec.EVENTS_FILE).rename(outside)
    (sessions / "s-evlink" / rec.EVENTS_FILE).symlink_to(outside)
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    folders, problems = unregistered(db, sessions)
    assert folders == [] and "symbolic links (events.dlrec)" in problems[0].detail
    db.close()
    # one boot whose clock stepped back (101..110, then 51..55): 9 s + 4 s, as the recorder counts it
    path = tmp_path / "s-step"
    _write(path, [("b1", 101.0 + i) for i in range(10)] + [("b1", 51.0 + i) for i in range(5)])
    assert session_row(path).duration_s == pytest.approx(13.0)
