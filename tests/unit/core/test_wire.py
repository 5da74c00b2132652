"""The wire protocol: round trips in both directions and a specific error (with close code) for bad input."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest

from drivelab.core import wire
from tests.car_states import car_state

JPEG = bytes(cv2.imencode(".jpg", np.full((12, 16, 3), 90, np.uint8))[1])


def state(**kw: object) -> wire.CarState:
    return car_state(mode="teacher", **kw)


def header(**kw: object) -> wire.FrameHeader:
    base: dict[str, object] = dict(
        seq=7,
        capture_time=12.5,
        steering=0.25,
        throttle=0.4,
        pilot_steering=0.3,
        pilot_throttle=0.4,
        label=0.2,
        mode="teacher",
        compute_ms=1.5,
        latency_ms=3.25,
        speed=1.1,
        pose=(1.0, -2.0, 0.5),
    )
    base.update(kw)
    return wire.FrameHeader.model_validate(base)


def hello_dict(**kw: object) -> dict[str, object]:
    base: dict[str, object] = dict(
        type="hello",
        protocol_version=wire.PROTOCOL_VERSION,
        car_id="car-1",
        boot_id="b0a1",
        backend="sim",
        capabilities=["teacher", "onnx"],
        model_id=None,
        clock_offset_s=1.7e9,
        clock_rtt_s=None,
        state=state().model_dump(),
    )
    base.update(kw)
    return base


def test_frame_round_trip_keeps_header_and_jpeg_bytes() -> None:
    data = wire.encode_frame(header(), JPEG)
    assert data[:4] == wire.FRAME_MAGIC
    frame = wire.decode_car_message(data)
    assert isinstance(frame, wire.Frame)
    assert frame.header == header()
    assert frame.jpeg == JPEG


def test_car_text_messages_round_trip() -> None:
    msgs: list[wire.CarTextMessage] = [
        wire.Hello.model_validate(hello_dict()),
        wire.Event(kind="lap", source="sim", time=3.0, seq=40, lap=2, lap_time_s=14.5, position=(0.1, 0.2)),
        wire.Ack(command_id="c-1", ok=False, error="no such model", state=state(armed=False)),
        wire.StateReport(state=state(stop_reason="watchdog", link_ok=False)),
        wire.Ping(t=5.0),
        wire.ClockReport(clock_offset_s=123.0, clock_rtt_s=0.002),
    ]
    for msg in msgs:
        assert wire.decode_car_message(wire.encode_car_message(msg)) == msg


def test_server_messages_round_trip() -> None:
    sha = "ab" * 32
    bodies: list[wire.AnyCommand] = [
        wire.SetMode(mode="pilot_steering"),
        wire.SetThrottle(throttle=0.35),
        wire.SetTrim(steering_trim=-0.02),
        wire.SetDelay(artificial_delay_ms=100),
        wire.SetPilotOptions(shadow=True, compute="nominal", teacher_throttle="constant"),
        wire.SetMaxThrottle(max_throttle=0.5),
        wire.EStop(),
        wire.Arm(),
        wire.Reset(),
        wire.Record(on=True, session_id="s-1"),
        wire.LoadModel(model_id="m1", url="/api/models/m1/artifact", sha256=sha),
    ]
    assert {b.kind for b in bodies} == set(wire.COMMAND_KINDS)
    msgs: list[wire.ServerMessage] = [
        wire.CommandMessage(id=f"c{i}", command=b) for i, b in enumerate(bodies)
    ]
    msgs += [
        wire.Heartbeat(server_time=1.7e9),
        wire.FrameAck(car_id="car-1", boot_id="b0a1", seq=99),
        wire.Drive(steering=-0.5, throttle=0.2, client_time=4.0),
        wire.Pong(t=5.0, server_time=1.7e9),
    ]
    for msg in msgs:
        assert wire.decode_server_message(wire.encode_server_message(msg)) == msg


def test_parse_command_body_validates_rest_bodies() -> None:
    body = wire.parse_command_body({"kind": "set_throttle", "throttle": 0.3})
    assert body == wire.SetThrottle(throttle=0.3)
    with pytest.raises(wire.UnknownMessageType):
        wire.parse_command_body({"kind": "self_destruct"})
    with pytest.raises(wire.NonFiniteValue):
        wire.parse_command_body({"kind": "set_throttle", "throttle": float("nan")})
    with pytest.raises(wire.InvalidValue):
        wire.parse_command_body({"kind": "set_throttle", "throttle": 1.5})


@pytest.mark.parametrize(
    ("data", "error"),
    [
        ("not json", wire.MalformedMessage),
        ("[1, 2]", wire.MalformedMessage),
        ('{"no_type": 1}', wire.MalformedMessage),
        ('{"type": "launch_missiles"}', wire.UnknownMessageType),
        ('{"type": "ping", "t": NaN}', wire.NonFiniteValue),
        ('{"type": "ping", "t": Infinity}', wire.NonFiniteValue),
        ('{"type": "ping", "t": 1e999}', wire.NonFiniteValue),
        ('{"type": "ping", "t": "soon"}', wire.InvalidValue),
        ('{"type": "ping", "t": 1, "extra": 2}', wire.InvalidValue),
        ('{"type": "ping"}', wire.InvalidValue),
        ('{"type": "frame", "seq": 1}', wire.MalformedMessage),
        ("x" * (wire.MAX_TEXT_BYTES + 1), wire.OversizedMessage),
    ],
)
def test_bad_car_text_gets_specific_error(data: str, error: type[wire.WireError]) -> None:
    with pytest.raises(error) as info:
        wire.decode_car_message(data)
    assert type(info.value) is error
    assert (
        info.value.close_code
        == {
            wire.MalformedMessage: 4400,
            wire.UnknownMessageType: 4400,
            wire.NonFiniteValue: 4422,
            wire.InvalidValue: 4422,
            wire.OversizedMessage: 4413,
        }[error]
    )


def test_hello_of_another_version_is_a_version_mismatch_even_with_new_fields() -> None:
    with pytest.raises(wire.VersionMismatch) as info:
        wire.decode_car_message(json.dumps(hello_dict(protocol_version=wire.PROTOCOL_VERSION + 1)))
    assert info.value.close_code == 4426
    with pytest.raises(wire.VersionMismatch):
        wire.decode_car_message(
            json.dumps(hello_dict(protocol_version=wire.PROTOCOL_VERSION + 1, future_field=1))
        )
    assert isinstance(wire.decode_car_message(json.dumps(hello_dict())), wire.Hello)


def test_nan_nested_in_hello_state_is_non_finite() -> None:
    text = json.dumps(hello_dict()).replace('"throttle": 0.3', '"throttle": NaN')
    with pytest.raises(wire.NonFiniteValue, match=r"state\.throttle"):
        wire.decode_car_message(text)


def raw_frame(
    head: bytes, jpeg: bytes = JPEG, magic: bytes = wire.FRAME_MAGIC, version: int = wire.PROTOCOL_VERSION
) -> bytes:
    return struct.pack(">4sBH", magic, version, len(head)) + head + jpeg


def test_bad_frames_get_specific_errors() -> None:
    good_head = header().model_dump_json().encode()
    assert isinstance(wire.decode_car_message(raw_frame(good_head)), wire.Frame)
    cases: list[tuple[bytes, type[wire.WireError]]] = [
        (b"DL", wire.MalformedMessage),
        (raw_frame(good_head, magic=b"JUNK"), wire.MalformedMessage),
        (raw_frame(good_head, version=9), wire.VersionMismatch),
        (raw_frame(good_head)[: wire.FRAME_PREFIX_BYTES + 5], wire.MalformedMessage),
        (raw_frame(good_head, jpeg=b"\x89PNG...."), wire.MalformedMessage),
        (raw_frame(good_head, jpeg=b""), wire.MalformedMessage),
        (raw_frame(b"{broken"), wire.MalformedMessage),
        (raw_frame(good_head.replace(b'"steering":0.25', b'"steering":NaN')), wire.NonFiniteValue),
        (raw_frame(good_head.replace(b'"steering":0.25', b'"steering":2.0')), wire.InvalidValue),
        (raw_frame(good_head.replace(b'"mode":"teacher"', b'"mode":"turbo"')), wire.InvalidValue),
        (raw_frame(b" " * (wire.MAX_HEADER_BYTES + 1)), wire.OversizedMessage),
        (raw_frame(good_head, jpeg=b"\xff\xd8" + bytes(wire.MAX_JPEG_BYTES)), wire.OversizedMessage),
    ]
    for data, error in cases:
        with pytest.raises(error):
            wire.decode_car_message(data)


def test_encode_frame_refuses_what_decode_would_refuse() -> None:
    with pytest.raises(wire.OversizedMessage):
        wire.encode_frame(header(), b"\xff\xd8" + bytes(wire.MAX_JPEG_BYTES))
    with pytest.raises(wire.MalformedMessage):
        wire.encode_frame(header(), b"not a jpeg")


def test_models_refuse_nan_at_construction() -> None:
    with pytest.raises(ValueError):
        header(steering=float("nan"))
    with pytest.raises(ValueError):
        wire.Drive(steering=0.0, throttle=float("inf"))


@pytest.mark.parametrize(
    ("data", "error"),
    [
        ("{", wire.MalformedMessage),
        ('{"type": "frame_ack"}', wire.InvalidValue),
        ('{"type": "bogus"}', wire.UnknownMessageType),
        ('{"type": "drive", "steering": NaN, "throttle": 0}', wire.NonFiniteValue),
        ('{"type": "command", "id": "c1", "command": {"kind": "warp"}}', wire.InvalidValue),
        (
            '{"type": "command", "id": "c", "command": {"kind": "set_delay", "artificial_delay_ms": -1}}',
            wire.InvalidValue,
        ),
        ("y" * (wire.MAX_TEXT_BYTES + 1), wire.OversizedMessage),
    ],
)
def test_bad_server_messages_get_specific_errors(data: str, error: type[wire.WireError]) -> None:
    with pytest.raises(error):
        wire.decode_server_message(data)


def test_identifiers_are_restricted() -> None:
    with pytest.raises(wire.InvalidValue):
        wire.decode_car_message(json.dumps(hello_dict(car_id="../etc/passwd")))
    with pytest.raises(wire.InvalidValue):
        wire.decode_car_message(json.dumps(hello_dict(car_id="x" * 65)))
