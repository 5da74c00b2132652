"""Recordings that heal: a damaged record in the middle of a file costs that record only, never the rest.

The reader resyncs past a damaged record to the next valid one (magic + lengths + CRC) and reports what it
skipped; `SessionWriter.open` cuts only a torn tail (no valid record after it) and appends after the last
valid record; `drivelab check` reports a session's health and `drivelab repair` writes a clean copy.
"""

from __future__ import annotations

import hashlib
import json
import random
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from drivelab.cli import main as drivelab
from drivelab.core import recording as rec
from drivelab.core.events import Event, EventKind, EventSource
from drivelab.core.recording import Damage, RecordingError, SessionMeta, SessionReader, SessionWriter
from drivelab.core.wire import FrameHeader
from tests.fixture_paths import RECORDING_V1

DATA = "frames-00000.dlrec"
EVENTS = rec.EVENTS_FILE
SEG = "boot-a"
PREFIX = rec.RECORD_PREFIX.size


def _meta() -> SessionMeta:
    return SessionMeta(session_id="heal", car_id="car-1", created_at=1.7e9, source="live")


def _jpeg(i: int, size: int = 400) -> bytes:
    """Distinct bytes per frame (a seeded stream), so a frame read back is known to be its own."""
    return b"\xff\xd8" + random.Random(i).randbytes(size) + b"\xff\xd9"


def _frame(w: SessionWriter, seq: int, *, jpeg: bytes | None = None, segment: str = SEG) -> int:
    header = FrameHeader(seq=seq, capture_time=seq * 0.05, steering=0.1, throttle=0.3, mode="user")
    return w.append(header, _jpeg(seq) if jpeg is None else jpeg, segment=segment, wall_time=1.7e9 + seq)


def _event(w: SessionWriter, eseq: int) -> None:
    ev = Event(kind=EventKind.LAP, source=EventSource.SIM, eseq=eseq, lap=eseq, detail=f"lap {eseq}")
    assert w.append_event(ev, wall_time=1.7e9 + eseq, segment=SEG)


def _session(path: Path, frames: int = 30, events: int = 12, jpeg_size: int = 400) -> Path:
    with SessionWriter.create(path, _meta()) as w:
        for i in range(frames):
            _frame(w, i, jpeg=_jpeg(i, jpeg_size))
            if i % 5 == 4:
                w.sync()
        for e in range(events):
            _event(w, e)
    return path


def _records(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every record of an undamaged file."""
    out, pos = [], 0
    while pos < len(data):
        _, hl, jl, _ = rec.RECORD_PREFIX.unpack_from(data, pos)
        out.append((pos, PREFIX + hl + jl))
        pos += PREFIX + hl + jl
    return out


def _flip(path: Path, offset: int, mask: int = 0x01) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


def _frames(path: Path) -> list[tuple[dict[str, Any], bytes]]:
    with SessionReader(path) as r:
        return [(r.header(i), r.jpeg(i)) for i in range(len(r))]


def _events(path: Path) -> list[rec.StoredEvent]:
    with SessionReader(path) as r:
        return r.events()


def _digest(path: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.iterdir())}


# Where in a record a flip lands: the prefix's four fields, the JSON header, the JPEG payload.
WHERE = {"magic": 1, "header_len": 4, "jpeg_len": 9, "crc": 13, "header": PREFIX + 3, "payload": -5}


def _at(offset: int, length: int, where: str) -> int:
    k = WHERE[where]
    return offset + k if k >= 0 else offset + length + k


# ---- the reader --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("where", list(WHERE))
def test_a_mid_file_flip_in_a_frames_file_loses_only_that_record(tmp_path: Path, where: str) -> None:
    path = _session(tmp_path / "s")
    before = _frames(path)
    off, length = _records((path / DATA).read_bytes())[10]
    _flip(path / DATA, _at(off, length, where), 0x40)
    with SessionReader(path) as r:
        assert len(r) == 29
        assert r.damaged == [Damage(DATA, off, length)] and r.damaged_bytes == length
        assert r.torn == [] and r.torn_bytes == 0
        assert [f.seq for f in r] == [s for s in range(30) if s != 10]
    # every other record reads back byte for byte: the frames after the damage keep their data
    assert _frames(path) == before[:10] + before[11:]


@pytest.mark.parametrize("where", ["magic", "header_len", "crc", "header"])
def test_a_mid_file_flip_in_events_loses_only_that_event(tmp_path: Path, where: str) -> None:
    path = _session(tmp_path / "s")
    before = _events(path)
    off, length = _records((path / EVENTS).read_bytes())[4]
    _flip(path / EVENTS, _at(off, length, where), 0x20)
    with SessionReader(path) as r:
        assert r.events() == before[:4] + before[5:]
        assert r.damaged == [Damage(EVENTS, off, length)] and r.torn == []
        assert len(r) == 30


def test_damage_in_several_places_loses_each_damaged_record_only(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=40)
    before, events = _frames(path), _events(path)
    recs = _records((path / DATA).read_bytes())
    for k, where in ((3, "payload"), (17, "magic"), (18, "crc"), (31, "header_len")):  # 17 and 18 adjoin
        _flip(path / DATA, _at(*recs[k], where), 0x80)
        where_e = _records((path / EVENTS).read_bytes())[7]
    _flip(path / EVENTS, _at(*where_e, "header"))
    lost = {3, 17, 18, 31}
    with SessionReader(path) as r:
        assert [f.seq for f in r] == [s for s in range(40) if s not in lost]
        span = recs[17][1] + recs[18][1]
        assert r.damaged == [
            Damage(DATA, *recs[3]),
            Damage(DATA, recs[17][0], span),  # two records in a row: one region
            Damage(DATA, *recs[31]),
            Damage(EVENTS, *where_e),
        ]
        assert r.events() == events[:7] + events[8:]
    assert _frames(path) == [f for s, f in enumerate(before) if s not in lost]


def test_a_fake_magic_inside_a_payload_is_not_taken_for_a_record(tmp_path: Path) -> None:
    # JPEG bytes full of the record magic followed by plausible lengths: when the record around them is
    # damaged, the resync tries each and takes none (their CRCs fail); it lands on the next real record.
    fake = b"".join(rec.RECORD_MAGIC + (2).to_bytes(4, "little") + bytes(8) + b"{}" for _ in range(50))
    path = tmp_path / "s"
    with SessionWriter.create(path, _meta()) as w:
        for i in range(6):
            _frame(w, i, jpeg=b"\xff\xd8" + fake + b"\xff\xd9")
    off, length = _records((path / DATA).read_bytes())[2]
    _flip(path / DATA, off + 13)  # the CRC of record 2
    with SessionReader(path) as r:
        assert [f.seq for f in r] == [0, 1, 3, 4, 5] and r.damaged == [Damage(DATA, off, length)]


def test_a_torn_tail_is_still_a_torn_tail(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=10)
    size = (path / DATA).stat().st_size
    with open(path / DATA, "ab") as f:
        f.write(b"\0" * 4096)
    with SessionReader(path) as r:
        assert len(r) == 10 and r.damaged == [] and r.torn == [Damage(DATA, size, 4096)]
        assert r.torn_bytes == 4096


def test_a_record_still_being_written_is_a_torn_tail_not_damage(tmp_path: Path) -> None:
    # A reader racing the writer sees the file up to some size: a record cut there is a torn tail even if
    # the bytes after that size (written meanwhile) hold valid records; the scan never reads past the size.
    path = _session(tmp_path / "s", frames=10)
    recs = _records((path / DATA).read_bytes())
    cut = recs[6][0] + 20
    with open(path / DATA, "rb") as f:
        scan = rec._scan_file(f, size=cut)
    assert list(scan.offsets) == [o for o, _ in recs[:6]] and scan.damaged == [] and scan.end == recs[6][0]


def test_refresh_reports_damage_once_and_picks_up_frames_after_it(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=10)
    off, length = _records((path / DATA).read_bytes())[4]
    _flip(path / DATA, off + PREFIX + 1)
    with SessionReader(path) as r, SessionWriter.open(path) as w:
        assert len(r) == 9 and r.damaged == [Damage(DATA, off, length)]
        _frame(w, 10)
        w.sync()
        assert r.refresh() == 10 and r.damaged == [Damage(DATA, off, length)] and r[-1].seq == 10
        assert r.refresh() == 10 and len(r.damaged) == 1


def test_indexes_after_a_damaged_record_are_numbered_on_from_the_valid_ones(tmp_path: Path) -> None:
    # The documented caveat: an index is a position among valid records, so the frames after a damaged
    # record move down by one; a mark made now refers to the numbering the reader gives now.
    path = _session(tmp_path / "s", frames=10)
    _flip(path / DATA, _records((path / DATA).read_bytes())[3][0] + PREFIX + 2)
    assert rec.mark_deleted(path, [3]) == {3}
    with SessionReader(path) as r:
        assert r[3].seq == 4 and r.deleted == {3}


# ---- resuming ----------------------------------------------------------------------------------------------


def test_resume_after_a_mid_file_flip_keeps_every_later_record_and_appends_after_them(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=98, events=8)
    before, events = _frames(path), _events(path)
    recs = _records((path / DATA).read_bytes())
    size, esize = (path / DATA).stat().st_size, (path / EVENTS).stat().st_size
    _flip(path / DATA, recs[10][0] + PREFIX + 5)
    erecs = _records((path / EVENTS).read_bytes())
    _flip(path / EVENTS, erecs[2][0] + 1)
    with SessionWriter.open(path) as w:
        assert w.count == 97 and w.last_seq(SEG) == 97 and w.event_count == 7 and w.last_eseq(SEG) == 7
        assert (path / DATA).stat().st_size == size and (path / EVENTS).stat().st_size == esize  # nothing cut
        assert _frame(w, 98) == 97
        _event(w, 8)
    with SessionReader(path) as r:
        assert [f.seq for f in r] == [s for s in range(99) if s != 10]
        assert r.damaged == [Damage(DATA, *recs[10]), Damage(EVENTS, *erecs[2])] and r.torn == []
        assert [e.eseq for e in r.events()] == [0, 1, 3, 4, 5, 6, 7, 8]
    assert _frames(path)[:97] == before[:10] + before[11:]
    assert _events(path)[:7] == events[:2] + events[3:]


def test_resume_cuts_a_torn_tail_but_keeps_damage_before_it(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=20)
    recs = _records((path / DATA).read_bytes())
    _flip(path / DATA, recs[5][0] + 2)  # damage in the middle
    _flip(path / DATA, recs[19][0] + PREFIX + 4)  # the last record: a torn tail (no valid record after)
    with open(path / EVENTS, "ab") as f:
        f.write(b"DLR1\x05\x00")  # a cut event record
    with SessionReader(path) as r:
        assert len(r) == 18 and r.damaged == [Damage(DATA, *recs[5])]
        assert {d.file for d in r.torn} == {DATA, EVENTS}
    with SessionWriter.open(path) as w:
        assert w.count == 18 and w.last_seq(SEG) == 18
        assert (path / DATA).stat().st_size == recs[19][0]  # cut at the end of the last valid record
        _frame(w, 30)
    with SessionReader(path) as r:
        assert [f.seq for f in r][-2:] == [18, 30] and r.torn == [] and r.damaged == [Damage(DATA, *recs[5])]


def test_resume_leaves_the_tail_of_an_earlier_data_file_alone(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with SessionWriter.create(path, _meta(), file_bytes=2500) as w:
        for i in range(12):
            _frame(w, i)
            w.sync()
    first = path / DATA
    assert len(sorted(path.glob(rec.DATA_GLOB))) > 2
    last_of_first = _records(first.read_bytes())[-1]
    _flip(first, last_of_first[0] + 1)
    size = first.stat().st_size
    with SessionWriter.open(path, file_bytes=2500) as w:
        assert w.count == 11
    assert first.stat().st_size == size  # damage, not a crash: kept for check / repair
    with SessionReader(path) as r:
        assert r.torn == [Damage(DATA, *last_of_first)]


def test_append_events_after_a_damaged_event_keeps_the_events_after_it(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=5, events=10)
    _flip(path / EVENTS, _records((path / EVENTS).read_bytes())[3][0] + PREFIX + 2)
    note = Event(kind=EventKind.NOTE, source=EventSource.OPERATOR, detail="after the damage")
    rec.append_events(path, [note], wall_time=1.8e9)
    events = _events(path)
    assert [e.eseq for e in events] == [0, 1, 2, 4, 5, 6, 7, 8, 9, None] and events[-1].detail == note.detail


# ---- fuzz: single-byte flips -------------------------------------------------------------------------------


def test_random_single_byte_flips_lose_at_most_the_flipped_record(tmp_path: Path) -> None:
    """Fixed seed, 300 flips (a random byte XOR a random non-zero mask), each on a fresh copy: the reader
    raises nothing but RecordingError, a flip costs at most the one record it lands in (every other record
    reads back identical, in order), and resuming keeps every record that reads."""
    path = _session(tmp_path / "s", frames=12, events=6, jpeg_size=120)
    pristine = {name: (path / name).read_bytes() for name in (DATA, EVENTS)}
    full = _read_all(path)
    rng = random.Random(20260)
    outcomes = {"one lost": 0, "none lost": 0, "RecordingError": 0}
    for trial in range(300):
        name = EVENTS if trial % 3 == 0 else DATA
        data = bytearray(pristine[name])
        pos = rng.randrange(len(data))
        data[pos] ^= rng.randrange(1, 256)
        (path / name).write_bytes(bytes(data))
        try:
            got = _read_all(path)
        except RecordingError:
            outcomes["RecordingError"] += 1
        else:
            k = 0 if name == DATA else 1
            kept = [x for x in full[k] if x in got[k]]
            assert got[k] == kept and len(kept) >= len(full[k]) - 1, (name, pos)
            assert got[1 - k] == full[1 - k]
            outcomes["one lost" if len(kept) < len(full[k]) else "none lost"] += 1
            if trial % 10 == 0:  # resume: every record that read is kept
                with SessionWriter.open(path) as w:
                    assert (w.count, w.event_count) == (len(got[0]), len(got[1]))
                assert _read_all(path) == got
        (path / name).write_bytes(pristine[name])
    assert outcomes["one lost"] > 200  # nearly every flip lands in a record (a CRC-32 catches each)


def _read_all(path: Path) -> tuple[list[tuple[bytes, bytes]], list[str]]:
    """Frames as (header JSON, JPEG) and events as JSON, through one reader."""
    with SessionReader(path) as r:
        frames = [(json.dumps(r.header(i)).encode(), r.jpeg(i)) for i in range(len(r))]
        return frames, [e.model_dump_json() for e in r.events()]


# ---- check -------------------------------------------------------------------------------------------------


def test_check_is_quiet_and_zero_on_a_healthy_session(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _session(tmp_path / "s")
    assert drivelab(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "healthy" in out and "frames: 30" in out and "events: 12" in out


def test_check_exits_1_and_names_the_damage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _session(tmp_path / "s")
    off, length = _records((path / DATA).read_bytes())[10]
    _flip(path / DATA, off + PREFIX + 7)
    eoff = (path / EVENTS).stat().st_size
    with open(path / EVENTS, "ab") as f:
        f.write(b"\0" * 100)  # a torn tail
    before = _digest(path)
    assert drivelab(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "DAMAGED" in out
    assert f"{DATA}:{off}" in out and f"{length} bytes" in out and "between seq 9 and 11" in out
    assert f"{EVENTS}:{eoff}" in out and "torn tail" in out
    assert drivelab(["check", "--json", str(path)]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["healthy"] is False and (report["frames"], report["events"]) == (29, 12)
    assert [(p["kind"], p["file"], p["offset"], p["length"], p["records"]) for p in report["problems"]] == [
        ("damaged", DATA, off, length, 1),
        ("torn", EVENTS, eoff, 100, 0),
    ]
    assert _digest(path) == before  # check reads, never writes


def test_check_reports_an_unreadable_session_json_and_records_that_fail_the_schema(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=6, events=3)
    (path / rec.META_FILE).write_text("{not json")
    data = (path / DATA).read_bytes()
    at = _records(data)[3][0]
    bogus = rec._pack({"type": "frame", "seq": "x", "segment": SEG}, b"x")  # CRC-valid, not a frame
    (path / DATA).write_bytes(data[:at] + bogus + data[at:])
    eoff = (path / EVENTS).stat().st_size
    with open(path / EVENTS, "ab") as f:
        f.write(rec._pack({"type": "event", "kind": "no-such-kind"}))
    health = rec.check_session(path)
    assert not health.healthy and health.meta is None
    assert (health.records, health.frames, health.events) == (7, 6, 3)
    assert [(p.kind, p.file, p.offset) for p in health.problems] == [
        ("meta", rec.META_FILE, None),
        ("invalid", DATA, at),
        ("invalid", EVENTS, eoff),
    ]
    assert "reader index 3" in health.problems[1].detail and "seq" in health.problems[1].detail
    with pytest.raises(RecordingError):  # the reader refuses the session outright (its session.json)
        SessionReader(path)


def test_check_names_a_seq_out_of_order_as_invalid(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=6, events=0)
    data = (path / DATA).read_bytes()
    recs = _records(data)
    again = data[recs[1][0] : recs[1][0] + recs[1][1]]  # frame seq 1 once more, after seq 5
    (path / DATA).write_bytes(data + again)
    health = rec.check_session(path)
    assert [(p.kind, p.offset) for p in health.problems] == [("invalid", len(data))]
    assert "seq 1 not after 5" in health.problems[0].detail


def test_check_and_repair_send_donkey_tubs_elsewhere(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tub = tmp_path / "tub"
    tub.mkdir()
    (tub / "manifest.json").write_text("{}\n")
    (tub / "catalog_0.catalog").write_text("")
    assert drivelab(["check", str(tub)]) == 2
    assert "drivelab tub check" in capsys.readouterr().err
    assert drivelab(["repair", str(tub), "--out", str(tmp_path / "o")]) == 2
    assert "drivelab tub repair" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert drivelab(["check", str(tmp_path / "nothing")]) == 2
    (tmp_path / "empty").mkdir()
    assert drivelab(["check", str(tmp_path / "empty")]) == 2


def test_check_refuses_a_newer_format_rather_than_calling_it_damaged(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=2, events=0)
    meta = json.loads((path / rec.META_FILE).read_text())
    (path / rec.META_FILE).write_text(json.dumps({**meta, "format_version": rec.FORMAT_VERSION + 1}))
    with pytest.raises(RecordingError, match="newer"):
        rec.check_session(path)
    assert drivelab(["check", str(path)]) == 2


# ---- repair ------------------------------------------------------------------------------------------------


def test_repair_writes_a_clean_session_with_every_salvageable_frame_and_event(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _session(tmp_path / "s", frames=40, events=10)
    rec.mark_deleted(path, [1, 30])
    before_frames, before_events = _frames(path), _events(path)
    recs, erecs = _records((path / DATA).read_bytes()), _records((path / EVENTS).read_bytes())
    for k in (5, 6, 20):
        _flip(path / DATA, recs[k][0] + PREFIX + 10)
    _flip(path / EVENTS, erecs[4][0] + 2)
    with open(path / DATA, "ab") as f:
        f.write(b"DLR1" + bytes(30))  # and a torn tail
    damaged = _digest(path)
    with SessionReader(path) as r:
        want_frames = [(r.header(i), r.jpeg(i)) for i in range(len(r))]
        want_events, want_deleted = r.events(), r.deleted
    out = tmp_path / "fixed"
    assert drivelab(["repair", str(path), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "37 frames, 10 events written" in text
    assert (
        f"{DATA}:{recs[5][0]}" in text
        and f"bytes {recs[5][0]}..{recs[5][0] + recs[5][1] + recs[6][1]}" in text
    )
    assert f"{DATA}:{recs[20][0]}" in text and f"{EVENTS}:{erecs[4][0]}" in text and "torn tail" in text
    assert "~4 frame record(s)" in text  # 5 and 6 in one region, 20, and the cut record of the torn tail
    assert _digest(path) == damaged  # the source is only read
    with SessionReader(out) as r:
        assert r.damaged == [] and r.torn == [] and len(r) == 37
        assert [(r.jpeg(i)) for i in range(len(r))] == [j for _, j in want_frames]
        assert [r.record(i).model_dump(exclude={"index", "jpeg"}) for i in range(len(r))] == [
            rec.StoredFrame.model_validate(h).model_dump() for h, _ in want_frames
        ]
        assert r.events() == want_events and r.deleted == want_deleted
        notes = r.meta.provenance["repaired"]
        assert notes["from"] == str(path.resolve()) and notes["frames"] == 37 and notes["lost_bytes"] > 0
        assert (r.meta.session_id, r.meta.car_id) == ("heal", "car-1")
    assert len(before_frames) == 40 and len(before_events) == 11  # 10 laps and the mark
    health = rec.check_session(out)
    assert health.healthy and (health.frames, health.events) == (37, 10)


def test_repair_leaves_out_records_that_are_not_frames_and_keeps_marks_on_their_frames(
    tmp_path: Path,
) -> None:
    path = _session(tmp_path / "s", frames=8, events=0)
    data = (path / DATA).read_bytes()
    recs = _records(data)
    bogus = rec._pack({"type": "frame", "seq": -1}, b"")
    (path / DATA).write_bytes(data[: recs[2][0]] + bogus + data[recs[2][0] :])  # reader index 2
    assert rec.mark_deleted(path, [1, 2, 3, 8]) == {1, 2, 3, 8}  # 3 is seq 2, 8 is seq 7
    report = rec.repair_session(path, tmp_path / "out")
    assert (report.frames, report.health.records) == (8, 9)
    with SessionReader(tmp_path / "out") as r:
        assert [f.seq for f in r] == list(range(8))
        assert {r[i].seq for i in r.deleted} == {1, 2, 7}  # the same frames, renumbered


def test_repair_of_a_session_without_a_readable_session_json(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=5, events=2)
    (path / rec.META_FILE).write_bytes(b"\0" * 20)
    report = rec.repair_session(path, tmp_path / "out")
    assert report.frames == 5 and report.events == 2
    with SessionReader(tmp_path / "out") as r:
        assert (r.meta.session_id, r.meta.car_id, r.meta.source) == ("s", "unknown", "unknown")
        assert r.meta.created_at == 1.7e9 and r.meta.provenance["repaired"]["meta_lost"] is True


def test_repair_of_a_format_1_session_carries_its_deleted_json_over_as_a_mark(tmp_path: Path) -> None:
    src = tmp_path / "v1"
    shutil.copytree(RECORDING_V1, src)
    rec.repair_session(src, tmp_path / "out")
    with SessionReader(src) as a, SessionReader(tmp_path / "out") as b:
        assert len(b) == len(a) == 12 and b.deleted == a.deleted == {2, 3, 9}
        assert [b.jpeg(i) for i in range(12)] == [a.jpeg(i) for i in range(12)]
        assert not (tmp_path / "out" / rec.DELETED_FILE).exists()


def test_repair_refuses_an_out_that_would_touch_the_source_or_another_session(tmp_path: Path) -> None:
    path = _session(tmp_path / "s", frames=3, events=0)
    for out in (path, path / "inner"):
        with pytest.raises(RecordingError, match="inside"):
            rec.repair_session(path, out)
    other = _session(tmp_path / "other", frames=1, events=0)
    with pytest.raises(RecordingError, match="not an empty folder"):
        rec.repair_session(path, other)
    (tmp_path / "empty").mkdir()
    assert rec.repair_session(path, tmp_path / "empty").frames == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "other", "s"]  # no temporary left behind


def test_a_failed_repair_leaves_nothing_at_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _session(tmp_path / "s", frames=3, events=0)

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(rec, "write_meta", boom)
    with pytest.raises(OSError):
        rec.repair_session(path, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_the_command_module_imports_only_the_standard_library() -> None:
    code = (
        "import sys, drivelab.repair_cli\n"
        "bad = [m for m in sys.modules if m.startswith(('drivelab.core', 'pydantic', 'numpy'))]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[3])
