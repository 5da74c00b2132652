"""The live lap tracker: follows every car through the hub's listeners and keeps each car's lap stream.

A car's live stream is the lap-relevant events (`laps.LAP_EVENT_KINDS`) the hub has seen for it since its
recording state last changed: while it records, exactly the events of its session (so the live table and
`GET /api/sessions/{id}/laps` agree); while it does not, the events since it stopped recording or since this
server started (stored nowhere, shown all the same). The table is derived from that stream with
`laps.derive_laps`, like a session's; nothing else is kept. After a server restart mid-session the live
table starts again from the restart, the session's table (read from disk) still has every lap.

For other server parts (the lap-time tuner): `tracker.subscribe(fn)` calls `fn(car_id, lap_record)` on the
event loop once for every lap completed by a new crossing of the car's table source (the record as derived at
that moment: a later reject or split is not sent again; `tracker.table(car_id)` has the current table). It
must not block; one that raises is logged and skipped. `subscribe` returns the function that unsubscribes.
"""

from __future__ import annotations

import bisect
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from drivelab.core import wire
from drivelab.core.events import Event, EventKind, EventSource, StoredEvent
from server.budget import LogLimiter
from server.hub import CarHub
from server.laps import (
    LAP_EVENT_KINDS,
    FrameFacts,
    LapRecord,
    LapSettings,
    LapTable,
    derive_laps,
    event_segment,
)

log = logging.getLogger(__name__)

# A live stream keeps the newest this many lap-related events (hours of laps; a session's table keeps all):
# the table is derived on the event loop, ~25 us per event.
MAX_STREAM_EVENTS = 5_000
LIVE_LAPS_LISTED = 200  # laps a live table lists by default (its statistics cover every lap of the stream)
FRAME_RING = 2_400  # recent frames kept per car boot for the lap records' battery (2 min at 20 Hz)
BOOTS_KEPT = 2

LapListener = Callable[[str, LapRecord], None]  # (car_id, the lap just completed)


@dataclass(frozen=True)
class Placement:
    """Where and when an operator's event happened: the car's latest frame."""

    segment: str  # the car's boot
    seq: int
    time: float  # its capture time (car clock)
    position: tuple[float, float] | None


@dataclass
class _Stream:
    session_id: str | None
    initial: LapSettings
    events: list[Event] = field(default_factory=list)
    appended: int = 0  # events ever appended: with the source and limit, the key of the cached table
    cache: dict[tuple[int, int, EventSource | None, int | None], LapTable] = field(default_factory=dict)


@dataclass
class _Ring:
    seqs: list[int] = field(default_factory=list)
    facts: list[FrameFacts] = field(default_factory=list)


@dataclass
class _Frames:
    """A car's recent frames per boot (the newest FRAME_RING of each of its last BOOTS_KEPT boots)."""

    boots: dict[str, _Ring] = field(default_factory=dict)
    latest: str | None = None
    added: int = 0  # frames ever added: part of the cached table's key (a lap's battery comes from one)

    def add(self, boot: str, h: wire.FrameHeader) -> None:
        ring = self.boots.get(boot)
        if ring is None or (ring.seqs and h.seq <= ring.seqs[-1]):
            ring = self.boots[boot] = _Ring()
            while len(self.boots) > BOOTS_KEPT:
                del self.boots[next(iter(self.boots))]
        self.latest = boot
        self.added += 1
        ring.seqs.append(h.seq)
        pose = (h.pose[0], h.pose[1]) if h.pose is not None else None
        ring.facts.append(FrameFacts(h.seq, h.capture_time, h.battery_v, pose))
        if len(ring.seqs) > 2 * FRAME_RING:
            del ring.seqs[:-FRAME_RING], ring.facts[:-FRAME_RING]

    def at_seq(self, segment: str | None, seq: int) -> FrameFacts | None:
        ring = self.boots.get(segment if segment is not None else (self.latest or ""))
        if ring is None:
            return None
        k = bisect.bisect_right(ring.seqs, seq) - 1
        return ring.facts[k] if k >= 0 else None


class LapTracker:
    """Each car's live lap stream and table; lap-completed notifications for other server parts."""

    def __init__(self, hub: CarHub) -> None:
        self.hub = hub
        self._streams: dict[str, _Stream] = {}
        self._frames: dict[str, _Frames] = {}
        self._listeners: list[LapListener] = []
        self._log = LogLimiter(log)  # a listener failing on every lap cannot flood the log
        hub.add_event_listener(self._on_event)
        hub.add_frame_listener(self._on_frame)

    def subscribe(self, listener: LapListener) -> Callable[[], None]:
        """Call listener(car_id, lap) for each lap a car completes; returns the unsubscribe function."""
        self._listeners.append(listener)
        return lambda: self._listeners.remove(listener) if listener in self._listeners else None

    def table(
        self, car_id: str, source: EventSource | None = None, limit: int | None = LIVE_LAPS_LISTED
    ) -> LapTable:
        """The car's live lap table (empty for a car the tracker has seen nothing of), listing the newest
        `limit` laps. Derived once per new event (and source and limit): dashboards asking after every lap
        share it."""
        stream = self._stream(car_id)
        frames = self._frames.get(car_id)
        key = (stream.appended, frames.added if frames is not None else 0, source, limit)
        table = stream.cache.get(key)
        if table is None:
            table = derive_laps(
                stream.events,
                initial=stream.initial,
                frames=frames.at_seq if frames is not None else None,
                source=source,
                limit=limit,
            )
            stream.cache = {k: v for k, v in stream.cache.items() if k[:2] == key[:2]}
            stream.cache[key] = table
        return table

    def event_segment(self, car_id: str, index: int) -> str | None:
        """The car boot of the live stream's event at `index` (an event_index of the car's table)."""
        events = self._stream(car_id).events
        return event_segment(events[index]) if 0 <= index < len(events) else None

    def placement(self, car_id: str) -> Placement | None:
        """The car's latest frame as the place of an operator's event (None before its first frame)."""
        link = self.hub.cars.get(car_id)
        live = link.latest if link is not None else None
        if live is None:
            return None
        h = live.header
        pose = (h.pose[0], h.pose[1]) if h.pose is not None else None
        return Placement(segment=live.boot_id, seq=h.seq, time=h.capture_time, position=pose)

    # ---- hub listeners (on the event loop: cheap, never blocking) ---------------------------------------

    def _stream(self, car_id: str) -> _Stream:
        """The car's stream, started afresh when its recording session changed (started or stopped)."""
        active = self.hub.recorder.active.get(car_id)
        session_id = active.session_id if active is not None else None
        stream = self._streams.get(car_id)
        if stream is None or stream.session_id != session_id:
            stream = _Stream(session_id, self._settings_now(car_id))
            self._streams[car_id] = stream
        return stream

    def _settings_now(self, car_id: str) -> LapSettings:
        link = self.hub.cars.get(car_id)
        st = link.state if link is not None else None
        if st is None:
            return LapSettings()
        return LapSettings(
            mode=st.mode,
            model_id=st.model_id,
            throttle=st.throttle_in_force(),  # what a session started now stores (server.recorder)
            teacher_speed_m_s=st.teacher_speed_in_force(),
            artificial_delay_ms=st.artificial_delay_ms,
        )

    def _on_frame(self, car_id: str, header: wire.FrameHeader) -> None:
        frames = self._frames.get(car_id)
        if frames is None:
            frames = self._frames[car_id] = _Frames()
        link = self.hub.cars.get(car_id)
        frames.add(link.boot_id if link is not None else "", header)

    def _on_event(self, car_id: str, event: Event) -> None:
        if event.kind not in LAP_EVENT_KINDS:
            return
        link = self.hub.cars.get(car_id)
        if event.eseq is not None and not isinstance(event, StoredEvent) and link is not None:
            # a car's event names no boot on the wire: the live table needs it to keep boots apart, as the
            # session's stored events do
            event = StoredEvent(**event.model_dump(), wall_time=time.time(), segment=link.boot_id)
        stream = self._stream(car_id)
        stream.events.append(event)
        stream.appended += 1
        if len(stream.events) > MAX_STREAM_EVENTS:
            cut = len(stream.events) - MAX_STREAM_EVENTS
            for old in stream.events[:cut]:  # the settings they changed stay in force for the laps kept
                stream.initial = stream.initial.after(old)
            del stream.events[:cut]
        if event.kind != EventKind.LAP or not self._listeners:
            return
        table = self.table(car_id)
        done = table.laps[-1] if table.laps else None
        if done is None or done.event_index != len(stream.events) - 1:
            return  # another source's crossing, or the start line
        for fn in list(self._listeners):
            try:
                fn(car_id, done)
            except Exception as exc:
                self._log.warning("lap listener %r failed on car %s: %r", fn, car_id, exc)
