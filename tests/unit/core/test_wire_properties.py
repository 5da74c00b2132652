"""Properties of the wire protocol (hypothesis): every message round trips, and the decoders answer any
input (bytes, text, JSON, mutated frames) with a valid message or a WireError carrying its close code.

The strategies below generate valid messages field by field from the constraints in drivelab.core.wire and
drivelab.core.events (pydantic models are not inferred by st.from_type); test_recording_properties reuses
`frame_headers` and `events`.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from typing import Any, TypeVar, get_args

import pytest
from hypothesis import Phase, event, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from drivelab.core import wire
from drivelab.core.events import Event, EventKind, EventSource

T = TypeVar("T")


def examples(n: int) -> settings:
    """Deterministic for CI (the same examples on every run, no example database), no deadline, and no
    explain phase (after a failure is shrunk it can take minutes on composite examples)."""
    phases = (Phase.explicit, Phase.generate, Phase.shrink)
    return settings(max_examples=n, deadline=None, derandomize=True, database=None, phases=phases)


SETTINGS = examples(150)
FUZZ_SETTINGS = examples(200)
PER_KIND_SETTINGS = examples(25)

CLOSE_CODES = {wire.CLOSE_MALFORMED, wire.CLOSE_OVERSIZED, wire.CLOSE_INVALID, wire.CLOSE_VERSION}


def opt(strategy: st.SearchStrategy[T]) -> st.SearchStrategy[T | None]:
    return st.none() | strategy


# The fields each model's strategy sets (test_strategies_cover_every_field: a new field needs a strategy).
COVERED: dict[type[BaseModel], set[str]] = {}
M = TypeVar("M", bound=BaseModel)


def model(cls: type[M], **fields: st.SearchStrategy[Any]) -> st.SearchStrategy[M]:
    """st.builds(cls, **fields), remembering which fields it sets."""
    COVERED[cls] = set(fields)
    return st.builds(cls, **fields)


# ---- field strategies --------------------------------------------------------------------------------------

idents = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,63}", fullmatch=True)
model_ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.:+-]{0,40}", fullmatch=True)
texts = st.text(max_size=1000)
units = st.floats(-1.0, 1.0)
seconds = st.floats(-1e12, 1e12)
seqs = st.integers(0, 2**63 - 1)
millis = st.floats(0.0, 600_000.0)
modes = st.sampled_from(wire.MODES)
rtts = st.floats(0.0, 60.0)
trims = st.floats(-0.5, 0.5)
delays = st.floats(0.0, 5000.0)
scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=30)
)
frame_indexes = st.integers(0, 2**40 - 1)
metres = st.floats(-10_000.0, 10_000.0)

car_states = model(
    wire.CarState,
    mode=modes,
    armed=st.booleans(),
    estopped=st.booleans(),
    throttle=units,
    steering_trim=trims,
    artificial_delay_ms=delays,
    recording=st.booleans(),
    model_id=opt(model_ids),
    link_ok=st.booleans(),
    stop_reason=opt(texts),
    teacher_speed_m_s=opt(st.floats(0.0, 6.0)),
    pipelined=st.booleans(),
    max_throttle=st.floats(0.0, 1.0),
    teacher_throttle=opt(st.sampled_from(["speed_plan", "constant"])),
    throttle_source=opt(st.sampled_from(["user", "speed_plan", "constant", "model"])),
)

frame_headers = model(
    wire.FrameHeader,
    seq=seqs,
    capture_time=seconds,
    steering=units,
    throttle=units,
    pilot_steering=opt(units),
    pilot_throttle=opt(units),
    label=opt(units),
    mode=modes,
    compute_ms=opt(millis),
    latency_ms=opt(millis),
    frame_age_ms=opt(millis),
    speed=opt(st.floats(-100.0, 100.0)),
    pose=opt(st.tuples(seconds, seconds, seconds)),
    battery_v=opt(st.floats(0.0, 100.0)),
)

events = model(
    Event,
    kind=st.sampled_from(EventKind),
    source=st.sampled_from(EventSource),
    eseq=opt(seqs),
    time=opt(seconds),
    seq=opt(seqs),
    lap=opt(st.integers(0, 1_000_000)),
    lap_time_s=opt(st.floats(0.0, 1e6)),
    position=opt(st.tuples(seconds, seconds)),
    ranges=opt(st.lists(st.tuples(frame_indexes, frame_indexes), max_size=6).map(tuple)),
    detail=texts,
    data=st.dictionaries(st.text(max_size=64), scalars, max_size=6),
)

hellos = model(
    wire.Hello,
    protocol_version=st.just(wire.PROTOCOL_VERSION),
    car_id=idents,
    boot_id=idents,
    backend=idents,
    capabilities=st.lists(idents, max_size=4).map(tuple),
    model_id=opt(model_ids),
    clock_offset_s=seconds,
    clock_rtt_s=opt(rtts),
    agent_version=st.text(max_size=64),
    track=opt(st.text(max_size=200)),
    track_outline=opt(
        model(
            wire.TrackOutline,
            name=st.text(min_size=1, max_size=200),
            width_m=st.floats(0.01, 10.0),
            centreline=st.lists(st.tuples(metres, metres), min_size=3, max_size=40).map(tuple),
        )
    ),
    state=car_states,
)

car_text_messages: st.SearchStrategy[wire.CarTextMessage] = st.one_of(
    hellos,
    events,
    model(wire.Ack, command_id=idents, ok=st.booleans(), error=opt(texts), state=opt(car_states)),
    model(wire.StateReport, state=car_states),
    model(wire.Ping, t=seconds),
    model(wire.ClockReport, clock_offset_s=seconds, clock_rtt_s=rtts),
)

COMMAND_BODIES: dict[str, st.SearchStrategy[Any]] = {
    "set_mode": model(wire.SetMode, mode=modes),
    "set_throttle": model(wire.SetThrottle, throttle=units),
    "set_trim": model(wire.SetTrim, steering_trim=trims),
    "set_delay": model(wire.SetDelay, artificial_delay_ms=delays),
    "set_pilot_options": model(
        wire.SetPilotOptions,
        shadow=opt(st.booleans()),
        pipelined=opt(st.booleans()),
        compute=opt(st.sampled_from(["measured", "nominal"])),
        nominal_compute_ms=opt(delays),
        teacher_speed_m_s=opt(st.floats(0.05, 6.0)),
        teacher_throttle=opt(st.sampled_from(["speed_plan", "constant"])),
    ),
    "set_max_throttle": model(wire.SetMaxThrottle, max_throttle=st.floats(0.0, 1.0)),
    "estop": model(wire.EStop),
    "arm": model(wire.Arm),
    "reset": model(wire.Reset),
    "record": model(wire.Record, on=st.booleans(), session_id=opt(idents)),
    "load_model": model(
        wire.LoadModel,
        model_id=model_ids,
        url=st.text(min_size=1, max_size=200),
        sha256=st.from_regex(r"[0-9a-f]{64}", fullmatch=True),
    ),
}
command_bodies: st.SearchStrategy[wire.AnyCommand] = st.one_of(*COMMAND_BODIES.values())

server_messages: st.SearchStrategy[wire.ServerMessage] = st.one_of(
    model(wire.CommandMessage, id=idents, command=command_bodies),
    model(wire.Heartbeat, server_time=seconds),
    model(wire.FrameAck, car_id=idents, boot_id=idents, seq=seqs),
    model(wire.EventAck, car_id=idents, boot_id=idents, eseq=seqs),
    model(wire.Drive, steering=units, throttle=units, client_time=opt(seconds)),
    model(wire.Pong, t=seconds, server_time=seconds),
)

jpegs = st.binary(min_size=2, max_size=400).map(lambda b: b"\xff\xd8" + b)

json_values: st.SearchStrategy[Any] = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=20,
)


# ---- helpers -----------------------------------------------------------------------------------------------


def wire_error_or_value(fn: Callable[[T], Any], data: T) -> Any:
    """fn(data), or None when it raised a WireError with a documented close code; anything else propagates."""
    try:
        value = fn(data)
    except wire.WireError as exc:
        event(f"{getattr(fn, '__name__', fn)}: {type(exc).__name__}")  # --hypothesis-show-statistics
        assert isinstance(exc.close_code, int) and exc.close_code in CLOSE_CODES, exc
        assert isinstance(exc.http_status, int), exc
        return None
    event(f"{getattr(fn, '__name__', fn)}: {type(value).__name__}")
    return value


def mutate_json(draw: st.DrawFn, value: Any) -> Any:
    """`value` (a JSON-able dict/list tree) with one node, at any depth, replaced by a random JSON value."""
    if isinstance(value, dict) and value and draw(st.booleans()):
        key = draw(st.sampled_from(sorted(value)))
        return {**value, key: mutate_json(draw, value[key])}
    if isinstance(value, list) and value and draw(st.booleans()):
        i = draw(st.integers(0, len(value) - 1))
        return [*value[:i], mutate_json(draw, value[i]), *value[i + 1 :]]
    return draw(json_values)


@st.composite
def mutated_messages(draw: st.DrawFn, messages: st.SearchStrategy[Any]) -> str:
    """The JSON of a valid message with one value replaced, a key added, or a key removed."""
    raw = draw(messages).model_dump(mode="json")
    how = draw(st.sampled_from(["replace", "add", "remove"]))
    if how == "replace":
        raw = mutate_json(draw, raw)
    elif how == "add":
        raw = {**raw, draw(st.text(max_size=12)): draw(json_values)}
    elif raw:
        raw.pop(draw(st.sampled_from(sorted(raw))))
    return json.dumps(raw)


typed_objects = st.builds(
    lambda t, rest: json.dumps({"type": t, **rest}),
    st.sampled_from([*wire.CAR_MESSAGE_TYPES, *wire.SERVER_MESSAGE_TYPES, "bogus"]),
    st.dictionaries(st.text(max_size=12), json_values, max_size=6),
)
any_texts = st.one_of(
    st.text(),
    st.text(alphabet='{}[]":,0123456789.eE-+ tfnaulrsNIy\\'),  # JSON-ish punctuation soup
    json_values.map(json.dumps),
    typed_objects,
    mutated_messages(car_text_messages),
    mutated_messages(server_messages),
)


# ---- round trips -------------------------------------------------------------------------------------------


@SETTINGS
@given(header=frame_headers, jpeg=jpegs)
def test_frame_round_trip(header: wire.FrameHeader, jpeg: bytes) -> None:
    data = wire.encode_frame(header, jpeg)
    for received in (data, bytearray(data), memoryview(data)):
        frame = wire.decode_car_message(received)
        assert frame == wire.Frame(header, jpeg)
    assert wire.decode_frame(data) == wire.Frame(header, jpeg)


@SETTINGS
@given(msg=car_text_messages)
def test_car_text_messages_round_trip(msg: wire.CarTextMessage) -> None:
    decoded = wire.decode_car_message(wire.encode_car_message(msg))
    assert type(decoded) is type(msg)
    assert decoded == msg


@SETTINGS
@given(msg=server_messages)
def test_server_messages_round_trip(msg: wire.ServerMessage) -> None:
    text = wire.encode_server_message(msg)
    for received in (text, text.encode()):
        decoded = wire.decode_server_message(received)
        assert type(decoded) is type(msg)
        assert decoded == msg


def test_strategies_cover_every_message_kind_and_field() -> None:
    assert set(COMMAND_BODIES) == set(wire.COMMAND_KINDS)
    messages = {
        *get_args(wire.CarTextMessage),
        *get_args(wire.ServerMessage),
        wire.FrameHeader,
        wire.CarState,
    }
    commands = set(get_args(wire.AnyCommand))
    assert messages | commands <= set(COVERED)
    for cls, fields in COVERED.items():
        discriminator = "kind" if cls in commands else "type"  # a Literal with its one value as default
        assert fields == set(cls.model_fields) - {discriminator}, f"{cls.__name__}: a strategy for each field"


@PER_KIND_SETTINGS
@given(data=st.data())
@pytest.mark.parametrize("kind", wire.COMMAND_KINDS)
def test_each_command_kind_round_trips_and_parses_as_a_rest_body(kind: str, data: st.DataObject) -> None:
    body = data.draw(COMMAND_BODIES[kind])
    assert body.kind == kind
    msg = wire.CommandMessage(id=data.draw(idents), command=body)
    assert wire.decode_server_message(wire.encode_server_message(msg)) == msg
    assert wire.parse_command_body(body.model_dump(mode="json")) == body
    assert wire.parse_command_body(json.loads(body.model_dump_json())) == body


# ---- decoders never leak another exception type ------------------------------------------------------------


@FUZZ_SETTINGS
@given(data=st.binary(max_size=600))
def test_arbitrary_bytes_raise_only_wire_errors(data: bytes) -> None:
    for decode in (wire.decode_frame, wire.decode_car_message, wire.decode_server_message):
        wire_error_or_value(decode, data)


prefixed_frames = st.builds(
    lambda version, head, tail: struct.pack(">4sBH", wire.FRAME_MAGIC, version, len(head)) + head + tail,
    st.sampled_from([wire.PROTOCOL_VERSION] * 3 + [0, wire.PROTOCOL_VERSION + 1, 255]),
    st.one_of(
        mutated_messages(frame_headers).map(str.encode),
        any_texts.map(lambda t: t.encode("utf-8", "surrogatepass")),
        st.binary(max_size=100),
    ),
    st.one_of(st.binary(max_size=20), jpegs),
)


@FUZZ_SETTINGS
@given(data=prefixed_frames)
def test_frames_with_random_headers_raise_only_wire_errors(data: bytes) -> None:
    frame = wire_error_or_value(wire.decode_car_message, data)
    if frame is not None:
        assert isinstance(frame, wire.Frame)
        assert wire.decode_frame(wire.encode_frame(frame.header, frame.jpeg)) == frame


@FUZZ_SETTINGS
@given(text=any_texts)
def test_arbitrary_text_raises_only_wire_errors(text: str) -> None:
    car = wire_error_or_value(wire.decode_car_message, text)
    if car is not None:  # a valid message after all: it round trips
        assert wire.decode_car_message(wire.encode_car_message(car)) == car
    server = wire_error_or_value(wire.decode_server_message, text)
    if server is not None:
        assert wire.decode_server_message(wire.encode_server_message(server)) == server
    wire_error_or_value(wire.decode_server_message, text.encode("utf-8", "surrogatepass"))


@FUZZ_SETTINGS
@given(value=json_values)
def test_arbitrary_json_values_raise_only_wire_errors(value: Any) -> None:
    text = json.dumps(value)
    wire_error_or_value(wire.decode_car_message, text)
    wire_error_or_value(wire.decode_server_message, text)
    if isinstance(value, dict):
        wire_error_or_value(wire.parse_command_body, value)


@FUZZ_SETTINGS
@given(
    body=st.one_of(
        st.builds(
            lambda kind, rest: {"kind": kind, **rest},
            st.sampled_from([*wire.COMMAND_KINDS, "warp"]),
            st.dictionaries(st.text(max_size=20), json_values, max_size=5),
        ),
        command_bodies.map(lambda b: b.model_dump(mode="json")).flatmap(
            lambda raw: st.builds(
                lambda changed: {**raw, **changed},
                st.dictionaries(st.sampled_from(sorted(raw.keys() - {"kind"} or {"kind"})), json_values),
            )
        ),
        st.dictionaries(st.text(max_size=10), json_values, max_size=4),
    )
)
def test_arbitrary_command_bodies_raise_only_wire_errors(body: dict[str, Any]) -> None:
    parsed = wire_error_or_value(wire.parse_command_body, body)
    if parsed is not None:
        assert wire.parse_command_body(parsed.model_dump(mode="json")) == parsed


@st.composite
def mutated_frames(draw: st.DrawFn) -> bytes:
    """A valid binary frame with a few random bit flips, byte overwrites, a truncation, or a splice."""
    data = bytearray(wire.encode_frame(draw(frame_headers), draw(jpegs)))
    head_end = wire.FRAME_PREFIX_BYTES + struct.unpack_from(">H", data, 5)[0]
    how = draw(st.sampled_from(["flip", "flip_header", "overwrite", "truncate", "splice"]))
    if how in ("flip", "flip_header"):
        hi = head_end - 1 if how == "flip_header" else len(data) - 1
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, hi))
            data[i] ^= 1 << draw(st.integers(0, 7))
    elif how == "overwrite":
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    elif how == "truncate":
        del data[draw(st.integers(0, len(data) - 1)) :]
    else:
        i = draw(st.integers(0, len(data)))
        j = draw(st.integers(i, min(len(data), i + 16)))
        data[i:j] = draw(st.binary(max_size=16))
    return bytes(data)


@FUZZ_SETTINGS
@given(data=mutated_frames())
def test_mutated_frames_decode_or_raise_only_wire_errors(data: bytes) -> None:
    frame = wire_error_or_value(wire.decode_car_message, data)
    if frame is not None:
        assert isinstance(frame, wire.Frame) and isinstance(frame.header, wire.FrameHeader)
        assert frame.jpeg[:2] == b"\xff\xd8"
        assert wire.decode_frame(wire.encode_frame(frame.header, frame.jpeg)) == frame


# ---- inputs too rare for random generation, each once a leak (RecursionError, ValueError) ----------------


def _nested_list(depth: int) -> list[Any]:
    value: list[Any] = []
    for _ in range(depth):
        value = [value]
    return value


@pytest.mark.parametrize("text", ["[" * 1000, "[" * 30_000 + "]" * 30_000, '{"a":' * 5000])
def test_deeply_nested_text_is_malformed_in_both_directions(text: str) -> None:
    with pytest.raises(wire.MalformedMessage):
        wire.decode_car_message(text)
    with pytest.raises(wire.MalformedMessage):
        wire.decode_server_message(text)


@pytest.mark.parametrize(
    "value", [_nested_list(2000), 10**5000], ids=["nested-2000-deep", "int-of-5001-digits"]
)
def test_pathological_command_body_values_are_invalid(value: Any) -> None:
    with pytest.raises(wire.InvalidValue):
        wire.parse_command_body({"kind": "set_throttle", "throttle": value})
