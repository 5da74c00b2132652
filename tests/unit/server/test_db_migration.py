"""A database made by an older drivelab opens: the columns added since are created on start-up."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import sqlalchemy as sa

from server.db import Database, SessionRow, add_missing_columns, encode_tags

# The sessions table as drivelab made it before session metadata (name, notes, tags, speed label, the
# teacher speed, pipelined and track) came.
OLD_SESSIONS = """
CREATE TABLE sessions (
    id VARCHAR(64) NOT NULL, car_id VARCHAR(64) NOT NULL, status VARCHAR(16) NOT NULL,
    source VARCHAR(16) NOT NULL, mode VARCHAR(32), model_id VARCHAR(128), throttle FLOAT,
    artificial_delay_ms FLOAT, frame_count INTEGER NOT NULL, first_capture_time FLOAT,
    last_capture_time FLOAT, started_at FLOAT NOT NULL, stopped_at FLOAT, deleted_at FLOAT,
    path VARCHAR(1024) NOT NULL, PRIMARY KEY (id)
)
"""


def test_an_old_sessions_table_gains_the_metadata_columns_and_keeps_its_rows(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    with sqlite3.connect(path) as conn:
        conn.execute(OLD_SESSIONS)
        conn.execute(
            "INSERT INTO sessions VALUES ('s1', 'sim-1', 'stopped', 'live', 'teacher', NULL, 0.3, 0.0, 12, "
            "1.0, 2.0, 1.7e9, 1.7e9, NULL, '/data/s1')"
        )
    db = Database(f"sqlite:///{path}")
    try:
        columns = {c["name"] for c in sa.inspect(db.engine).get_columns("sessions")}
        assert {"name", "notes", "tags", "speed_label", "teacher_speed_m_s", "pipelined", "track"} <= columns
        row = db.get_session("s1")
        assert row is not None and row.frame_count == 12 and row.mode == "teacher"
        assert (row.name, row.notes, row.tag_list, row.speed_label, row.pipelined) == (
            None,
            "",
            [],
            None,
            None,
        )
        assert db.list_sessions(tags=["slow"]) == []
        db.update_session("s1", tags=encode_tags(["slow"]), speed_label="slow")
        assert [r.id for r in db.list_sessions(tags=["slow"], speed_label="slow")] == ["s1"]
        db.add_session(
            SessionRow(id="s2", car_id="c", status="stopped", source="live", started_at=1.0, path="/p")
        )
        assert {r.id for r in db.list_sessions()} == {"s1", "s2"}
        assert add_missing_columns(db.engine) == []  # idempotent: the next start adds nothing
    finally:
        db.close()
    Database(f"sqlite:///{path}").close()  # and opens again
