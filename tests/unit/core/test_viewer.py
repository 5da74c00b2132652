"""The viewer protocol: typed messages both ways, the car protocol's binary framing, clear refusals."""

from __future__ import annotations

import json

import pytest

from drivelab.core import viewer, wire
from drivelab.core.events import Event, EventKind, EventSource

JPEG = b"\xff\xd8" + bytes(100) + b"\xff\xd9"


def test_message_type_names_come_from_the_unions() -> None:
    assert set(viewer.VIEWER_SERVER_TYPES) == {"frame", "cars", "event", "error"}
    assert set(viewer.VIEWER_CLIENT_TYPES) == {"drive", "estop"}


def test_browser_messages_are_validated() -> None:
    ok = viewer.decode_viewer_message(
        json.dumps({"type": "drive", "car_id": "c", "steering": 0.5, "throttle": -1})
    )
    assert isinstance(ok, viewer.DriveMessage) and ok.steering == 0.5 and ok.throttle == -1.0
    assert isinstance(viewer.decode_viewer_message('{"type": "estop", "car_id": "c"}'), viewer.EStopMessage)
    for bad, error in (
        ("nope", wire.MalformedMessage),
        ("[]", wire.MalformedMessage),
        ('{"type": "cars", "cars": []}', wire.UnknownMessageType),  # a server->browser type
        ('{"type": "estop"}', wire.InvalidValue),
        ('{"type": "drive", "car_id": "c", "steering": 2, "throttle": 0}', wire.InvalidValue),
        ('{"type": "drive", "car_id": "c", "steering": NaN, "throttle": 0}', wire.WireError),
        ('{"type": "estop", "car_id": "c", "extra": 1}', wire.InvalidValue),
        (json.dumps({"type": "estop", "car_id": "c", "pad": "x" * 5000}), wire.OversizedMessage),
        (b"\x00binary", wire.MalformedMessage),
    ):
        with pytest.raises(error):
            viewer.decode_viewer_message(bad)


def test_live_frames_use_the_car_framing_and_carry_the_car_header_as_is() -> None:
    h = wire.FrameHeader(seq=7, capture_time=1.5, steering=0.25, throttle=0.4, label=0.2, mode="teacher")
    vf = viewer.ViewerFrame(
        **h.model_dump(), car_id="sim-1", boot_id="b1", fps=19.5, recording_frames=None, server_time=9.0
    )
    data = viewer.encode_viewer_frame(vf, JPEG)
    assert data[:4] == wire.FRAME_MAGIC and data[4] == wire.PROTOCOL_VERSION
    back, jpeg = viewer.decode_viewer_frame(data)
    assert back == vf and jpeg == JPEG
    assert (
        wire.FrameHeader(
            **back.model_dump(exclude={"car_id", "boot_id", "fps", "recording_frames", "server_time"})
        )
        == h
    )
    with pytest.raises(wire.VersionMismatch):
        viewer.decode_viewer_frame(data[:4] + bytes([wire.PROTOCOL_VERSION + 1]) + data[5:])


def test_server_messages_round_trip() -> None:
    event = Event(kind=EventKind.LAP, source=EventSource.SIM, lap=3, lap_time_s=14.2, seq=300)
    for msg in (
        viewer.EventMessage(car_id="c", event=event),
        viewer.ErrorMessage(detail="e-stop not delivered"),
        viewer.CarsMessage(cars=[]),
    ):
        assert viewer.decode_viewer_server_message(viewer.encode_viewer_message(msg)) == msg
