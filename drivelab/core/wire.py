"""The versioned car <-> server protocol: message models, frame encoding, and validation with close codes.

One module owns the wire format; the car agent and the server both import it and nobody else parses it.
Text websocket messages are JSON objects with a `type`; camera frames are binary messages:

    b"DLFR" | version: u8 | header length: u16 big-endian | JSON header (FrameHeader) | JPEG bytes

Errors (each carries the websocket close code the receiver should use, and an HTTP status for REST):

    drivelab.core.errors.DrivelabError
    └── WireError                 4400 / 400
        ├── MalformedMessage      4400  not JSON / not an object / bad frame prefix / no `type`
        │   └── UnknownMessageType 4400  a `type` this direction does not have
        ├── OversizedMessage      4413 / 413  over MAX_TEXT_BYTES, MAX_HEADER_BYTES or MAX_JPEG_BYTES
        ├── InvalidValue          4422 / 422  a field missing, of the wrong type, out of range, unexpected
        │   └── NonFiniteValue    4422  NaN or +-inf anywhere
        └── VersionMismatch       4426 / 400  hello or frame with another PROTOCOL_VERSION

A wrong token is drivelab.core.errors.AuthError (4401), raised by the server.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Annotated, Any, Literal, NoReturn, get_args

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from drivelab.core.errors import AuthError, DrivelabError
from drivelab.core.events import Event, Seconds, Seq, Text

# 2: events carry `eseq` and are acknowledged (event_ack)
# 3: hello.track and .track_outline, state.teacher_speed_m_s, state.pipelined
PROTOCOL_VERSION = 3
FRAME_MAGIC = b"DLFR"
_PREFIX = struct.Struct(">4sBH")  # magic, protocol version, header length
FRAME_PREFIX_BYTES = _PREFIX.size
MAX_TEXT_BYTES = 64 * 1024
MAX_HEADER_BYTES = 4 * 1024
MAX_JPEG_BYTES = 1024 * 1024
MAX_FRAME_BYTES = FRAME_PREFIX_BYTES + MAX_HEADER_BYTES + MAX_JPEG_BYTES
# The largest websocket message either side should accept (pass it as the websocket max_size).
MAX_MESSAGE_BYTES = max(MAX_FRAME_BYTES, MAX_TEXT_BYTES)

CLOSE_MALFORMED = 4400
CLOSE_AUTH = AuthError.close_code
CLOSE_OVERSIZED = 4413
CLOSE_INVALID = 4422
CLOSE_VERSION = 4426


class WireError(DrivelabError, ValueError):
    """A message that cannot be accepted; `close_code` is the websocket close code to answer with."""

    close_code = CLOSE_MALFORMED
    http_status = 400


class MalformedMessage(WireError):
    """Not a message of this protocol (bad JSON, bad framing, wrong order): 4400, inherited."""


class UnknownMessageType(MalformedMessage):
    """A `type` or `kind` this protocol version does not know: 4400, inherited."""


class OversizedMessage(WireError):
    close_code = CLOSE_OVERSIZED
    http_status = 413


class InvalidValue(WireError):
    close_code = CLOSE_INVALID
    http_status = 422


class NonFiniteValue(InvalidValue):
    """NaN or infinity where a number is expected: 4422, inherited."""


class VersionMismatch(WireError):
    close_code = CLOSE_VERSION


# ---- field types -----------------------------------------------------------------------------------------

Mode = Literal["user", "teacher", "pilot_steering", "pilot"]
MODES: tuple[str, ...] = ("user", "teacher", "pilot_steering", "pilot")
Unit = Annotated[float, Field(ge=-1.0, le=1.0)]  # steering / throttle
Ident = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,63}$")]
ModelId = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:+-]*$")]
Millis = Annotated[float, Field(ge=0.0, le=600_000.0)]
Pose = tuple[Seconds, Seconds, Seconds]  # x m, y m, yaw rad
# the teacher's throttle: its speed plan (teacher_speed_m_s), or the operator's constant throttle
TeacherThrottle = Literal["speed_plan", "constant"]
ThrottleSource = Literal["user", "speed_plan", "constant", "model"]


class _Msg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=False)


Metres = Annotated[float, Field(ge=-10_000.0, le=10_000.0)]
MAX_OUTLINE_POINTS = 2000  # a 100 m track at 5 cm; a hello stays well under MAX_TEXT_BYTES


class TrackOutline(_Msg):
    """The track a car drives, for maps: its closed centreline (x, y m in the car's pose frame, in driving
    order from the start/finish line) and its width. A car whose backend knows its track sends it in hello."""

    name: Annotated[str, Field(min_length=1, max_length=200)]
    width_m: Annotated[float, Field(gt=0.0, le=10.0)]
    centreline: Annotated[
        tuple[tuple[Metres, Metres], ...], Field(min_length=3, max_length=MAX_OUTLINE_POINTS)
    ]


class CarState(_Msg):
    """The car's control state, reported in hello, acks and `state` messages."""

    mode: Mode
    armed: bool  # False after e-stop or watchdog trip until the operator re-arms
    estopped: bool
    throttle: Unit  # the operator's constant throttle (pilot_steering, and teacher mode at "constant")
    steering_trim: Annotated[float, Field(ge=-0.5, le=0.5)]
    artificial_delay_ms: Annotated[float, Field(ge=0.0, le=5000.0)]
    recording: bool
    model_id: ModelId | None
    link_ok: bool
    stop_reason: Text | None = None  # why the car is stopped, when it is ("estop", "watchdog", "not armed")
    # the simulator teacher's target speed (m/s; its profile's cap), None without a teacher; in force when
    # throttle_source is "speed_plan"
    teacher_speed_m_s: Annotated[float, Field(ge=0.0, le=6.0)] | None = None
    pipelined: bool = False  # frames keep coming at hz while commands wait in the delay line
    # Speed and throttle (docs/speed.md). max_throttle caps |throttle| at actuation in every mode;
    # teacher_throttle is where the teacher's throttle comes from (None without a teacher);
    # throttle_source says what decides the throttle now: the remote user, the teacher's speed plan, the
    # operator's constant `throttle` (pilot_steering, or the teacher at "constant"), or the model.
    max_throttle: Annotated[float, Field(ge=0.0, le=1.0)] = 1.0
    teacher_throttle: TeacherThrottle | None = None
    throttle_source: ThrottleSource | None = None

    def throttle_in_force(self) -> float | None:
        """The constant throttle where it decides the throttle (None elsewhere; as reported by a car that
        does not say its throttle source)."""
        return self.throttle if self.throttle_source in ("constant", None) else None

    def teacher_speed_in_force(self) -> float | None:
        """The teacher's target speed where its speed plan decides the throttle (None elsewhere)."""
        return self.teacher_speed_m_s if self.throttle_source in ("speed_plan", None) else None


# ---- car -> server ---------------------------------------------------------------------------------------


class Hello(_Msg):
    """First message of every connection."""

    type: Literal["hello"] = "hello"
    protocol_version: int
    car_id: Ident
    boot_id: Ident  # new on every car-agent start; (car_id, boot_id, seq) identifies a frame
    backend: Ident  # "sim" | "donkey" | ...
    capabilities: tuple[Ident, ...] = ()
    model_id: ModelId | None = None
    # server_wall_time ~= car_monotonic + clock_offset_s; rtt None means the car's own wall clock was used
    clock_offset_s: Seconds
    clock_rtt_s: Annotated[float, Field(ge=0.0, le=60.0)] | None = None
    agent_version: Annotated[str, Field(max_length=64)] = ""
    # the track it drives: the simulator's track name or file, or what the operator gave a real car (--track)
    track: Annotated[str, Field(max_length=200)] | None = None
    track_outline: TrackOutline | None = None  # the track's shape, when the backend knows it (the simulator)
    state: CarState


class FrameHeader(_Msg):
    """Telemetry of one frame; the JPEG travels after it in the same binary message."""

    type: Literal["frame"] = "frame"
    seq: Seq
    capture_time: Seconds  # car monotonic clock (virtual time in batch simulation)
    steering: Unit  # applied
    throttle: Unit
    pilot_steering: Unit | None = None
    pilot_throttle: Unit | None = None
    label: Unit | None = None  # teacher steering in sim, the human's steering when a model runs in shadow
    mode: Mode
    compute_ms: Millis | None = None
    latency_ms: Millis | None = None  # capture -> command applied (includes frame_age_ms)
    frame_age_ms: Millis | None = None  # capture -> the drive loop took the frame (the camera runs free)
    speed: Annotated[float, Field(ge=-100.0, le=100.0)] | None = None
    pose: Pose | None = None
    battery_v: Annotated[float, Field(ge=0.0, le=100.0)] | None = None  # motor battery, where measured


class Ack(_Msg):
    """Answer to a server command: ok, or the reason it failed."""

    type: Literal["ack"] = "ack"
    command_id: Ident
    ok: bool
    error: Text | None = None
    state: CarState | None = None


class StateReport(_Msg):
    """Sent when the car's state changes on its own (watchdog, fault, model loaded in the background)."""

    type: Literal["state"] = "state"
    state: CarState


class Ping(_Msg):
    """Clock probe; the server answers at once with a Pong echoing `t`."""

    type: Literal["ping"] = "ping"
    t: Seconds  # car monotonic clock at send


class ClockReport(_Msg):
    """A refreshed clock-offset estimate (best of recent ping round trips)."""

    type: Literal["clock"] = "clock"
    clock_offset_s: Seconds
    clock_rtt_s: Annotated[float, Field(ge=0.0, le=60.0)]


@dataclass(frozen=True)
class Frame:
    """A decoded binary frame message."""

    header: FrameHeader
    jpeg: bytes


CarTextMessage = Hello | Event | Ack | StateReport | Ping | ClockReport
CarMessage = CarTextMessage | Frame

# ---- server -> car ---------------------------------------------------------------------------------------


def _kind_required(schema: dict[str, Any]) -> None:
    """A command's `kind` has its one value as default (so code can build one without it), yet every command
    on the wire and in a REST body must name it: the schema says so."""
    required = schema.setdefault("required", [])
    if "kind" not in required:
        required.insert(0, "kind")


class _Command(_Msg):
    """Base of the server -> car commands (discriminated by `kind`)."""

    model_config = ConfigDict(
        frozen=True, extra="forbid", allow_inf_nan=False, strict=False, json_schema_extra=_kind_required
    )


class SetMode(_Command):
    kind: Literal["set_mode"] = "set_mode"
    mode: Mode


class SetThrottle(_Command):
    kind: Literal["set_throttle"] = "set_throttle"
    throttle: Unit


class SetTrim(_Command):
    kind: Literal["set_trim"] = "set_trim"
    steering_trim: Annotated[float, Field(ge=-0.5, le=0.5)]


class SetDelay(_Command):
    kind: Literal["set_delay"] = "set_delay"
    artificial_delay_ms: Annotated[float, Field(ge=0.0, le=5000.0)]


class SetPilotOptions(_Command):
    """Options of the drive loop and pilot, applied all or nothing; a field left None keeps its value."""

    kind: Literal["set_pilot_options"] = "set_pilot_options"
    shadow: bool | None = (
        None  # run the model alongside the user; its steering becomes pilot_*, the user's the label
    )
    pipelined: bool | None = None
    compute: Literal["measured", "nominal"] | None = None
    nominal_compute_ms: Annotated[float, Field(ge=0.0, le=5000.0)] | None = None
    # the simulator teacher's target speed (m/s), or its curvature profile's cap, in teacher mode and labels
    teacher_speed_m_s: Annotated[float, Field(ge=0.05, le=6.0)] | None = None
    # teacher mode's throttle: the teacher's speed plan, or the operator's constant throttle (paper's setup)
    teacher_throttle: TeacherThrottle | None = None


class SetMaxThrottle(_Command):
    """The car's own cap on |throttle|, applied at actuation to every mode's command (the car's safety)."""

    kind: Literal["set_max_throttle"] = "set_max_throttle"
    max_throttle: Annotated[float, Field(ge=0.0, le=1.0)]


class EStop(_Command):
    kind: Literal["estop"] = "estop"


class Arm(_Command):
    kind: Literal["arm"] = "arm"


class Reset(_Command):
    kind: Literal["reset"] = "reset"


class Record(_Command):
    kind: Literal["record"] = "record"
    on: bool
    session_id: Ident | None = None


class LoadModel(_Command):
    """Download the artifact (model.onnx + card.json, a zip) with the car token, check it, and swap it in."""

    kind: Literal["load_model"] = "load_model"
    model_id: ModelId
    url: Annotated[str, Field(min_length=1, max_length=2000)]  # a path on the server (or its absolute URL)
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]  # of model.onnx


AnyCommand = (
    SetMode
    | SetThrottle
    | SetTrim
    | SetDelay
    | SetPilotOptions
    | SetMaxThrottle
    | EStop
    | Arm
    | Reset
    | Record
    | LoadModel
)
CommandBody = Annotated[AnyCommand, Field(discriminator="kind")]
COMMAND_KINDS: tuple[str, ...] = tuple(c.model_fields["kind"].default for c in get_args(AnyCommand))
command_body_adapter: TypeAdapter[Any] = TypeAdapter(CommandBody)


class CommandMessage(_Msg):
    """A server command; the car answers every one with an Ack of the same id."""

    type: Literal["command"] = "command"
    id: Ident
    command: CommandBody


class Heartbeat(_Msg):
    """Sent by the server several times a second; the car stops when they stop arriving."""

    type: Literal["heartbeat"] = "heartbeat"
    server_time: Seconds  # unix seconds


class EventAck(_Msg):
    """Every event of (car_id, boot_id) with eseq <= `eseq` is durable on the server (cumulative)."""

    type: Literal["event_ack"] = "event_ack"
    car_id: Ident
    boot_id: Ident
    eseq: Seq


class FrameAck(_Msg):
    """Every frame of (car_id, boot_id) with seq <= `seq` is durable on the server (cumulative)."""

    type: Literal["frame_ack"] = "frame_ack"
    car_id: Ident
    boot_id: Ident
    seq: Seq


class Drive(_Msg):
    """Remote-user driving from the dashboard (~20 Hz, not acked)."""

    type: Literal["drive"] = "drive"
    steering: Unit
    throttle: Unit
    client_time: Seconds | None = None


class Pong(_Msg):
    type: Literal["pong"] = "pong"
    t: Seconds  # echoed from the Ping
    server_time: Seconds  # unix seconds when the server answered


ServerMessage = CommandMessage | Heartbeat | FrameAck | EventAck | Drive | Pong

CAR_MESSAGE_TYPES: tuple[str, ...] = tuple(
    c.model_fields["type"].default for c in (*get_args(CarTextMessage), FrameHeader)
)
SERVER_MESSAGE_TYPES: tuple[str, ...] = tuple(c.model_fields["type"].default for c in get_args(ServerMessage))

_car_text_adapter: TypeAdapter[Any] = TypeAdapter(Annotated[CarTextMessage, Field(discriminator="type")])
_server_adapter: TypeAdapter[Any] = TypeAdapter(Annotated[ServerMessage, Field(discriminator="type")])


# ---- encoding and decoding -------------------------------------------------------------------------------


# How pydantic's error types map onto this protocol's errors, most specific first: (error type, the location
# it must have — None for anywhere, () for the message itself —, the WireError it becomes). One table, so a
# REST body and a wire message get the same answer for the same fault.
_ERROR_MAP: tuple[tuple[str, tuple[str, ...] | None, type[WireError]], ...] = (
    ("json_invalid", None, MalformedMessage),
    ("model_type", (), MalformedMessage),
    ("dict_type", (), MalformedMessage),
    ("union_tag_not_found", None, MalformedMessage),
    ("union_tag_invalid", (), UnknownMessageType),
    ("literal_error", ("type",), MalformedMessage),  # a binary frame whose header says it is a hello
    ("finite_number", None, NonFiniteValue),
)


def raise_for(exc: ValidationError, what: str, data: str | bytes) -> NoReturn:
    """Raise the WireError that says what was wrong with a message pydantic refused (see _ERROR_MAP).

    `data` is the message's text, re-read only to answer a hello of another version with VersionMismatch
    whatever else is wrong with it; pass "" where the message cannot be a hello."""
    errors = exc.errors(include_url=False)
    for kind, loc, error in _ERROR_MAP:
        found = next(
            (e for e in errors if e["type"] == kind and (loc is None or tuple(e["loc"]) == loc)), None
        )
        if found is None:
            continue
        if error is NonFiniteValue and data:
            _check_hello_version(data)
        where = ".".join(str(p) for p in found["loc"])
        if kind == "json_invalid":
            raise error(f"{what}: not valid JSON ({found['msg']})") from None
        if error is NonFiniteValue:
            raise error(f"{what}: {where}: NaN or infinity is not allowed") from None
        if loc == ():
            raise error(f"{what}: expected a JSON object with a known 'type' ({found['msg']})") from None
        raise error(f"{what}: {where or 'message'}: {found['msg']}") from None
    if data:
        _check_hello_version(data)
    first = errors[0]
    where = ".".join(str(p) for p in first["loc"]) or "message"
    raise InvalidValue(f"{what}: {where}: {first['msg']}") from None


def _json_object(data: str | bytes) -> dict[str, Any] | None:
    """`data` parsed as a JSON object, or None (to look at a message that failed validation)."""
    try:
        raw = json.loads(data)
    except (ValueError, RecursionError):  # RecursionError: nesting deeper than Python's json can parse
        return None
    return raw if isinstance(raw, dict) else None


def _check_hello_version(data: str | bytes) -> None:
    """A hello of another protocol version fails with VersionMismatch, whatever else differs in it."""
    raw = _json_object(data)
    if raw is not None and raw.get("type") == "hello":
        version = raw.get("protocol_version")
        if version != PROTOCOL_VERSION:
            raise VersionMismatch(f"hello: protocol version {version!r}, this side speaks {PROTOCOL_VERSION}")


def pack_binary(head: bytes, payload: bytes, *, max_head: int = MAX_HEADER_BYTES) -> bytes:
    """The one binary framing of drivelab's sockets: prefix (magic, version, u16 length), header, payload."""
    if len(head) > max_head:
        raise OversizedMessage(f"binary message header is {len(head)} bytes, limit {max_head}")
    return _PREFIX.pack(FRAME_MAGIC, PROTOCOL_VERSION, len(head)) + head + payload


def unpack_binary(data: bytes, *, max_head: int = MAX_HEADER_BYTES) -> tuple[bytes, bytes]:
    """(header bytes, payload) of a binary message; raises Malformed/Oversized/VersionMismatch."""
    if len(data) > MAX_FRAME_BYTES:
        raise OversizedMessage(f"binary message is {len(data)} bytes, limit {MAX_FRAME_BYTES}")
    if len(data) < FRAME_PREFIX_BYTES:
        raise MalformedMessage(f"binary message is {len(data)} bytes, shorter than its prefix")
    magic, version, head_len = _PREFIX.unpack_from(data)
    if magic != FRAME_MAGIC:
        raise MalformedMessage(f"binary message has magic {magic!r}, expected {FRAME_MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise VersionMismatch(f"message of protocol version {version}, this side speaks {PROTOCOL_VERSION}")
    if head_len > max_head:
        raise OversizedMessage(f"binary message header is {head_len} bytes, limit {max_head}")
    end = FRAME_PREFIX_BYTES + head_len
    if len(data) < end:
        raise MalformedMessage("binary message ends inside its header")
    return bytes(data[FRAME_PREFIX_BYTES:end]), bytes(data[end:])


def encode_frame(header: FrameHeader, jpeg: bytes) -> bytes:
    """One binary frame message: prefix + JSON header + JPEG bytes. Raises Oversized/MalformedMessage."""
    check_jpeg(jpeg)
    # Unknown optional fields are left out, not sent as null: smaller, and readable by a peer without them.
    return pack_binary(header.model_dump_json(exclude_none=True).encode(), jpeg)


def check_jpeg(jpeg: bytes) -> None:
    """A frame payload must be a JPEG (SOI marker) of at most MAX_JPEG_BYTES; raises WireError."""
    if len(jpeg) > MAX_JPEG_BYTES:
        raise OversizedMessage(f"frame JPEG is {len(jpeg)} bytes, limit {MAX_JPEG_BYTES}")
    if len(jpeg) < 4 or jpeg[:2] != b"\xff\xd8":
        raise MalformedMessage("frame payload is not a JPEG (no SOI marker)")


def decode_frame(data: bytes) -> Frame:
    """Parse a binary frame message; raises a WireError subclass for anything wrong with it."""
    head, jpeg = unpack_binary(data)
    try:
        header = FrameHeader.model_validate_json(head, strict=True)
    except ValidationError as exc:
        raise_for(exc, "frame header", "")  # a binary frame is never a hello
    check_jpeg(jpeg)
    return Frame(header, jpeg)


def encode_car_message(msg: CarTextMessage) -> str:
    """JSON text of a car -> server message (frames go through encode_frame)."""
    return msg.model_dump_json()


def decode_car_message(data: bytes | str) -> CarMessage:
    """Parse what a car sent: binary is a frame, text is one of the JSON messages. Raises WireError."""
    if isinstance(data, bytes | bytearray | memoryview):
        return decode_frame(bytes(data))
    if len(data) > MAX_TEXT_BYTES:
        raise OversizedMessage(f"text message is {len(data)} characters, limit {MAX_TEXT_BYTES}")
    try:
        msg = _car_text_adapter.validate_json(data, strict=True)
    except ValidationError as exc:
        if (_json_object(data) or {}).get("type") == "frame":
            raise MalformedMessage("a frame must be a binary message") from None
        raise_for(exc, "car message", data)
    if isinstance(msg, Hello) and msg.protocol_version != PROTOCOL_VERSION:
        raise VersionMismatch(
            f"hello: protocol version {msg.protocol_version}, this side speaks {PROTOCOL_VERSION}"
        )
    return msg  # type: ignore[no-any-return]


def encode_server_message(msg: ServerMessage) -> str:
    """JSON text of a server -> car message."""
    return msg.model_dump_json()


def decode_server_message(data: str | bytes) -> ServerMessage:
    """Parse what the server sent; raises a WireError subclass for anything wrong with it."""
    if len(data) > MAX_TEXT_BYTES:
        raise OversizedMessage(f"server message is {len(data)} bytes, limit {MAX_TEXT_BYTES}")
    try:
        return _server_adapter.validate_json(data, strict=True)  # type: ignore[no-any-return]
    except ValidationError as exc:
        raise_for(exc, "server message", data)


def parse_command_body(data: dict[str, Any]) -> AnyCommand:
    """Validate a command body (e.g. a REST request's JSON) with the same rules the car applies."""
    try:
        return command_body_adapter.validate_python(data, strict=True)  # type: ignore[no-any-return]
    except ValidationError as exc:
        raise_for(exc, "command", "")  # a command is never a hello: nothing to re-read (nor re-serialise)
