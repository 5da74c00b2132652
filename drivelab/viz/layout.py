"""The one Rerun layout of a drivelab session: entity paths, series styling, timelines and the blueprint.

The live bridge, the .rrd export and model replay all log through this module, so a recording looks the same
however it was made and one blueprint (shared per application id by the viewer) fits them all. No car name
appears in an entity path: the recording (one per car session) says whose it is.

Timelines (`TIMELINES`):
- `frame`: a sequence, the frame's `seq` as the car numbered it (events sit on the frame they name);
- `capture_time`: a *duration* in seconds on the car's monotonic clock (virtual time in batch simulation),
  not a date: the car clock has no epoch, and durations never pretend to be wall-clock times;
- `wall_time`: a timestamp, the server's unix time, for stored frames and events (what a session stores as
  `wall_time`); a live header without it is simply not on this timeline;
- `lap`: a sequence, the lap number, for a run's per-lap results.

Entity paths (`ENTITY`): `camera` (JPEG as `EncodedImage`, never decoded), the series of `FRAME_SERIES`
(steering applied / pilot / label, throttle applied / pilot, speed, latency compute / capture-to-actuation),
`deleted` (1 for a frame marked deleted, 0 otherwise: marks are restorable, the frames stay), `events`
(`TextLog`: laps, infractions, marks, deletions, mode and model changes, ...), `laps/lap_time_s` (a point
per lap event with a time), `session` and `run` (static markdown; `run/lap_time_s` a run's counted laps),
and `replay/...` for model replay.
"""

from __future__ import annotations

import itertools
import logging
import math
import operator
import struct
import threading
import weakref
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun import bindings as rr_bindings

from drivelab.core.events import Event, EventKind, StoredEvent
from drivelab.core.wire import FrameHeader

log = logging.getLogger(__name__)

APPLICATION_ID = "drivelab"  # one blueprint for every drivelab recording (the viewer keys it by this)


@dataclass(frozen=True)
class _Timelines:
    frame: str = "frame"
    capture_time: str = "capture_time"
    wall_time: str = "wall_time"
    lap: str = "lap"  # a sequence: the lap number (a run's per-lap results)


TIMELINES = _Timelines()


def _part(name: str) -> str:
    """One entity-path component for a free-form name (a model id may hold ':', '+', '.', '/')."""
    return str(rr.escape_entity_path_part(name))


@dataclass(frozen=True)
class _Entities:
    camera: str = "camera"
    steering_applied: str = "steering/applied"
    steering_pilot: str = "steering/pilot"
    steering_label: str = "steering/label"
    throttle_applied: str = "throttle/applied"
    throttle_pilot: str = "throttle/pilot"
    speed: str = "speed"
    compute_ms: str = "latency/compute_ms"
    capture_to_actuation_ms: str = "latency/capture_to_actuation_ms"
    deleted: str = "deleted"
    events: str = "events"
    lap_time: str = "laps/lap_time_s"
    run_lap_time: str = "run/lap_time_s"  # a run's counted laps (on the lap timeline and the crossing frame)
    session: str = "session"  # static markdown: car, mode, model, speed label, settings
    run: str = "run"  # static markdown: a run's results (per-lap table), when the session is a run's
    replay: str = "replay"
    replay_summary: str = "replay_summary"  # static markdown: each replayed model's final MAE

    def replay_prediction(self, model: str) -> str:
        """A model's replayed steering prediction."""
        return f"{self.replay}/{_part(model)}/prediction"

    def replay_running_mae(self, model: str) -> str:
        """A model's running mean absolute error against the (shifted) label."""
        return f"{self.replay}/{_part(model)}/running_mae"

    def replay_label_shift(self, shift_ms: float) -> str:
        """The label shifted by `shift_ms` (the paper's label shift), as replay compares it."""
        return f"{self.replay}/label_shift_{shift_ms:g}"


ENTITY = _Entities()

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Series:
    """One per-frame series: where it is logged, which FrameHeader field it shows, and how it is drawn."""

    entity: str
    field: str
    name: str
    color: RGB


# Each per-frame series, defined once: log_frame, log_frames and style all derive from this table.
FRAME_SERIES: tuple[Series, ...] = (
    Series(ENTITY.steering_applied, "steering", "applied steering", (31, 119, 180)),
    Series(ENTITY.steering_pilot, "pilot_steering", "pilot steering", (255, 127, 14)),
    Series(ENTITY.steering_label, "label", "label steering", (44, 160, 44)),
    Series(ENTITY.throttle_applied, "throttle", "applied throttle", (148, 103, 189)),
    Series(ENTITY.throttle_pilot, "pilot_throttle", "pilot throttle", (227, 119, 194)),
    Series(ENTITY.speed, "speed", "speed m/s", (23, 190, 207)),
    Series(ENTITY.compute_ms, "compute_ms", "compute ms", (188, 189, 34)),
    Series(ENTITY.capture_to_actuation_ms, "latency_ms", "capture to actuation ms", (214, 39, 40)),
)
DELETED_COLOR: RGB = (214, 39, 40)
LAP_TIME_COLOR: RGB = (31, 119, 180)

# TextLog level per event kind (the viewer colours and filters by level); unlisted kinds are INFO.
_LEVELS: dict[EventKind, rr.TextLogLevel] = {
    EventKind.INFRACTION: rr.TextLogLevel.WARN,
    EventKind.DELETE: rr.TextLogLevel.WARN,
    EventKind.LAP_REJECT: rr.TextLogLevel.WARN,
    EventKind.WATCHDOG: rr.TextLogLevel.ERROR,
    EventKind.ESTOP: rr.TextLogLevel.ERROR,
    EventKind.FAULT: rr.TextLogLevel.ERROR,
}
_MAX_DURATION_S = 9.0e9  # a duration timeline holds int64 nanoseconds (about 292 years)


def new_recording(
    application_id: str,
    recording_id: str,
    *,
    flush_tick_s: float | None = None,
    log_time: bool = False,
) -> rr.RecordingStream:
    """A recording stream for one car session, styled (see style()); set its sinks next (what is logged before
    a sink is set is buffered and reaches the first sink).

    `flush_tick_s`: how often the SDK's batcher flushes the rows it holds (None: the SDK's default, 200 ms).
    Only rows wait on it (`rr.log`: events, styling, markdown); frames logged with log_frames go as chunks,
    past the batcher, and `rec.flush(timeout_sec=0.0)` hands the rows on at once. `log_time` keeps Rerun's
    automatic `log_time` timeline (off by default: an export's log time is only when it was exported)."""
    if flush_tick_s is not None and not (math.isfinite(flush_tick_s) and flush_tick_s > 0):
        raise ValueError(f"flush_tick_s must be a positive number of seconds, not {flush_tick_s}")
    batcher = None if flush_tick_s is None else rr.ChunkBatcherConfig(flush_tick=flush_tick_s)
    rec = rr.RecordingStream(application_id, recording_id=recording_id, batcher_config=batcher)
    rec.set_log_time_enabled(log_time)
    style(rec)
    return rec


Sink = rr.GrpcSink | rr.FileSink


def set_sinks(rec: rr.RecordingStream, sinks: Sequence[Sink], *, blueprint: rrb.Blueprint) -> None:
    """`rec.set_sinks(*sinks, default_blueprint=blueprint)` (or `rec.save(path, default_blueprint=...)`)
    without their leak: the SDK (0.46) makes a blueprint stream whose memory sink holds the stream itself, so
    no cleanup sweep ever frees it (2 threads and its buffers for every call). Made here the same way, and
    disconnected once its storage is handed over: that breaks the cycle, and the next sweep (see release())
    frees it."""
    bp = rr.RecordingStream._from_native(
        rr_bindings.new_blueprint(
            application_id=rr.get_application_id(rec) or APPLICATION_ID,
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
    )
    bp.set_time("blueprint", sequence=0)
    blueprint._log_to_stream(bp)
    memory = bp.memory_recording()
    rr_bindings.set_sinks(list(sinks), default_blueprint=memory.storage, recording=rec.to_native())
    bp.disconnect()


def release(rec: rr.RecordingStream) -> None:
    """End `rec`: disconnect it (a file sink gets its footer) and have the one reaper thread free it once the
    caller has dropped it. Never waits on the cleanup.

    Why: the SDK keeps every recording (its batcher and sink threads, its buffers: 2-4 threads and ~1.5 MB)
    until `flush_and_cleanup_orphaned_recordings()`, which frees those no Python object refers to any more,
    and which first flushes *every* live recording without a timeout (for ever on a frozen viewer). So the
    sweep runs on one daemon thread per process, after the stream's last Python reference is gone; the
    caller drops its reference after this call. Data still queued is the caller's to flush first (with a
    timeout, as the live bridge does); disconnect errors propagate, the sweep is scheduled anyway."""
    try:
        rec.disconnect()
    finally:
        REAPER.schedule(rec)


class _Reaper:
    """One daemon thread that runs the SDK's cleanup sweep after a released recording's wrapper is gone."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._due = 0  # released recordings whose Python wrapper is gone (each wants a sweep after it)
        self._swept = 0  # of those, how many a finished sweep covered
        self.sweeps = 0  # cleanup sweeps finished (tests, diagnostics)
        self.failures = 0

    def schedule(self, rec: rr.RecordingStream) -> None:
        """Sweep once `rec`'s wrapper has been collected (its native recording is then orphaned)."""
        weakref.finalize(rec, self._orphaned)

    def _orphaned(self) -> None:  # runs on whichever thread dropped the last reference: only a notify
        with self._lock:
            self._due += 1
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="rerun-reaper", daemon=True)
                self._thread.start()
            self._wake.notify_all()

    def _run(self) -> None:
        while True:
            with self._lock:
                while self._swept >= self._due:
                    self._wake.wait()
                target = self._due
            try:
                rr_bindings.flush_and_cleanup_orphaned_recordings()
                self.sweeps += 1
            except Exception as exc:  # a severed viewer: the next release sweeps again
                self.failures += 1
                log.warning("Rerun: freeing ended recordings failed: %r", exc)
            with self._lock:
                self._swept = max(self._swept, target)
                self._wake.notify_all()

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait (at most `timeout_s`) for a sweep after every release collected so far; False on a timeout (a
        frozen viewer holds the sweep: its recordings are freed once it answers, or never)."""
        with self._lock:
            target = self._due
            return self._wake.wait_for(lambda: self._swept >= target, timeout_s)


REAPER = _Reaper()  # one per process: the sweep covers every recording of the process anyway


def style(rec: rr.RecordingStream) -> None:
    """Static styling of every series (name, colour), logged once per recording."""
    for s in FRAME_SERIES:
        rec.log(s.entity, rr.SeriesLines(colors=[s.color], names=[s.name], widths=[1.5]), static=True)
    rec.log(
        ENTITY.deleted, rr.SeriesLines(colors=[DELETED_COLOR], names=["deleted"], widths=[1.0]), static=True
    )
    rec.log(
        ENTITY.lap_time,
        rr.SeriesPoints(colors=[LAP_TIME_COLOR], names=["lap time s"], marker_sizes=[4.0]),
        static=True,
    )


def blueprint(*, replay: bool = False, run: bool = False) -> rrb.Blueprint:
    """The layout: camera | steering vs label | throttle and speed | latency | events (plus the session's
    metadata; the run's results with `run`; the replayed predictions against the label with `replay`)."""
    left: list[rrb.Container | rrb.View] = [
        rrb.Spatial2DView(origin=ENTITY.camera, name="camera"),
        rrb.TextLogView(origin=ENTITY.events, name="events"),
    ]
    docs: list[rrb.View] = [rrb.TextDocumentView(origin=ENTITY.session, name="session")]
    if run:
        docs.append(rrb.TextDocumentView(origin=ENTITY.run, name="run results"))
        docs.append(rrb.TimeSeriesView(name="lap times", contents=[ENTITY.lap_time, ENTITY.run_lap_time]))
    if replay:
        docs.append(rrb.TextDocumentView(origin=ENTITY.replay_summary, name="replay MAE"))
    left.append(rrb.Tabs(*docs))
    right: list[rrb.View] = [
        rrb.TimeSeriesView(
            name="steering vs label",
            contents=["steering/**"],
            axis_y=rrb.ScalarAxis(range=(-1.0, 1.0)),
        ),
    ]
    if replay:
        right.append(
            rrb.TimeSeriesView(
                name="replay vs label",
                contents=[f"{ENTITY.replay}/**", ENTITY.steering_label],
            )
        )
    right += [
        rrb.TimeSeriesView(name="throttle and speed", contents=["throttle/**", ENTITY.speed]),
        rrb.TimeSeriesView(name="latency", contents=["latency/**"]),
        rrb.TimeSeriesView(
            name="deleted frames", contents=[ENTITY.deleted], axis_y=rrb.ScalarAxis(range=(0.0, 1.0))
        ),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*right), column_shares=[2, 3]),
        collapse_panels=False,
    )


def set_frame_time(
    rec: rr.RecordingStream, seq: int | None, capture_time: float | None, wall_time: float | None = None
) -> None:
    """Put what is logged next on the frame / capture-time / wall-time timelines (None: off that timeline)."""
    rec.reset_time()
    if seq is not None:
        rec.set_time(TIMELINES.frame, sequence=seq)
    if capture_time is not None and math.isfinite(capture_time) and abs(capture_time) < _MAX_DURATION_S:
        rec.set_time(TIMELINES.capture_time, duration=capture_time)
    if wall_time is not None and math.isfinite(wall_time):
        rec.set_time(TIMELINES.wall_time, timestamp=wall_time)


def log_frame(
    rec: rr.RecordingStream, header: FrameHeader, jpeg: bytes | None, *, deleted: bool | None = None
) -> None:
    """One frame: its JPEG (None: none) and every series value it has, at its seq and capture time.

    `header` is the wire FrameHeader (live) or a stored frame (export; its wall_time is then used too);
    `deleted` logs the frame's deletion mark (None: not logged, as live frames have none). The same chunks as
    log_frames of one frame: sent at once, not held by the recording's batcher."""
    marks = None if deleted is None else [deleted]
    log_frames(rec, [header], None if jpeg is None else [jpeg], deleted=marks)


def log_frames(
    rec: rr.RecordingStream,
    headers: Sequence[FrameHeader],
    jpegs: Sequence[bytes | None] | None = None,
    *,
    deleted: Sequence[bool] | None = None,
) -> None:
    """Frames, column-wise: one chunk per entity (camera, each series, `deleted`) for the whole batch, all
    handed to the recording in one call, bypassing its batcher (they reach the sinks at once).

    `jpegs` (one per header, None or empty for none; or None for no camera at all) and `deleted` (one per
    header) as in log_frame. A frame whose capture time or wall time cannot be placed (a duration or a
    timestamp holds int64 nanoseconds) takes the whole batch off that timeline, a lone frame only itself; a
    series value that is None is left out (that frame has no point). Like `send_columns`, this sets no
    `log_time`.

    Why not `rr.log` per frame or `rr.send_columns` per entity: the live bridge logs up to 9 entities for
    each frame, mostly one frame per wake-up of its thread, and after a wake-up this machine runs the first
    code cold (caches lost while the core idled); the SDK's per-call Python (archetype conversion,
    `pa.array` from lists, one batcher wake-up per row) then cost 1.0-1.05 ms a frame, these raw columns
    built from packed buffers 0.6-0.75 ms (thread CPU, 50 ms apart; benchmarks/rerun.py has the whole)."""
    n = len(headers)
    if n == 0:
        return
    if jpegs is not None and len(jpegs) != n:
        raise ValueError(f"{len(jpegs)} JPEGs for {n} frames")
    if deleted is not None and len(deleted) != n:
        raise ValueError(f"{len(deleted)} deletion marks for {n} frames")
    if n == 1 and deleted is None:  # every live frame
        chunks = _one_frame_chunks(headers[0], None if jpegs is None else jpegs[0])
    else:
        chunks = _batch_chunks(headers, jpegs, deleted)
    if chunks:
        rr_bindings.send_chunks(chunks, recording=rec.to_native())


def _batch_chunks(
    headers: Sequence[FrameHeader], jpegs: Sequence[bytes | None] | None, deleted: Sequence[bool] | None
) -> list[rr_bindings.ChunkInternal]:
    """log_frames' chunks: one per entity for all of `headers` (checked to match `jpegs` and `deleted`)."""
    index = _Index(headers)
    chunks: list[rr_bindings.ChunkInternal] = []

    def add(entity: str, keep: list[int] | None, components: dict[rr.ComponentDescriptor, pa.Array]) -> None:
        chunks.append(rr_bindings.ChunkInternal.from_columns(entity, index.columns(keep), components))

    if jpegs is not None:
        keep = [i for i, j in enumerate(jpegs) if j]
        if keep:
            whole = len(keep) == len(headers)
            blobs: list[bytes] = [jpegs[i] for i in keep]  # type: ignore[misc]  # the falsy ones are out
            add(ENTITY.camera, None if whole else keep, _camera_columns(blobs))
    rows = [_series_values(h) for h in headers]
    for s, values in zip(FRAME_SERIES, zip(*rows, strict=True), strict=True):
        if None not in values:
            add(s.entity, None, {_SCALAR: _f64(values)})
            continue
        keep = [i for i, v in enumerate(values) if v is not None]
        if keep:
            add(s.entity, keep, {_SCALAR: _f64([values[i] for i in keep])})
    if deleted is not None:
        add(ENTITY.deleted, None, {_SCALAR: _f64([1.0 if d else 0.0 for d in deleted])})
    return chunks


def _one_frame_chunks(header: FrameHeader, jpeg: bytes | None) -> list[rr_bindings.ChunkInternal]:
    """The chunks _batch_chunks makes of one frame without a deletion mark, with less Python on the way: every
    number of the frame packed into one buffer, each array a view into it. The live bridge pays this once per
    frame, mostly cold: 0.06-0.08 ms less thread CPU a frame than the batch path's 0.7-0.8 ms (50 ms apart, on
    the 2-core development machine), ~5% of one car's whole cost."""
    t, wall = header.capture_time, getattr(header, "wall_time", None)
    timed = math.isfinite(t) and abs(t) < _MAX_DURATION_S
    wall_ns = round(wall * 1e9) if wall is not None and _placeable_wall(wall) else None
    values = _series_values(header)
    present = [i for i, v in enumerate(values) if v is not None]
    # 8-byte slots: seq, capture ns, wall ns (0 when off that timeline), each value there, the JPEG's offsets
    slots = struct.pack(
        f"=3q{len(present)}d2i",
        header.seq,
        round(t * 1e9) if timed else 0,
        wall_ns or 0,
        *(values[i] for i in present),
        0,
        len(jpeg or b""),
    )
    buf = pa.py_buffer(slots)
    index = {TIMELINES.frame: _from_buffers(_I64, 1, [None, buf])}
    if timed:
        index[TIMELINES.capture_time] = _from_buffers(_NANOS, 1, [None, buf], offset=1)
    if wall_ns is not None:
        index[TIMELINES.wall_time] = _from_buffers(_STAMP, 1, [None, buf], offset=2)
    chunk = rr_bindings.ChunkInternal.from_columns
    chunks = []
    if jpeg:
        data = _from_buffers(_U8, len(jpeg), [None, pa.py_buffer(jpeg)])
        offsets_at = 2 * (3 + len(present))  # in int32 elements
        blob = _from_buffers(_BLOB_TYPE, 1, [None, buf], children=[data], offset=offsets_at)
        blobs = _from_buffers(_BLOBS_TYPE, 1, [None, _ONE_ROW], children=[blob])
        chunks.append(chunk(ENTITY.camera, index, {_BLOB: blobs, _MEDIA_TYPE: _JPEG_TYPE}))
    for slot, i in enumerate(present, start=3):
        value = _from_buffers(_F64, 1, [None, buf], offset=slot)
        chunks.append(chunk(_SERIES_ENTITIES[i], index, {_SCALAR: value}))
    return chunks


def _placeable_wall(wall: float) -> bool:
    """A wall time the timestamp timeline holds (int64 nanoseconds since the epoch: up to the year 2255)."""
    return math.isfinite(wall) and abs(wall) < _MAX_DURATION_S


# What log_frames builds its chunks from: the archetypes' own component descriptors (as rr.Scalars and
# rr.EncodedImage log them, so a reader sees the same components) and Arrow arrays made straight from packed
# buffers (`struct.pack`, native byte order as Arrow's; a JPEG's bytes are not copied). A plain array is one
# component per row (the SDK wraps it); a Blob is itself a list, so its column is wrapped here.
_SCALAR = rr.Scalars.descriptor_scalars()
_BLOB = rr.EncodedImage.descriptor_blob()
_MEDIA_TYPE = rr.EncodedImage.descriptor_media_type()
_BLOB_TYPE = pa.list_(pa.field("item", pa.uint8(), nullable=False))
_BLOBS_TYPE = pa.list_(_BLOB_TYPE)
_JPEG_TYPE = pa.array(["image/jpeg"], pa.string())
_series_values = operator.attrgetter(*(s.field for s in FRAME_SERIES))  # a frame's series values, in order
_SERIES_ENTITIES = tuple(s.entity for s in FRAME_SERIES)
_from_buffers = pa.Array.from_buffers


_F64, _I64, _U8, _NANOS, _STAMP = pa.float64(), pa.int64(), pa.uint8(), pa.duration("ns"), pa.timestamp("ns")
_ONE_ROW = pa.py_buffer(struct.pack("=2i", 0, 1))  # the offsets of a one-row list column


def _packed(type_: pa.DataType, code: str, values: Sequence[float] | Sequence[int]) -> pa.Array:
    """A primitive array of `values`, packed with struct format `code` ('q' int64, 'd' float64)."""
    data = pa.py_buffer(struct.pack(f"={len(values)}{code}", *values))
    return _from_buffers(type_, len(values), [None, data])


def _f64(values: Sequence[float]) -> pa.Array:
    return _packed(_F64, "d", values)


def _offsets(lengths: Iterable[int]) -> pa.Buffer:
    ends = [0, *itertools.accumulate(lengths)]
    return pa.py_buffer(struct.pack(f"={len(ends)}i", *ends))


class _Index:
    """The frames' timeline columns: frame seq; capture time and wall time where every frame has a placeable
    one (as set_frame_time decides per frame); `columns(keep)` for a subset of the frames."""

    def __init__(self, headers: Sequence[FrameHeader]) -> None:
        self.seqs = [h.seq for h in headers]
        times = [h.capture_time for h in headers]
        self.nanos = (
            [round(t * 1e9) for t in times]
            if all(math.isfinite(t) and abs(t) < _MAX_DURATION_S for t in times)
            else None
        )
        walls: list[float | None] = [getattr(h, "wall_time", None) for h in headers]
        placed = [w for w in walls if w is not None and _placeable_wall(w)]
        self.wall_nanos = [round(w * 1e9) for w in placed] if len(placed) == len(walls) else None
        self._all: dict[str, pa.Array] | None = None

    def columns(self, keep: list[int] | None = None) -> dict[str, pa.Array]:
        if keep is None and self._all is not None:
            return self._all

        def pick(values: list[int]) -> list[int]:
            return values if keep is None else [values[i] for i in keep]

        cols = {TIMELINES.frame: _packed(_I64, "q", pick(self.seqs))}
        if self.nanos is not None:
            cols[TIMELINES.capture_time] = _packed(_NANOS, "q", pick(self.nanos))
        if self.wall_nanos is not None:
            cols[TIMELINES.wall_time] = _packed(_STAMP, "q", pick(self.wall_nanos))
        if keep is None:
            self._all = cols
        return cols


def _camera_columns(blobs: Sequence[bytes]) -> dict[rr.ComponentDescriptor, pa.Array]:
    """EncodedImage columns of JPEGs: one Blob (the bytes as they came, never decoded) and a media type per
    row."""
    n = len(blobs)
    data = blobs[0] if n == 1 else b"".join(blobs)
    values = _from_buffers(pa.uint8(), len(data), [None, pa.py_buffer(data)])
    blob = _from_buffers(_BLOB_TYPE, n, [None, _offsets(len(b) for b in blobs)], children=[values])
    return {
        _BLOB: _from_buffers(_BLOBS_TYPE, n, [None, _offsets([1] * n)], children=[blob]),
        _MEDIA_TYPE: _JPEG_TYPE if n == 1 else pa.array(["image/jpeg"] * n, pa.string()),
    }


def event_text(event: Event) -> str:
    """One line saying what happened: kind, lap and time, ranges, detail, data, source."""
    parts: list[str] = [str(event.kind)]
    if event.lap is not None:
        parts.append(f"lap {event.lap}")
    if event.lap_time_s is not None:
        parts.append(f"{event.lap_time_s:.3f} s")
    if event.ranges:
        shown = ", ".join(f"{a}..{b - 1}" if b - a > 1 else f"{a}" for a, b in event.ranges[:20])
        more = f" (+{len(event.ranges) - 20} ranges)" if len(event.ranges) > 20 else ""
        n = sum(b - a for a, b in event.ranges)
        parts.append(f"{n} frame(s) at index {shown}{more}")
    if event.position is not None:
        parts.append(f"at ({event.position[0]:.2f}, {event.position[1]:.2f}) m")
    if event.detail:
        parts.append(f"— {event.detail}")
    if event.data:
        parts.append(" ".join(f"{k}={v}" for k, v in event.data.items()))
    parts.append(f"[{event.source}]")
    return " ".join(parts)


def log_event(
    rec: rr.RecordingStream,
    event: Event | StoredEvent,
    *,
    frame: int | None = None,
    capture_time: float | None = None,
) -> None:
    """One event as a TextLog line on `events`, on the frame timeline at the event's frame seq when it has
    one (else at `frame`, the caller's best frame for it), at its car-clock time (else `capture_time`) and,
    for a stored event, its wall time. A lap with a time also gets a point on `laps/lap_time_s`.

    An event with no frame, no time and no wall time cannot be placed and is not logged (ValueError): a
    timeless log line would be static and overwrite the one before it."""
    seq = event.seq if event.seq is not None else frame
    t = event.time if event.time is not None else capture_time
    wall = getattr(event, "wall_time", None)
    if seq is None and t is None and wall is None:
        raise ValueError(f"{event.kind} event has no frame, time or wall time to place it at")
    set_frame_time(rec, seq, t, wall)
    rec.log(ENTITY.events, rr.TextLog(event_text(event), level=_LEVELS.get(event.kind, rr.TextLogLevel.INFO)))
    if event.kind == EventKind.LAP and event.lap_time_s is not None:
        rec.log(ENTITY.lap_time, rr.Scalars(float(event.lap_time_s)))


def log_markdown(rec: rr.RecordingStream, entity: str, markdown: str) -> None:
    """A static markdown document (the session's metadata, a run's results)."""
    rec.log(entity, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)


def markdown_table(rows: Iterable[Mapping[str, object]], columns: Sequence[str]) -> str:
    """A markdown table of `rows` (missing cells empty; '|' and newlines escaped)."""

    def cell(v: object) -> str:
        if v is None:
            return ""
        text = f"{v:.3f}" if isinstance(v, float) else str(v)
        return text.replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
