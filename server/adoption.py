"""Adoption: registering session folders that have no database row (a headless recording, a lost database).

A folder of <data dir>/sessions/ whose name is a session id and whose session.json names that id becomes a
`stopped` session row: the settings and the operator's metadata from session.json (`recorder.row_fields`),
the frame count and capture span from its frames, `stopped_at` from when its files were last written.
A folder that is not a valid session is reported (its name and why), never registered and never changed;
a `.rec-` folder is a headless recording still being written (or left by a killed one) and is reported as
such. Folders that already have a row are not looked at. Plain files are ignored.

The server adopts at start-up (before any car connects) and on `POST /api/sessions/adopt`; a record job's
session is registered by `register_session` when the job ends.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

from drivelab.core import recording as rec
from drivelab.core.errors import ConflictError, DrivelabError
from server.db import STOPPED, Database, SessionRow
from server.recorder import row_fields

log = logging.getLogger(__name__)

# drivelab/sim/record.py writes <sessions>/.rec-<id>/ and renames it to <id>/ when done (its STAGING_PREFIX;
# tests/unit/server/test_adoption.py checks that the two agree: the server never imports the simulator)
STAGING_PREFIX = ".rec-"
_SESSION_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,63}$")  # the wire's Ident


class AdoptionError(DrivelabError):
    """A folder that cannot be registered as a session; the message says why."""

    http_status = 422


class AlreadyRegistered(AdoptionError, ConflictError):
    """The folder's session already has a database row."""

    http_status = 409


@dataclass(frozen=True)
class AdoptProblem:
    """A folder left unregistered, and why."""

    folder: str
    detail: str


@dataclass
class AdoptReport:
    """What one adoption pass did: the sessions registered, the folders it could not register."""

    adopted: list[SessionRow] = field(default_factory=list)
    problems: list[AdoptProblem] = field(default_factory=list)


def recorded_span(reader: rec.SessionReader) -> float:
    """Capture-clock seconds recorded, summed over the car boots (segments) of a session."""
    cols = reader.telemetry()
    total, start, prev, seg = 0.0, None, None, None
    for t, s in zip(cols["capture_time"], cols["segment"], strict=True):
        if start is None or s != seg or t < prev:
            if start is not None and prev is not None:
                total += prev - start
            start, seg = float(t), s
        prev = float(t)
    if start is not None and prev is not None:
        total += prev - start
    return total


def session_row(path: Path) -> SessionRow:
    """The `stopped` row a valid session folder gets; AdoptionError saying what is wrong otherwise."""
    if not _SESSION_ID.match(path.name):
        raise AdoptionError(f"{path.name!r} is not a session id (1-64 letters, digits, '_', '.', ':', '-')")
    try:
        meta = rec.read_meta(path)
    except rec.RecordingError as exc:
        raise AdoptionError(str(exc)) from None
    if meta.session_id != path.name:
        raise AdoptionError(f"session.json names session {meta.session_id!r}, the folder is {path.name!r}")
    if not _SESSION_ID.match(meta.car_id):
        raise AdoptionError(f"session.json names car {meta.car_id!r}, which is not a car id")
    try:
        with rec.SessionReader(path) as reader:
            n = len(reader)
            first = float(reader.header(0)["capture_time"]) if n else None
            last = float(reader.header(-1)["capture_time"]) if n else None
            if last is not None and n >= 2:
                first = last - recorded_span(reader)  # as the recorder keeps it: the boots' spans summed
            damaged = reader.damaged_bytes + reader.torn_bytes
    except (rec.RecordingError, OSError, KeyError, TypeError, ValueError) as exc:
        raise AdoptionError(f"its frames cannot be read: {exc}") from None
    if damaged:
        log.warning(
            "session %s: %d damaged or torn bytes skipped (`drivelab check`)", meta.session_id, damaged
        )
    written = max((p.stat().st_mtime for p in path.iterdir() if p.is_file()), default=meta.created_at)
    return SessionRow(
        id=meta.session_id,
        car_id=meta.car_id,
        status=STOPPED,
        source=meta.source,
        **row_fields(meta),
        frame_count=n,
        first_capture_time=first,
        last_capture_time=last,
        started_at=meta.created_at,
        stopped_at=max(written, meta.created_at),
        path=str(path),
    )


def car_of(path: Path) -> str | None:
    """The car id the folder's session.json names; None when it cannot be read (session_row says why)."""
    try:
        return rec.read_meta(path).car_id
    except rec.RecordingError:
        return None


def register_session(db: Database, path: Path) -> SessionRow:
    """Register one session folder; AlreadyRegistered when its id has a row, AdoptionError when invalid."""
    row = session_row(path)
    with db.session() as s:
        if s.get(SessionRow, row.id) is not None:
            raise AlreadyRegistered(f"session {row.id} is registered already")
        s.add(row)
    log.info("session %s registered from %s (%d frames)", row.id, path, row.frame_count)
    return row


def unregistered(db: Database, sessions_dir: Path) -> tuple[list[Path], list[AdoptProblem]]:
    """Session folders with no row (sorted by name), and the `.rec-` folders (reported: unfinished)."""
    if not sessions_dir.is_dir():
        return [], []
    known = {row.id: row for row in db.list_sessions(include_deleted=True)}
    folders, problems = [], []
    for p in sorted(sessions_dir.iterdir()):
        if p.is_symlink():  # marks and events would be written wherever it points
            problems.append(AdoptProblem(p.name, "a symbolic link: move the session folder here instead"))
            continue
        if not p.is_dir():
            continue
        links = sorted(f.name for f in p.iterdir() if f.is_symlink())
        if links:  # the same inside: a linked events.dlrec would take marks outside the data folder
            problems.append(
                AdoptProblem(p.name, f"holds symbolic links ({', '.join(links)}): copy the files in")
            )
            continue
        row = known.get(p.name)
        if row is not None:
            if Path(row.path).resolve() != p.resolve():  # another folder of that id is the registered one
                problems.append(
                    AdoptProblem(
                        p.name,
                        f"session id {p.name} is taken by a {row.status} session at {row.path}: rename this "
                        "folder (and its session_id in session.json), or purge the trash first",
                    )
                )
            continue
        if p.name.startswith(STAGING_PREFIX):
            problems.append(
                AdoptProblem(
                    p.name,
                    "an unfinished headless recording: still being written, or left by a killed "
                    "`drivelab sim record` (`drivelab check` reads what it holds)",
                )
            )
        else:
            folders.append(p)
    return folders, problems


def adopt_all(db: Database, sessions_dir: Path) -> AdoptReport:
    """Register every unregistered session folder; the others are reported (used at start-up)."""
    folders, problems = unregistered(db, sessions_dir)
    report = AdoptReport(problems=problems)
    for path in folders:
        try:
            report.adopted.append(register_session(db, path))
        except AlreadyRegistered:
            continue  # registered meanwhile: nothing to do
        except AdoptionError as exc:
            report.problems.append(AdoptProblem(path.name, str(exc)))
        except Exception as exc:  # whatever a hostile folder holds, it must not stop the server starting
            log.exception("sessions/%s: could not be adopted", path.name)
            report.problems.append(
                AdoptProblem(path.name, f"could not be adopted: {type(exc).__name__}: {exc}")
            )
    return report


def log_report(report: AdoptReport) -> None:
    for row in report.adopted:
        log.info("adopted session %s (%d frames) from %s", row.id, row.frame_count, row.path)
    for problem in report.problems:
        log.warning("sessions/%s is not registered: %s", problem.folder, problem.detail)
