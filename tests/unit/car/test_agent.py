"""The car agent end to end against a protocol-speaking websocket server, with a fake backend."""

from __future__ import annotations

import functools
import hashlib
import itertools
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from car_agent.agent import AgentConfig, CarAgent
from car_agent.link import LinkConfig
from drivelab.core import wire
from drivelab.core.types import Command, Observation
from tests.unit.car.carside import FakeBackend, WireServer
from tests.unit.car.onnx_models import artifact_zip, card_for, mean_model


class Teacher:
    name = "teacher"

    def __call__(self, obs: Observation) -> Command:
        return Command(0.25, 0.35)


@contextmanager
def running(server: WireServer, backend: FakeBackend, **kw: object) -> Iterator[CarAgent]:
    config = AgentConfig(car_id="car-7", backend="fake", **kw)  # type: ignore[arg-type]
    link = LinkConfig(server=server.url, token="t", backoff_initial_s=0.05, backoff_max_s=0.2)
    agent = CarAgent(config, backend, link, teacher=Teacher(), label_from_teacher=True)
    stop = threading.Event()
    thread = threading.Thread(target=agent.run, args=(stop,))
    thread.start()
    try:
        server.wait_for(lambda: server.log.hellos, what="hello")
        yield agent
    finally:
        stop.set()
        thread.join(5.0)
        assert not thread.is_alive()


def test_commands_round_trip_with_acks_and_state() -> None:
    with WireServer() as server, running(server, FakeBackend()) as agent:
        hello = server.log.hellos[0]
        assert (hello.car_id, hello.boot_id, hello.protocol_version) == (
            "car-7",
            agent.boot_id,
            wire.PROTOCOL_VERSION,
        )
        assert "teacher" in hello.capabilities
        ack = server.command(wire.SetThrottle(throttle=0.4), "c1")
        assert ack.ok and ack.state is not None and ack.state.throttle == 0.4
        ack = server.command(wire.SetTrim(steering_trim=-0.05), "c2")
        assert ack.ok and ack.state is not None and ack.state.steering_trim == -0.05
        ack = server.command(wire.SetDelay(artificial_delay_ms=100), "c3")
        assert ack.ok and ack.state is not None and ack.state.artificial_delay_ms == pytest.approx(100)
        assert agent.loop.delay.artificial_delay_s == pytest.approx(0.1)
        ack = server.command(wire.SetMode(mode="pilot_steering"), "c4")
        assert not ack.ok and ack.error is not None and "model" in ack.error
        ack = server.command(wire.SetMode(mode="teacher"), "c5")
        assert ack.ok and ack.state is not None and ack.state.mode == "teacher"
        ack = server.command(wire.Arm(), "c6")
        assert ack.ok and ack.state is not None and ack.state.armed
        ack = server.command(wire.EStop(), "c7")
        assert ack.ok and ack.state is not None and ack.state.estopped and not ack.state.armed
        ack = server.command(wire.Record(on=True, session_id="s1"), "c8")
        assert ack.ok and ack.state is not None and ack.state.recording
        ack = server.command(wire.Reset(), "c9")
        assert ack.ok and agent.guard.backend.resets == 1  # type: ignore[attr-defined]
        ack = server.command(wire.SetPilotOptions(pipelined=True, compute="nominal"), "c10")
        assert ack.ok and agent.loop.delay.pipelined and agent.loop.delay.compute == "nominal"
        ack = server.command(wire.SetPilotOptions(shadow=True), "c11")
        assert not ack.ok  # no model to run in shadow


def test_frames_carry_teacher_label_latency_and_mode() -> None:
    backend = FakeBackend()
    with WireServer() as server, running(server, backend, mode="teacher", armed_at_start=True):
        server.wait_for(lambda: len(server.log.frames) >= 10 or None, what="10 frames")
        frames = list(server.log.frames)
        h = frames[-1].header
        assert h.mode == "teacher" and h.label == 0.25 and h.pilot_steering == 0.25
        assert (h.steering, h.throttle) == (0.25, 0.35)  # armed: the teacher's command was applied
        assert h.latency_ms is not None and 0.0 <= h.latency_ms < 50.0
        assert h.speed == 0.5
        seqs = [f.header.seq for f in frames]
        assert seqs == sorted(set(seqs))
        gaps = [b.header.capture_time - a.header.capture_time for a, b in itertools.pairwise(frames)]
        assert 0.03 < sorted(gaps)[len(gaps) // 2] < 0.07  # 20 Hz


def test_user_pilot_follows_drive_messages_and_centres_when_they_stop() -> None:
    backend = FakeBackend()
    with WireServer() as server, running(server, backend, armed_at_start=True, user_timeout_s=0.2):
        for _ in range(6):
            server.send(wire.Drive(steering=-0.3, throttle=0.2))
            time.sleep(0.05)
        assert backend.last() == Command(-0.3, 0.2)
        time.sleep(0.35)
        assert backend.last() == Command(0.0, 0.0)


def test_dropped_link_stops_the_car_within_half_a_second_and_needs_re_arming() -> None:
    backend = FakeBackend()
    with (
        WireServer(heartbeat_s=0.05) as server,
        running(server, backend, mode="teacher", armed_at_start=True),
    ):
        server.wait_for(lambda: backend.last() == Command(0.25, 0.35) or None, what="driving")
        server.refusing.set()
        t_drop = time.monotonic()
        server.drop_all()
        server.wait_for(lambda: backend.last() == Command(0.0, 0.0) or None, timeout=2.0, what="stop")
        with backend.lock:
            stop_at = next(t for t, c in backend.applied if t >= t_drop and c == Command(0.0, 0.0))
        assert stop_at - t_drop <= 0.25  # a known close stops at once, not when the watchdog fires (~0.45 s)
        server.refusing.clear()
        server.wait_for(lambda: len(server.log.hellos) >= 2 or None, timeout=5.0, what="reconnect")
        time.sleep(0.2)
        assert backend.last() == Command(0.0, 0.0)  # link back, but not re-armed
        report = server.wait_for(
            lambda: next(
                (m for m in server.log.texts if isinstance(m, wire.Event) and m.kind == "watchdog"), None
            ),
            what="watchdog event",
        )
        assert "link lost" in report.detail
        ack = server.command(wire.Arm(), "re-arm")
        assert ack.ok
        server.wait_for(lambda: backend.last() == Command(0.25, 0.35) or None, what="driving again")


def test_model_push_hot_swaps_and_a_bad_push_keeps_the_old_model() -> None:
    good = mean_model("NHWC", 1, 120, 160)  # steering = mean pixel / 255
    other = mean_model("NHWC", 1, 60, 160)
    backend = FakeBackend(size=(120, 160))
    with WireServer() as server, running(server, backend, armed_at_start=True, throttle=0.2) as agent:
        server.files["/models/m1.zip"] = artifact_zip(good, card_for(good, model_id="m1"))
        server.file_token = "t"  # the car's token, which the agent downloads with
        sha = hashlib.sha256(good).hexdigest()
        load = wire.LoadModel(model_id="m1", url="/models/m1.zip", sha256=sha)
        server.send(wire.CommandMessage(id="L1", command=load))
        ack = server.wait_for(lambda: server._ack("L1"), timeout=10.0, what="load ack")
        assert ack.ok and ack.state is not None and ack.state.model_id == "m1"
        assert server.command(wire.SetMode(mode="pilot_steering"), "M1").ok
        n = len(server.log.frames)
        server.wait_for(lambda: len(server.log.frames) > n + 5 or None, what="piloted frames")
        h = server.log.frames[-1].header
        assert h.mode == "pilot_steering"
        assert h.pilot_steering == pytest.approx((h.seq % 256) / 255, abs=1e-3)
        assert h.throttle == pytest.approx(0.2)
        # pushes that fail (wrong checksum, another host) are refused; the car keeps driving the old model
        bad = wire.LoadModel(model_id="m2", url="/models/m1.zip", sha256=hashlib.sha256(other).hexdigest())
        elsewhere = wire.LoadModel(model_id="m3", url="http://198.51.100.7/m.zip", sha256=sha)
        for cid, cmd, why in (("L2", bad, "sha256"), ("L3", elsewhere, "not on the server")):
            server.send(wire.CommandMessage(id=cid, command=cmd))
            ack = server.wait_for(functools.partial(server._ack, cid), timeout=10.0, what="refusal")
            assert not ack.ok and ack.error is not None and why in ack.error
        assert agent.state().model_id == "m1" and agent.state().mode == "pilot_steering"
        assert not server.command(wire.SetMode(mode="pilot"), "M2").ok  # m1 predicts no throttle


def test_artificial_delay_shows_in_every_frames_latency() -> None:
    backend = FakeBackend()
    with WireServer() as server, running(server, backend, mode="teacher", armed_at_start=True):
        assert server.command(wire.SetDelay(artificial_delay_ms=120), "d1").ok
        n = len(server.log.frames)
        server.wait_for(lambda: len(server.log.frames) > n + 8 or None, what="delayed frames")
        delayed = [f.header for f in server.log.frames[n + 2 :]]
        assert all(h.latency_ms is not None and 120.0 <= h.latency_ms < 170.0 for h in delayed)
        steps = [b.capture_time - a.capture_time for a, b in itertools.pairwise(delayed)]
        assert min(steps) >= 0.12  # one frame at a time: the next capture waits for the delayed apply


def test_agent_config_is_validated() -> None:
    for bad in ({"throttle": 1.5}, {"heartbeat_timeout_s": 0.0}, {"mode": "turbo"}, {"spool_frames": 0}):
        with pytest.raises(ValueError):
            AgentConfig(car_id="c", backend="fake", **bad)  # type: ignore[arg-type]
