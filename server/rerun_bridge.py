"""The Rerun bridge: every car's live stream logged to Rerun, off the event loop, never slowing a car.

The hub calls the bridge's listeners on the event loop for each new frame and event; they only append to a
bounded queue (the oldest frame is dropped, and counted, when it is full: the recorder's frames are what
matters, a slow viewer only sees gaps). One logger thread drains the queue and logs through the one layout
(`drivelab.viz.layout`) into one recording per car boot (recording id `<car>-<boot>`, application id
`drivelab`, so the viewer shares one blueprint), whose sinks are the server's gRPC proxy
(server/rerun_viewer.py) and, with `rerun_save_dir`, an .rrd file. Each round of the thread logs every
car's waiting frames column-wise, one chunk per entity for all of them, handed to the SDK in one call
(`layout.log_frames`): they bypass the SDK's batcher and its flush tick, so a frame reaches the viewer as soon
as it is logged, one frame or forty. A round starts at most every ROUND_S (20 ms), so frames arriving faster
share one wake-up of the thread; one car's frames 50 ms apart never wait.

An ended recording is not freed by dropping it: the SDK keeps every recording (its batcher and sink threads,
its buffers) until `flush_and_cleanup_orphaned_recordings`, which blocks until *every* live recording has
flushed, for ever on a frozen viewer. So an ended boot goes to `layout.release`, whose one reaper thread (per
process, shared with the .rrd exports) runs that sweep, and the logger thread never waits on it (without it
each car boot left 4 threads and ~1.5 MB behind).

Per entity, a recording's frames reach its sinks in the order they were logged: frames only ever go as chunks,
in order. (An earlier shape logged a lone frame row-wise, held in the batcher up to its flush tick, and a
backlog column-wise: the backlog then overtook the frame before it unless the batcher was flushed between.)
Events are rows through the batcher (a TextLog line on its frame's timeline), flushed right after the round
logs them; the batcher's own tick (ROW_FLUSH_TICK_S) is a safety net.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import rerun as rr

from drivelab.core.events import Event
from drivelab.core.wire import FrameHeader
from drivelab.viz import layout
from server.budget import LogLimiter
from server.hub import CarHub
from server.rerun_models import RerunCarPublic, RerunStatsPublic
from server.rerun_viewer import RerunEndpoint, RerunViewerProcess, check_rerun_exposure
from server.settings import ServerSettings

log = logging.getLogger(__name__)

DEFAULT_QUEUE_FRAMES = 2000  # 1 s of 100 cars at 20 Hz; ~10 MB of 160x120 JPEGs
EVENT_QUEUE = 10_000  # events are few and matter (laps): their own queue, never pushed out by frames
FLUSH_TIMEOUT_S = 2.0  # a recording's last data at the end of a boot: a stalled viewer is waited on no longer
# The batcher's tick only carries rows the thread did not flush itself (it flushes after events and a new
# recording's styling): frames go past the batcher. A 50 ms tick cost each car's batcher thread 20 wake-ups a
# second for nothing: 2.8 against 1.4 ms CPU per car-second at one car (its thread's schedstat, 2 cores).
ROW_FLUSH_TICK_S = 0.5
# A round of the logger thread starts at most this often: frames arriving faster (cars out of step, 200 frames
# a second at 10 cars) are gathered and logged in one wake-up, whose first work runs cold on this machine
# (~0.3-0.5 ms of CPU). One car at 20 Hz (a frame per 50 ms) never waits; a gathered frame waits < 20 ms.
# `benchmarks/rerun.py --stagger`, 10 cars: ~18 ms CPU per car-second with it, 22-28 without (p50 11 vs 2 ms).
ROUND_S = 0.02


@dataclass(frozen=True)
class _FrameItem:
    car_id: str
    boot_id: str
    header: FrameHeader
    jpeg: bytes


@dataclass(frozen=True)
class _EventItem:
    car_id: str
    boot_id: str
    event: Event


@dataclass
class CarStream:
    """One car's current recording and what was logged to it."""

    car_id: str
    boot_id: str
    recording_id: str
    rec: rr.RecordingStream
    started: float = field(default_factory=time.time)
    frames: int = 0
    events: int = 0
    last_seq: int | None = None
    last_capture_time: float | None = None
    path: Path | None = None


JpegLookup = Callable[[str], tuple[str, bytes] | None]  # car_id -> (boot_id, JPEG) of its newest frame


class RerunBridge:
    """Hub listeners -> bounded queue -> one logger thread -> one Rerun recording per car boot."""

    def __init__(
        self,
        grpc_url: str | None,
        latest_jpeg: JpegLookup,
        *,
        queue_frames: int = DEFAULT_QUEUE_FRAMES,
        save_dir: Path | None = None,
    ) -> None:
        self.grpc_url = grpc_url
        self.latest_jpeg = latest_jpeg
        self.save_dir = save_dir
        self.queue_frames = queue_frames
        self._frames: deque[_FrameItem] = deque(maxlen=queue_frames)
        self._events: deque[_EventItem] = deque(maxlen=EVENT_QUEUE)
        # A token per wake-up owed to the logger thread; `_signalled` keeps it at most one. A C-level queue:
        # its get() is the cheapest hand-off between threads (a threading.Event's wait is Python-level, ~15 us
        # more per frame at one car, where every frame is a wake-up).
        self._wake: queue.SimpleQueue[None] = queue.SimpleQueue()
        self._signalled = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.streams: dict[str, CarStream] = {}  # car_id -> its current recording (logger thread only)
        self.dropped_frames = 0
        self.dropped_events = 0
        self.logged_frames = 0
        self.logged_events = 0
        self.failures = 0
        self.cpu_s = 0.0  # the logger thread's CPU time (time.thread_time)
        self._log = LogLimiter(log)

    # ---- on the event loop: only appends ------------------------------------------------------------

    def on_frame(self, car_id: str, header: FrameHeader) -> None:
        """Hub frame listener: queue the frame (with the JPEG the hub just made the car's latest)."""
        latest = self.latest_jpeg(car_id)
        if latest is None:
            return
        boot_id, jpeg = latest
        self.offer_frame(car_id, boot_id, header, jpeg)

    def offer_frame(self, car_id: str, boot_id: str, header: FrameHeader, jpeg: bytes) -> None:
        """Queue one frame; when the queue is full the oldest frame is dropped (counted), never waited on."""
        if len(self._frames) >= self.queue_frames:
            self.dropped_frames += 1
        self._frames.append(_FrameItem(car_id, boot_id, header, jpeg))
        self._signal()

    def offer_event(self, car_id: str, boot_id: str, event: Event) -> None:
        if len(self._events) >= EVENT_QUEUE:
            self.dropped_events += 1
        self._events.append(_EventItem(car_id, boot_id, event))
        self._signal()

    def _signal(self) -> None:
        """Wake the logger thread, unless a wake-up is already on its way (the thread clears the flag, then
        drains: what was queued while the flag was set is in that round)."""
        if not self._signalled:
            self._signalled = True
            self._wake.put(None)

    def event_listener(self, boot_of: Callable[[str], str]) -> Callable[[str, Event], None]:
        """Hub event listener; boot_of(car_id) names the car's current boot (its recording)."""

        def on_event(car_id: str, event: Event) -> None:
            self.offer_event(car_id, boot_of(car_id), event)

        return on_event

    @property
    def queue_depth(self) -> int:
        return len(self._frames)

    # ---- the logger thread ---------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="rerun-bridge", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Log what is queued, end every recording (an .rrd file gets its footer) and stop the thread."""
        self._stop.set()
        self._wake.put(None)
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("Rerun bridge: the logger thread did not stop within %.0f s", timeout_s)
            self._thread = None
        # the reaper's sweep frees the recordings just ended; a frozen viewer holds it (a daemon thread)
        layout.REAPER.wait_idle(FLUSH_TIMEOUT_S)

    def _run(self) -> None:
        try:
            last_round = -ROUND_S
            while True:
                self._wake.get()
                if (gather := last_round + ROUND_S - time.monotonic()) > 0 and not self._stop.is_set():
                    time.sleep(gather)
                self._signalled = False
                last_round = time.monotonic()
                self._drain()  # updates cpu_s
                if self._stop.is_set() and not self._frames and not self._events:
                    break
        finally:
            for stream in list(self.streams.values()):
                self._close(stream)
            self.streams.clear()
            self.cpu_s = time.thread_time()

    def _drain(self) -> None:
        while self._frames or self._events:
            batch: dict[tuple[str, str], list[_FrameItem]] = {}
            for _ in range(len(self._frames)):
                try:
                    item = self._frames.popleft()
                except IndexError:
                    break
                batch.setdefault((item.car_id, item.boot_id), []).append(item)
            for (car_id, boot_id), items in batch.items():
                try:
                    self._log_frames(car_id, boot_id, items)
                except Exception as exc:  # a bad value or a Rerun failure: those frames, not the thread
                    self._failed(car_id, exc, len(items))
            with_events: set[str] = set()
            while self._events:
                try:
                    ev = self._events.popleft()
                except IndexError:
                    break
                try:
                    self._log_event(ev)
                    with_events.add(ev.car_id)
                except Exception as exc:
                    self._failed(ev.car_id, exc, 1)
            for car_id in with_events:  # events are rows: on to the sinks now, not at the batcher's tick
                if (stream := self.streams.get(car_id)) is not None:
                    try:
                        stream.rec.flush(timeout_sec=0.0)  # starts the flush, waits on nothing
                    except Exception as exc:
                        self._failed(car_id, exc, 0)
            self.cpu_s = time.thread_time()  # per round: a long backlog still shows its cost

    def _failed(self, car_id: str, exc: Exception, n: int) -> None:
        self.failures += n
        self._log.warning("Rerun bridge: logging car %s failed: %r", car_id, exc)

    def _stream(self, car_id: str, boot_id: str) -> CarStream:
        stream = self.streams.get(car_id)
        if stream is not None and stream.boot_id == boot_id:
            return stream
        if stream is not None:
            self._close(stream)  # a new boot: the old recording ends (and its file gets its footer)
            del self.streams[car_id]
            stream = None  # its last reference: the SDK now counts it orphaned, and the reaper frees it
        recording_id = f"{car_id}-{boot_id}" if boot_id else car_id
        rec = layout.new_recording(layout.APPLICATION_ID, recording_id, flush_tick_s=ROW_FLUSH_TICK_S)
        sinks: list[rr.GrpcSink | rr.FileSink] = []
        if self.grpc_url is not None:
            sinks.append(rr.GrpcSink(self.grpc_url))
        path = None
        if self.save_dir is not None:
            self.save_dir.mkdir(parents=True, exist_ok=True)
            path = self.save_dir / f"{_safe(recording_id)}.rrd"
            sinks.append(rr.FileSink(path))
        if sinks:
            layout.set_sinks(rec, sinks, blueprint=layout.blueprint())
        rec.send_recording_name(car_id)
        layout.log_markdown(
            rec,
            layout.ENTITY.session,
            f"# {car_id}\n\nLive from the drivelab server.\n\n"
            f"- boot: `{boot_id or 'unknown'}`\n- recording: `{recording_id}`\n"
            f"- started: {time.strftime('%Y-%m-%d %H:%M:%S')}\n",
        )
        rec.flush(timeout_sec=0.0)  # the styling and markdown rows on to the sinks now, not at the tick
        stream = CarStream(car_id, boot_id, recording_id, rec, path=path)
        self.streams[car_id] = stream
        log.info("Rerun bridge: car %s recording %s", car_id, recording_id)
        return stream

    def _log_frames(self, car_id: str, boot_id: str, items: list[_FrameItem]) -> None:
        stream = self._stream(car_id, boot_id)
        # one chunk per entity for all of the car's waiting frames, sent at once (see layout.log_frames)
        layout.log_frames(stream.rec, [i.header for i in items], [i.jpeg for i in items])
        last = items[-1].header
        stream.frames += len(items)
        stream.last_seq = last.seq
        stream.last_capture_time = last.capture_time
        self.logged_frames += len(items)

    def _log_event(self, item: _EventItem) -> None:
        stream = self._stream(item.car_id, item.boot_id)
        layout.log_event(stream.rec, item.event, frame=stream.last_seq, capture_time=stream.last_capture_time)
        stream.events += 1
        self.logged_events += 1

    def _close(self, stream: CarStream) -> None:
        with contextlib.suppress(Exception):  # a stalled or absent viewer: its data is lost, not waited on
            stream.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        try:
            layout.release(stream.rec)  # freed by the reaper once the stream is dropped
        except Exception as exc:
            self._log.warning("Rerun bridge: closing %s failed: %r", stream.recording_id, exc)

    def stats(self) -> RerunStatsPublic:
        """Queue depth, drops and what was logged (read from any thread: plain counters)."""
        return RerunStatsPublic(
            queue_depth=self.queue_depth,
            queue_capacity=self.queue_frames,
            dropped_frames=self.dropped_frames,
            dropped_events=self.dropped_events,
            logged_frames=self.logged_frames,
            logged_events=self.logged_events,
            failures=self.failures,
            logger_cpu_s=round(self.cpu_s, 4),
        )

    def cars(self) -> list[RerunCarPublic]:
        """Each car's current recording and what was logged to it."""
        return [
            RerunCarPublic(
                car_id=s.car_id,
                recording_id=s.recording_id,
                frames=s.frames,
                events=s.events,
                last_seq=s.last_seq,
                started=s.started,
            )
            for s in list(self.streams.values())
        ]


class RerunService:
    """The server's Rerun: the viewer process (gRPC proxy + web viewer) and the bridge feeding it."""

    def __init__(self, viewer: RerunViewerProcess, endpoint: RerunEndpoint, bridge: RerunBridge) -> None:
        self.viewer = viewer
        self.endpoint = endpoint
        self.bridge = bridge

    @classmethod
    def start(cls, settings: ServerSettings, hub: CarHub) -> RerunService:
        """Check the bind (RerunExposureError) and ports (RerunPortError), start the viewer process, and
        subscribe the bridge to the hub. Raises instead of serving half: a failure here stops the server."""
        for warning in check_rerun_exposure(settings.host, settings.rerun_allow_remote):
            log.warning(warning)
        viewer = RerunViewerProcess(
            settings.host,
            settings.rerun_grpc_port,
            settings.rerun_web_port,
            memory_limit=settings.rerun_memory_limit,
        )
        endpoint = viewer.start()

        def latest_jpeg(car_id: str) -> tuple[str, bytes] | None:
            link = hub.cars.get(car_id)
            live = link.latest if link is not None else None
            return (live.boot_id, live.jpeg) if live is not None else None

        def boot_of(car_id: str) -> str:
            link = hub.cars.get(car_id)
            return link.boot_id if link is not None else ""

        bridge = RerunBridge(
            endpoint.grpc_url,
            latest_jpeg,
            queue_frames=settings.rerun_queue_frames,
            save_dir=settings.rerun_save_dir,
        )
        bridge.start()
        hub.add_frame_listener(bridge.on_frame)
        hub.add_event_listener(bridge.event_listener(boot_of))
        return cls(viewer, endpoint, bridge)

    def close(self) -> None:
        """End every recording (flushing what is queued), then stop the viewer process."""
        self.bridge.stop()
        self.viewer.stop()


def _safe(name: str) -> str:
    """A file name from a recording id (car ids and boot ids are already tame; this keeps it so)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
