"""Properties of the on-disk session format (hypothesis): what a writer appends reads back identical, the
deletion marks replay to what a set model says, a torn tail loses exactly the records it cuts (and a
reopened writer appends after the whole ones), and corrupted bytes make the reader raise nothing but a
RecordingError.

Each example gets its own folder (tempfile under pytest's base temp: hypothesis and the function-scoped
tmp_path do not mix).
"""

from __future__ import annotations

import math
import tempfile
import zlib
from collections.abc import Iterator, Set
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from drivelab.core import recording as rec
from drivelab.core.events import MAX_RANGES, Event, EventKind, StoredEvent
from drivelab.core.recording import (
    EVENTS_FILE,
    META_FILE,
    RECORD_MAGIC,
    RECORD_PREFIX,
    FrameRecord,
    InvalidRecordError,
    RecordingError,
    SessionMeta,
    SessionReader,
    SessionWriter,
)
from drivelab.core.wire import FrameHeader
from tests.unit.core.test_wire_properties import events, examples, frame_headers

SETTINGS = examples(40)  # each example writes and reads a session or two
FEW_SETTINGS = examples(25)  # each example writes a session and reads it once per mark
PURE_SETTINGS = examples(100)  # no disk

META = SessionMeta(session_id="s1", car_id="car1", created_at=1.7e9, source="sim", mode="teacher")
FIRST_DATA_FILE = "frames-00000.dlrec"


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The examples' base folder; fdatasync and directory fsyncs are skipped meanwhile (what these properties
    check is the bytes in the files, which a process reads back from the page cache; durability against a
    crash is test_recording_format's kill -9 test), so that hundreds of sessions take a few seconds."""
    with pytest.MonkeyPatch.context() as m:
        m.setattr(rec, "_fdatasync", lambda fd: None)
        m.setattr(rec, "fsync_dir", lambda path: None)
        yield tmp_path_factory.mktemp("recording-properties")


@contextmanager
def session_dir(base: Path) -> Iterator[Path]:
    """A fresh session path (not yet created) for one hypothesis example, removed afterwards."""
    with tempfile.TemporaryDirectory(dir=base) as d:
        yield Path(d) / "s"


# ---- plans: what a test appends, and what it expects back --------------------------------------------------


@dataclass(frozen=True)
class PlannedFrame:
    header: FrameHeader
    jpeg: bytes
    segment: str
    wall_time: float


@dataclass(frozen=True)
class PlannedEvent:
    event: Event
    wall_time: float
    segment: str | None  # None: server-made


SYNC = "sync"
Op = PlannedFrame | PlannedEvent | str  # str: SYNC

segment_names = st.text(min_size=1, max_size=24)
frame_wall_times = st.floats(-1e12, 1e12)  # StoredFrame's range (the writer refuses others: tested below)
event_wall_times = st.floats(allow_nan=False, allow_infinity=False)
# Mark ranges near the session's few frames, past its end too. Not up to 2**40 as the wire allows: see
# test_a_huge_mark_range_costs_nothing_beyond_the_session: replay is clipped to the session's frames.
small_ranges = st.none() | st.lists(st.tuples(st.integers(0, 40), st.integers(0, 40)), max_size=4).map(tuple)


@st.composite
def plans(draw: st.DrawFn, max_frames: int = 14, max_events: int = 8) -> list[Op]:
    """Frames (seq increasing per segment, segments interleaved), events (car events of those segments
    with small eseqs, so that resends happen, and server events) and syncs, in a random order."""
    segments = draw(st.lists(segment_names, min_size=1, max_size=3, unique=True))
    last: dict[str, int] = {}
    ops: list[Op] = []
    for _ in range(draw(st.integers(0, max_frames))):
        seg = draw(st.sampled_from(segments))
        seq = last[seg] + draw(st.integers(1, 3)) if seg in last else draw(st.integers(0, 2**62))
        last[seg] = seq
        header = draw(frame_headers).model_copy(update={"seq": seq})
        jpeg = draw(st.binary(max_size=300))
        ops.append(PlannedFrame(header, jpeg, seg, draw(frame_wall_times)))
    for _ in range(draw(st.integers(0, max_events))):
        segment = draw(st.none() | st.sampled_from(segments))
        ev = draw(events).model_copy(
            update={"eseq": draw(st.none() | st.integers(0, 3)), "ranges": draw(small_ranges)}
        )
        pos = draw(st.integers(0, len(ops)))
        ops.insert(pos, PlannedEvent(ev, draw(event_wall_times), segment))
    for _ in range(draw(st.integers(0, 4))):
        ops.insert(draw(st.integers(0, len(ops))), SYNC)
    return ops


def planned_frames(ops: list[Op]) -> list[PlannedFrame]:
    return [op for op in ops if isinstance(op, PlannedFrame)]


def stored(p: PlannedEvent) -> StoredEvent:
    return StoredEvent.model_validate(
        {**p.event.model_dump(), "wall_time": p.wall_time, "segment": p.segment}
    )


def expected_events(ops: list[Op]) -> list[StoredEvent]:
    """The model of append_event: a car event whose eseq is not after its segment's last is a resend."""
    last: dict[str, int] = {}
    out = []
    for p in ops:
        if not isinstance(p, PlannedEvent):
            continue
        if p.segment is not None and p.event.eseq is not None:
            if p.event.eseq <= last.get(p.segment, -1):
                continue
            last[p.segment] = p.event.eseq
        out.append(stored(p))
    return out


def write(path: Path, ops: list[Op], *, file_bytes: int = rec.DEFAULT_FILE_BYTES) -> None:
    """Create a session, apply `ops`, close it; checks the writer's own counters against the model."""
    frames = planned_frames(ops)
    evs = expected_events(ops)
    with SessionWriter.create(path, META, file_bytes=file_bytes) as w:
        append(w, ops)
        assert (w.count, w.event_count) == (len(frames), len(evs))
        for seg in {f.segment for f in frames}:
            assert w.last_seq(seg) == max(f.header.seq for f in frames if f.segment == seg)
    assert w.durable == len(frames)


def append(w: SessionWriter, ops: list[Op], last_eseq: dict[str, int] | None = None) -> None:
    """Apply `ops` to a writer, checking each answer (index, resend or not, durable count) on the way."""
    count, resent = w.count, {id(e) for e in resends(ops, last_eseq)}
    for op in ops:
        if isinstance(op, PlannedFrame):
            assert w.append(op.header, op.jpeg, segment=op.segment, wall_time=op.wall_time) == count
            count += 1
        elif isinstance(op, PlannedEvent):
            assert w.append_event(op.event, wall_time=op.wall_time, segment=op.segment) is (
                id(op) not in resent
            )
        else:
            assert w.sync() == count


def resends(ops: list[Op], last: dict[str, int] | None = None) -> list[PlannedEvent]:
    """The car events of `ops` that append_event takes for resends (eseq not after its segment's last)."""
    last = dict(last or {})
    out = []
    for p in ops:
        if isinstance(p, PlannedEvent) and p.segment is not None and p.event.eseq is not None:
            if p.event.eseq <= last.get(p.segment, -1):
                out.append(p)
            else:
                last[p.segment] = p.event.eseq
    return out


def model_deleted(events: list[StoredEvent], n_frames: int) -> set[int]:
    """The deleted set by the format's rule, spelled out: delete / restore ranges in order, clipped to n."""
    deleted: set[int] = set()
    for e in events:
        if e.kind not in (EventKind.DELETE, EventKind.RESTORE):
            continue
        for a, b in e.ranges or ():
            span = set(range(a, min(b, n_frames)))
            deleted = deleted | span if e.kind == EventKind.DELETE else deleted - span
    return deleted


def frame_of(r: FrameRecord) -> PlannedFrame:
    header = FrameHeader.model_validate(r.model_dump(include=set(FrameHeader.model_fields)))
    return PlannedFrame(header, r.jpeg, r.segment, r.wall_time)


@dataclass
class ReadBack:
    frames: list[PlannedFrame]
    events: list[StoredEvent]
    deleted: frozenset[int]
    torn_bytes: int


def read_back(path: Path) -> ReadBack:
    """Everything a reader serves, through every accessor (each must agree with record())."""
    with SessionReader(path) as r:
        records = list(r)
        assert [x.index for x in records] == list(range(len(r)))
        for i, x in enumerate(records):
            assert r.jpeg(i) == x.jpeg and r.header(i)["seq"] == x.seq
            assert r.record(i, with_jpeg=False) == x.model_copy(update={"jpeg": b""})
        columns = r.telemetry()
        assert columns["seq"].tolist() == [x.seq for x in records]
        assert columns["deleted"].nonzero()[0].tolist() == sorted(r.deleted)
        assert r.meta == META
        return ReadBack([frame_of(x) for x in records], r.events(), r.deleted, r.torn_bytes)


def record_ends(data: bytes) -> list[int]:
    """Offsets just past each record of an intact .dlrec file, parsed here from the documented layout."""
    ends, pos = [], 0
    while pos < len(data):
        magic, hl, jl, crc = RECORD_PREFIX.unpack_from(data, pos)
        body = data[pos + RECORD_PREFIX.size : pos + RECORD_PREFIX.size + hl + jl]
        assert magic == RECORD_MAGIC and zlib.crc32(body, zlib.crc32(data[pos + 4 : pos + 12])) == crc
        pos += RECORD_PREFIX.size + hl + jl
        ends.append(pos)
    assert pos == len(data)
    return ends


# ---- round trip --------------------------------------------------------------------------------------------


@SETTINGS
@given(ops=plans(), file_bytes=st.sampled_from([rec.DEFAULT_FILE_BYTES, 1, 400, 1500]))
def test_written_frames_and_events_read_back_identical(
    base_dir: Path, ops: list[Op], file_bytes: int
) -> None:
    with session_dir(base_dir) as path:
        write(path, ops, file_bytes=file_bytes)
        back = read_back(path)
        assert back.frames == planned_frames(ops)
        assert back.events == expected_events(ops)
        assert back.deleted == model_deleted(back.events, len(back.frames))
        assert back.torn_bytes == 0


# ---- deletion marks ----------------------------------------------------------------------------------------


@st.composite
def mark_ops(draw: st.DrawFn, n_frames: int, max_ops: int = 8) -> list[tuple[EventKind, list[int]]]:
    """delete / restore requests over 0..n_frames-1: random sets, and strided runs (many ranges)."""
    kinds = st.sampled_from([EventKind.DELETE, EventKind.RESTORE])
    if n_frames == 0:
        return [(k, []) for k in draw(st.lists(kinds, max_size=2))]
    some = st.lists(st.integers(0, n_frames - 1), max_size=12)
    strided = st.builds(
        lambda a, step: list(range(a, n_frames, step)), st.integers(0, n_frames - 1), st.integers(1, 3)
    )
    return draw(st.lists(st.tuples(kinds, some | strided), max_size=max_ops))


def model_marks(ops: list[tuple[EventKind, list[int]]], initial: Set[int] = frozenset()) -> list[set[int]]:
    """The deleted set after each request: a delete adds its indexes, a restore takes them away."""
    deleted, after = set(initial), []
    for kind, indexes in ops:
        if kind == EventKind.DELETE:
            deleted |= set(indexes)
        else:
            deleted -= set(indexes)
        after.append(set(deleted))
    return after


@PURE_SETTINGS
@given(data=st.data(), n_frames=st.integers(0, 5000))
def test_replaying_mark_events_matches_a_set_model(data: st.DataObject, n_frames: int) -> None:
    ops = data.draw(mark_ops(n_frames))
    # format-1 marks (deleted.json), some out of range
    initial = data.draw(st.sets(st.integers(-3, n_frames + 3), max_size=10))
    evs: list[Event] = []
    in_range = {i for i in initial if 0 <= i < n_frames}
    model = model_marks(ops, in_range)
    for (kind, indexes), expect in zip(ops, model, strict=True):
        made = rec.mark_events(kind, indexes, n_frames)
        assert all(e.kind == kind and e.ranges and len(e.ranges) <= MAX_RANGES for e in made)
        assert len(made) == math.ceil(len(rec.to_ranges(indexes)) / MAX_RANGES)
        evs += made
        assert rec.replay_deleted(evs, n_frames, initial) == expect
    if n_frames:  # a shorter session (torn tail) clips the marks to its frames
        cut = data.draw(st.integers(0, n_frames))
        final = model[-1] if model else in_range
        assert rec.replay_deleted(evs, cut, initial) == {i for i in final if i < cut}
    bad = data.draw(st.sampled_from([-1, n_frames, n_frames + 7, True]))
    with pytest.raises(InvalidRecordError):
        rec.mark_events(EventKind.DELETE, [0, bad] if n_frames else [bad], n_frames)


@FEW_SETTINGS
@given(data=st.data(), n_frames=st.integers(0, 30))
def test_marks_on_disk_give_the_model_set(base_dir: Path, data: st.DataObject, n_frames: int) -> None:
    ops = data.draw(mark_ops(n_frames, max_ops=6))
    use_append_events = data.draw(st.lists(st.booleans(), min_size=len(ops), max_size=len(ops)))
    frames = [
        PlannedFrame(FrameHeader(seq=i, capture_time=i, steering=0, throttle=0, mode="user"), b"j", "b", 0.0)
        for i in range(n_frames)
    ]
    with session_dir(base_dir) as path:
        write(path, list(frames))
        for (kind, indexes), expect, direct in zip(ops, model_marks(ops), use_append_events, strict=True):
            if direct:
                rec.append_events(path, rec.mark_events(kind, indexes, n_frames), wall_time=1.0)
                got = read_back(path).deleted
            elif kind == EventKind.DELETE:
                got = rec.mark_deleted(path, indexes)
            else:
                got = rec.restore(path, indexes)
            assert got == expect
        back = read_back(path)
        assert back.deleted == (model_marks(ops)[-1] if ops else set())
        assert back.frames == frames


# ---- torn tails --------------------------------------------------------------------------------------------


@SETTINGS
@given(
    ops=plans(),
    which=st.sampled_from([FIRST_DATA_FILE, EVENTS_FILE]),
    cut_at=st.floats(0.0, 1.0),
    snap=st.sampled_from([None, -1, 0, 1]),  # None: anywhere; else next to the record end nearest cut_at
    tail=st.sampled_from(["none", "zeros", "garbage"]),
    garbage=st.binary(min_size=1, max_size=64),
    more=plans(max_frames=4, max_events=3),
)
def test_a_torn_tail_loses_exactly_the_cut_records_and_reopening_appends_after_them(
    base_dir: Path,
    ops: list[Op],
    which: str,
    cut_at: float,
    snap: int | None,
    tail: str,
    garbage: bytes,
    more: list[Op],
) -> None:
    with session_dir(base_dir) as path:
        write(path, ops)
        target = path / which
        data = target.read_bytes()
        ends = record_ends(data)
        cut = int(cut_at * len(data))
        if snap is not None and ends:
            cut = min(max(min(ends, key=lambda e: abs(e - cut)) + snap, 0), len(data))
        extra = {"none": b"", "zeros": bytes(len(garbage)), "garbage": garbage}[tail]
        torn = data[:cut] + extra
        # A record is whole when its bytes are all still there: usually those before the cut, but the tail
        # may happen to put back the very bytes it cut (a zero after a record that ended in a zero byte).
        whole = sum(1 for e in ends if torn[:e] == data[:e])
        event(
            f"{which} cut: {'all kept' if whole == len(ends) else 'none kept' if not whole else 'some kept'}"
        )
        kept_bytes = ends[whole - 1] if whole else 0
        target.write_bytes(torn)

        frames, evs = planned_frames(ops), expected_events(ops)
        if which == FIRST_DATA_FILE:
            frames = frames[:whole]
        else:
            evs = evs[:whole]
        back = read_back(path)  # never raises
        assert back.frames == frames and back.events == evs
        assert back.deleted == model_deleted(evs, len(frames))
        assert back.torn_bytes == cut + len(extra) - kept_bytes

        # Reopen: the torn bytes go, every whole record stays, and new ones follow them.
        with SessionWriter.open(path) as w:
            assert (w.count, w.event_count) == (len(frames), len(evs))
            last_seq = {f.segment: f.header.seq for f in frames}
            last_eseq: dict[str, int] = {}
            for e in evs:
                if e.segment is not None and e.eseq is not None:
                    last_eseq[e.segment] = max(e.eseq, last_eseq.get(e.segment, -1))
            assert {s: w.last_seq(s) for s in last_seq} == last_seq
            assert {s: w.last_eseq(s) for s in last_eseq} == last_eseq
            more = shift_after(more, last_seq)
            append(w, more, last_eseq)
        dropped = {id(e) for e in resends(more, last_eseq)}
        back = read_back(path)
        assert back.frames == frames + planned_frames(more)
        new_events = [stored(p) for p in more if isinstance(p, PlannedEvent) and id(p) not in dropped]
        assert back.events == evs + new_events
        assert back.torn_bytes == 0


def shift_after(ops: list[Op], last_seq: dict[str, int]) -> list[Op]:
    """`ops` with each segment's seqs moved past `last_seq` (what a writer that reopened requires)."""
    offset: dict[str, int] = {}
    out: list[Op] = []
    for op in ops:
        if isinstance(op, PlannedFrame) and op.segment in last_seq:
            base = offset.setdefault(op.segment, last_seq[op.segment] + 1 - op.header.seq)
            op = replace(op, header=op.header.model_copy(update={"seq": op.header.seq + base}))
        out.append(op)
    return out


# ---- corruption --------------------------------------------------------------------------------------------


@SETTINGS
@given(
    ops=plans(),
    which=st.sampled_from([FIRST_DATA_FILE, EVENTS_FILE, META_FILE]),
    flips=st.lists(
        st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=4
    ),
)
def test_flipped_bytes_make_the_reader_raise_only_recording_errors(
    base_dir: Path, ops: list[Op], which: str, flips: list[tuple[float, int]]
) -> None:
    with session_dir(base_dir) as path:
        write(path, ops)
        target = path / which
        data = bytearray(target.read_bytes())
        if not data:
            return
        ends = record_ends(bytes(data)) if which != META_FILE else []
        positions = sorted({int(at * len(data)) for at, _ in flips})
        for pos, (_, mask) in zip(positions, flips, strict=False):
            data[pos] ^= mask
        target.write_bytes(bytes(data))
        try:
            back = read_back_any_meta(path)
        except RecordingError:
            event(f"{which} flipped: RecordingError")
            return
        frames, evs = planned_frames(ops), expected_events(ops)
        if which == META_FILE:
            event(f"{which} flipped: still readable")
            assert back.frames == frames and back.events == evs
            return
        # The records wholly before the first changed byte are all there; a changed byte may hide the record
        # it is in and the ones after it, but what is read is what was written, in order.
        intact = sum(1 for e in ends if e <= positions[0])
        if which == FIRST_DATA_FILE:
            assert back.frames[:intact] == frames[:intact] and is_subsequence(back.frames, frames)
            assert back.events == evs
            lost = len(frames) - len(back.frames)
        else:
            assert back.events[:intact] == evs[:intact] and is_subsequence(back.events, evs)
            assert back.frames == frames
            lost = len(evs) - len(back.events)
        event(f"{which} flipped: {'none' if not lost else 'some'} hidden")


def is_subsequence(got: list[Any], want: list[Any]) -> bool:
    """`got` is `want` with some items left out, in order."""
    rest = iter(want)
    return all(any(g == w for w in rest) for g in got)


def read_back_any_meta(path: Path) -> ReadBack:
    """read_back without the check that session.json is unchanged (a flipped byte may leave it readable)."""
    with SessionReader(path) as r:
        records = list(r)
        r.telemetry()
        for i in range(len(r)):
            r.header(i)
            r.jpeg(i)
        return ReadBack([frame_of(x) for x in records], r.events(), r.deleted, r.torn_bytes)


# ---- bugs found by the properties, kept as explicit examples until fixed -----------------------------------


def crc_valid_record(header: bytes, payload: bytes = b"") -> bytes:
    lengths = rec._LENGTHS.pack(len(header), len(payload))
    crc = zlib.crc32(payload, zlib.crc32(header, zlib.crc32(lengths)))
    return RECORD_MAGIC + lengths + crc.to_bytes(4, "little") + header + payload


PLAIN = FrameHeader(seq=0, capture_time=0.0, steering=0.0, throttle=0.0, mode="user")


def test_a_frame_the_writer_accepts_reads_back(tmp_path: Path) -> None:
    with SessionWriter.create(tmp_path / "s", META) as w:
        try:
            w.append(PLAIN, b"j", segment="b", wall_time=1e13)
        except InvalidRecordError:
            return  # refusing it is fine too
    with SessionReader(tmp_path / "s") as r:
        assert r[0].wall_time == 1e13


def test_an_event_the_writer_accepts_keeps_the_session_readable(tmp_path: Path) -> None:
    with SessionWriter.create(tmp_path / "s", META) as w:
        try:
            w.append_event(Event(kind="note", source="car", eseq=0), wall_time=1.0, segment="\ud800")
        except InvalidRecordError:
            return  # refusing it is fine too
    with SessionReader(tmp_path / "s") as r:
        assert len(r.events()) == 1
    SessionWriter.open(tmp_path / "s").close()


@pytest.mark.parametrize("header", [b"[1]", b"\xff"], ids=["json-list", "not-utf8"])
def test_a_crc_valid_record_that_is_not_json_object_raises_a_recording_error(
    tmp_path: Path, header: bytes
) -> None:
    path = tmp_path / "s"
    SessionWriter.create(path, META).close()
    (path / FIRST_DATA_FILE).write_bytes(crc_valid_record(header))
    with SessionReader(path) as r, pytest.raises(RecordingError):
        r[0]


@pytest.mark.parametrize(
    "header",
    [b"{}", b'{"seq":1,"segment":"a","steering":"x"}', b'{"seq":1,"segment":"a","pose":[1]}'],
    ids=["no-seq", "string-steering", "short-pose"],
)
def test_telemetry_of_a_crc_valid_foreign_record_raises_a_recording_error(
    tmp_path: Path, header: bytes
) -> None:
    path = tmp_path / "s"
    SessionWriter.create(path, META).close()
    (path / FIRST_DATA_FILE).write_bytes(crc_valid_record(header))
    with SessionReader(path) as r:
        with pytest.raises(RecordingError):
            r[0]
        with pytest.raises(RecordingError):
            r.telemetry()


def test_a_huge_mark_range_costs_nothing_beyond_the_session() -> None:
    import tracemalloc

    ev = Event(kind="delete", source="car", ranges=((0, 300_000),))  # small enough to measure safely
    tracemalloc.start()
    try:
        assert rec.replay_deleted([ev], 3) == {0, 1, 2}
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1024 * 1024, f"replaying one range over a 3-frame session peaked at {peak} bytes"
