"""The link against a real websocket server: hello, frames and acks, replay after a drop, clock sync."""

from __future__ import annotations

import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from car_agent.link import Link, LinkConfig, LinkError, car_ws_url
from car_agent.spool import Spool
from drivelab.core import wire
from tests.car_states import car_state
from tests.unit.car.carside import WireServer

STATE = car_state(armed=False, throttle=0.0, link_ok=False)
JPEG = bytes(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1])


def frame(seq: int) -> bytes:
    h = wire.FrameHeader(seq=seq, capture_time=seq * 0.05, steering=0.0, throttle=0.0, mode="user")
    return wire.encode_frame(h, JPEG)


@pytest.fixture
def server() -> Iterator[WireServer]:
    with WireServer(heartbeat_s=0.05) as s:
        yield s


def make_link(server: WireServer, spool: Spool, dead_after_s: float = 2.0) -> Link:
    cfg = LinkConfig(
        server=server.url,
        token="car-token",
        backoff_initial_s=0.05,
        backoff_max_s=0.2,
        dead_after_s=dead_after_s,
    )

    def hello(offset: float, rtt: float | None) -> wire.Hello:
        return wire.Hello(
            protocol_version=wire.PROTOCOL_VERSION,
            car_id="car-1",
            boot_id="boot-1",
            backend="fake",
            clock_offset_s=offset,
            clock_rtt_s=rtt,
            state=STATE,
        )

    return Link(cfg, spool, car_id="car-1", boot_id="boot-1", hello=hello, on_message=lambda m: None)


def test_car_ws_url() -> None:
    assert car_ws_url("http://127.0.0.1:8000", "a b") == "ws://127.0.0.1:8000/ws/car?token=a%20b"
    assert car_ws_url("https://lab:1/", "t") == "wss://lab:1/ws/car?token=t"
    with pytest.raises(LinkError):
        car_ws_url("ftp://x", "t")


def test_frames_are_sent_acked_and_released(server: WireServer) -> None:
    spool = Spool()
    link = make_link(server, spool)
    link.start()
    try:
        server.wait_for(lambda: server.log.hellos, what="hello")
        assert server.log.hellos[0].car_id == "car-1"
        for seq in range(1, 21):
            spool.add(seq, frame(seq))
            link.notify_frames()
        server.wait_for(lambda: len(spool) == 0 or None, what="all frames acked")
        assert [f.header.seq for f in server.log.frames] == list(range(1, 21))
        assert link.last_heartbeat is not None and time.monotonic() - link.last_heartbeat < 0.5
    finally:
        link.close()


def test_spool_replays_after_a_drop_with_no_loss(server: WireServer) -> None:
    spool = Spool()
    link = make_link(server, spool)
    link.start()
    try:
        server.wait_for(lambda: server.log.hellos, what="hello")
        server.acking.clear()  # frames arrive but are never acknowledged: they stay in the spool
        for seq in range(1, 11):
            spool.add(seq, frame(seq))
        link.notify_frames()
        server.wait_for(lambda: len(server.log.frames) >= 10 or None, what="10 frames")
        server.refusing.set()  # the server goes away for a while
        server.drop_all()
        for seq in range(11, 21):  # the car keeps producing frames while disconnected
            spool.add(seq, frame(seq))
            link.notify_frames()
        time.sleep(0.3)
        assert max(f.header.seq for f in server.log.frames) == 10  # nothing got through meanwhile
        server.acking.set()
        server.refusing.clear()
        server.wait_for(lambda: len(spool) == 0 or None, timeout=10.0, what="spool drained")
        seqs = [f.header.seq for f in server.log.frames]
        assert set(seqs) == set(range(1, 21))  # no loss; duplicates only of frames sent before the drop
        assert sorted({s for s in seqs if seqs.count(s) > 1}) == list(range(1, 11))
        by_seq = {f.header.seq: f.jpeg for f in server.log.frames}
        assert all(by_seq[s] == JPEG for s in by_seq)
        assert server.log.connections >= 2 and len(server.log.hellos) >= 2
    finally:
        link.close()


def test_clock_offset_from_ping_round_trips(server: WireServer) -> None:
    link = make_link(server, Spool())
    link.start()
    try:
        report = server.wait_for(
            lambda: next((m for m in server.log.texts if isinstance(m, wire.ClockReport)), None),
            what="clock report",
        )
        expected = time.time() - time.monotonic()
        assert abs(report.clock_offset_s - expected) < 0.05
        assert 0.0 <= report.clock_rtt_s < 0.1
    finally:
        link.close()


def test_silent_server_is_dialled_again(server: WireServer) -> None:
    link = make_link(server, Spool(), dead_after_s=0.3)
    link.start()
    try:
        server.wait_for(lambda: server.log.hellos, what="hello")
        server.beating.clear()
        server.wait_for(lambda: server.log.connections >= 2 or None, timeout=5.0, what="reconnect")
    finally:
        link.close()


def test_bad_server_message_closes_with_its_code(server: WireServer) -> None:
    link = make_link(server, Spool())
    link.start()
    try:
        server.wait_for(lambda: server.log.hellos, what="hello")
        server.send_raw('{"type": "heartbeat", "server_time": NaN}')
        server.wait_for(lambda: link.stats.bad_messages or None, what="bad message counted")
        server.wait_for(lambda: server.log.connections >= 2 or None, what="reconnect")
    finally:
        link.close()


def test_events_from_many_threads_are_numbered_in_queue_order() -> None:
    # Numbering and queueing under one lock: the server dedups by the highest eseq it has seen, so an
    # event queued after a higher-numbered one would be dropped as a resend (and acked).
    import threading

    from drivelab.core.events import Event, EventKind, EventSource

    link = Link(
        LinkConfig(server="http://127.0.0.1:9", token="t"),
        Spool(),
        car_id="car-1",
        boot_id="boot-1",
        hello=lambda offset, rtt: None,  # type: ignore[arg-type,return-value]
        on_message=lambda m: None,
    )

    def burst() -> None:
        for _ in range(200):
            link.send_event(Event(kind=EventKind.INFO, source=EventSource.CAR))

    threads = [threading.Thread(target=burst) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    eseqs = [e.eseq for e in link.pending_events()]
    assert eseqs == list(range(1, 801))
    link._ack_events(500)
    assert [e.eseq for e in link.pending_events()] == list(range(501, 801))


def test_acks_for_another_car_or_boot_release_nothing(server: WireServer) -> None:
    """A frame_ack or event_ack names its car and boot: one for another boot (an old connection's, a
    confused server's) must not make this car drop frames or events that were never stored."""
    from drivelab.core.events import Event, EventKind, EventSource

    server.acking.clear()
    spool = Spool()
    link = make_link(server, spool)
    link.start()
    try:
        server.wait_for(lambda: server.log.hellos, what="hello")
        for seq in range(1, 6):
            spool.add(seq, frame(seq))
        link.notify_frames()
        link.send_event(Event(kind=EventKind.INFO, source=EventSource.CAR))
        server.wait_for(lambda: len(server.log.frames) >= 5 or None, what="frames sent")
        for car_id, boot_id in (("car-1", "old-boot"), ("car-2", "boot-1")):
            server.send(wire.FrameAck(car_id=car_id, boot_id=boot_id, seq=5))
            server.send(wire.EventAck(car_id=car_id, boot_id=boot_id, eseq=1))
        server.send(wire.Heartbeat(server_time=time.time()))  # processed after the acks above
        time.sleep(0.3)
        assert len(spool) == 5 and len(link.pending_events()) == 1
        server.send(wire.FrameAck(car_id="car-1", boot_id="boot-1", seq=5))
        server.send(wire.EventAck(car_id="car-1", boot_id="boot-1", eseq=1))
        server.wait_for(lambda: (len(spool) == 0 and not link.pending_events()) or None, what="released")
    finally:
        link.close()
