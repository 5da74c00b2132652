"""The dashboard's JS modules in chromium: frame decoding, token handling, keyboard and gamepad mapping."""

from __future__ import annotations

import struct
from typing import Any

import pytest

from drivelab.core import viewer, wire
from tests.browser.browser_fixtures import StaticServer

pytestmark = pytest.mark.browser


FRAME_JS = """
async (bytes) => {
  const { decodeFrameMessage } = await import('/js/protocol.js');
  const buf = new Uint8Array(bytes).buffer;
  try {
    const { header: h, jpeg: j } = decodeFrameMessage(buf);
    return { ok: true, header: h, jpeg: Array.from(j) };
  } catch (err) {
    return { ok: false, name: err.name, message: err.message };
  }
}
"""

JPEG = bytes([255, 216, 1, 2, 255, 217])


def _viewer_frame() -> bytes:
    """A live frame exactly as the server encodes it (drivelab.core.viewer)."""
    h = wire.FrameHeader(seq=41, capture_time=2.5, steering=0.25, throttle=0.3, mode="teacher", label=0.2)
    vf = viewer.ViewerFrame(
        **h.model_dump(), car_id="sim-1", boot_id="b1", fps=20.0, recording_frames=7, server_time=1.0
    )
    return viewer.encode_viewer_frame(vf, JPEG)


def _raw(head: bytes, *, magic: bytes = wire.FRAME_MAGIC, version: int = wire.PROTOCOL_VERSION,
         length: int | None = None) -> bytes:  # fmt: skip
    return struct.pack(">4sBH", magic, version, len(head) if length is None else length) + head + JPEG


def test_frame_message_from_the_server_encoder_splits_header_and_jpeg(modules: Any) -> None:
    out = modules.evaluate(FRAME_JS, list(_viewer_frame()))
    assert out["ok"] is True and out["jpeg"] == list(JPEG)
    h = out["header"]
    assert (h["type"], h["car_id"], h["seq"], h["steering"], h["label"]) == ("frame", "sim-1", 41, 0.25, 0.2)
    assert h["recording_frames"] == 7 and h["fps"] == 20.0


GOOD = b'{"type":"frame","car_id":"c","seq":1}'


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_raw(GOOD, length=10_000), "bad frame header length"),
        (_raw(GOOD, length=0), "bad frame header length"),
        (_raw(GOOD, magic=b"XXXX"), "magic"),
        (_raw(GOOD, version=wire.PROTOCOL_VERSION + 1), "protocol version"),
        (_raw(b"not json"), "not UTF-8 JSON"),
        (_raw(b'{"type":"cars","car_id":"c","seq":1}'), 'lacks type "frame"'),
        (_raw(b'{"type":"frame","car_id":"c","seq":1.5}'), "integer seq"),
        (_raw(b'{"type":"frame","seq":3}'), "lacks car_id"),
        (b"DLF", "too short"),
    ],
)
def test_malformed_frame_messages_raise_protocol_error(modules: Any, data: bytes, message: str) -> None:
    out = modules.evaluate(FRAME_JS, list(data))
    assert out["ok"] is False
    assert out["name"] == "ProtocolError"
    assert message in out["message"]


def test_text_messages_are_validated(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { decodeTextMessage } = await import('/js/protocol.js');
          const attempt = (text) => {
            try { return decodeTextMessage(text).type; } catch (e) { return e.name; }
          };
          return [attempt('{"type":"cars","cars":[]}'), attempt('{"type":"cars"}'), attempt('[1]'),
                  attempt('{"type":"event","car_id":"c"}'), attempt('{"type":"future_thing"}'), attempt('{')];
        }"""
    )
    assert out == ["cars", "ProtocolError", "ProtocolError", "ProtocolError", "future_thing", "ProtocolError"]


def test_token_is_taken_out_of_the_fragment(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { splitTokenFromHash } = await import('/js/auth.js');
          return ['#token=abc', '#token=abc&view=2', '#view=2', '', '#token='].map(splitTokenFromHash);
        }"""
    )
    assert out == [
        {"token": "abc", "rest": ""},
        {"token": "abc", "rest": "#view=2"},
        {"token": None, "rest": "#view=2"},
        {"token": None, "rest": ""},
        {"token": None, "rest": ""},
    ]


def test_keyboard_steers_left_positive_and_ramps(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { keyboardCommand } = await import('/js/input.js');
          const seq = [];
          let steering = 0;
          for (let i = 0; i < 6; i++) {
            const c = keyboardCommand(new Set(['ArrowLeft', 'KeyW']), steering, 0.05, 0.4);
            steering = c.steering;
            seq.push(c);
          }
          return {
            left: seq.map((c) => c.steering), throttle: seq[0].throttle,
            right: keyboardCommand(new Set(['KeyD']), 0, 0.05, 0.4),
            released: keyboardCommand(new Set(), 1, 0.05, 0.4),
            brake: keyboardCommand(new Set(['ArrowDown']), 0, 0.05, 0.4),
            both: keyboardCommand(new Set(['ArrowLeft', 'ArrowRight']), 0.5, 0.05, 0.4),
          };
        }"""
    )
    assert out["left"] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0, 1.0])
    assert out["throttle"] == pytest.approx(0.4)
    assert out["right"] == pytest.approx({"steering": -0.2, "throttle": 0.0})
    assert out["released"] == {"steering": 0, "throttle": 0}
    assert out["brake"]["throttle"] == pytest.approx(-0.4)
    assert out["both"]["steering"] == 0


def test_gamepad_mapping_deadzone_triggers_and_estop(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const m = await import('/js/input.js');
          // A standard-mapping pad as the Gamepad API reports it: 4 axes, 17 buttons.
          const pad = (axes, values, pressed = []) => ({
            axes,
            buttons: Array.from({ length: 17 }, (_, i) => ({
              value: values[i] ?? 0, pressed: pressed.includes(i),
            })),
          });
          return {
            rest: m.gamepadCommand(pad([0.05, 0, 0, -0.03], {}), 0.5),
            stickRight: m.gamepadCommand(pad([1, 0, 0, 0], {}), 0.5),
            halfLeft: m.gamepadCommand(pad([-0.54, 0, 0, 0], {}), 0.5),
            trigger: m.gamepadCommand(pad([0, 0, 0, 0], { 7: 1 }), 0.5),
            brake: m.gamepadCommand(pad([0, 0, 0, 0], { 6: 1 }), 0.5),
            stickOverridesTrigger: m.gamepadCommand(pad([0, 0, 0, -1], { 7: 1 }), 0.25),
            estop: m.gamepadEstopPressed(pad([0, 0, 0, 0], {}, [1])),
            noEstop: m.gamepadEstopPressed(pad([0, 0, 0, 0], {}, [0])),
          };
        }"""
    )
    assert out["rest"] is None
    assert out["stickRight"] == pytest.approx({"steering": -1.0, "throttle": 0.0})
    assert out["halfLeft"]["steering"] == pytest.approx(0.5)
    assert out["trigger"] == pytest.approx({"steering": 0.0, "throttle": 0.5})
    assert out["brake"]["throttle"] == pytest.approx(-0.5)
    assert out["stickOverridesTrigger"]["throttle"] == pytest.approx(0.25)
    assert out["estop"] is True and out["noEstop"] is False


def test_page_without_a_token_asks_for_one(page: Any, static_web: StaticServer) -> None:
    from playwright.sync_api import expect

    page.goto(f"{static_web.url}/index.html")
    dialog = page.get_by_role("dialog", name="Operator token")
    expect(dialog).to_be_visible()
    expect(page.get_by_test_id("token-input")).to_be_focused()


def test_fragment_token_is_stored_and_stripped(page: Any, static_web: StaticServer) -> None:
    from playwright.sync_api import expect

    page.goto(f"{static_web.url}/index.html#token=secret-from-make-up")
    expect(page).to_have_url(f"{static_web.url}/index.html")
    assert page.evaluate("localStorage.getItem('drivelab.operatorToken')") == "secret-from-make-up"
    expect(page.get_by_role("dialog", name="Operator token")).to_be_hidden()
    # The static server has no websocket endpoint: the dashboard says so instead of failing silently.
    expect(page.get_by_test_id("ws-state")).to_have_attribute("data-state", "closed")


DRIVE_CONTROLLER_JS = """
async ({ canDrive }) => {
  const { DriveController } = await import('/js/driving.js');
  const win = new EventTarget();
  const sent = [], stops = [];
  const ctrl = new DriveController({
    getTarget: () => 'car-a', canDrive: () => canDrive,
    sendDrive: (carId, c) => sent.push([carId, c.steering, c.throttle]),
    estopAll: (source) => stops.push(source), getMaxThrottle: () => 0.5, onInputState: () => {},
  }, { win, nav: { getGamepads: () => [] } });
  ctrl.start();
  clearInterval(ctrl.timer);  // the test ticks by hand
  const key = (type, code, extra = {}) => {
    const init = { code, key: code === 'Space' ? ' ' : code, cancelable: true, ...extra };
    const ev = new KeyboardEvent(type, init);
    win.dispatchEvent(ev);
    return ev.defaultPrevented;
  };
  const ticks = (n) => { for (let i = 0; i < n; i++) ctrl.tick(); };
  ticks(3);
  const idle = sent.length;
  key('keydown', 'ArrowUp');
  ticks(4);
  const held = sent.length;
  key('keyup', 'ArrowUp');
  ticks(10);
  const spacePrevented = key('keydown', 'Space');
  key('keydown', 'Space', { repeat: true });
  const spaceUpPrevented = key('keyup', 'Space');
  ctrl.stop();
  return { idle, held, sent, stops, spacePrevented, spaceUpPrevented };
}
"""


def test_drive_controller_sends_while_held_then_five_stops(modules: Any) -> None:
    out = modules.evaluate(DRIVE_CONTROLLER_JS, {"canDrive": True})
    assert out["idle"] == 0, "nothing is sent while no input is active"
    assert out["held"] == 4
    assert out["sent"][:4] == [["car-a", 0, 0.5]] * 4
    assert out["sent"][4:] == [["car-a", 0, 0]] * 5, "five centred zero-throttle commands after release"
    assert out["stops"] == ["space bar"], "space e-stops once; auto-repeat is ignored"
    assert out["spacePrevented"] is True and out["spaceUpPrevented"] is True


def test_drive_controller_sends_nothing_unless_the_car_is_in_user_mode(modules: Any) -> None:
    out = modules.evaluate(DRIVE_CONTROLLER_JS, {"canDrive": False})
    assert out["sent"] == []
    assert out["stops"] == ["space bar"], "the space bar stops cars in every mode"


def test_arrow_keys_drive_unless_a_text_like_control_has_the_focus(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { isEditable } = await import('/js/driving.js');
          const input = (type) => Object.assign(document.createElement('input'), { type });
          return {
            text: isEditable(input('text')), number: isEditable(input('number')),
            range: isEditable(input('range')), radio: isEditable(input('radio')),
            checkbox: isEditable(input('checkbox')), select: isEditable(document.createElement('select')),
            button: isEditable(document.createElement('button')),
            body: isEditable(document.body), window: isEditable(window),
          };
        }"""
    )
    assert out == {
        "text": True, "number": True, "range": True, "select": True,
        "radio": False, "checkbox": False, "button": False, "body": False, "window": False,
    }  # fmt: skip


JOBS_JS = """
async () => {
  const { formatEta, formatJobData, formatProgress } = await import('/js/jobs_panel.js');
  const record = {
    kind: 'record', status: 'running',
    params: { laps: 3, seconds: null, mode: 'teacher', speed: 'fast', delay_ms: 0, track: 'tartu17' },
    progress: { phase: 'recording', frames: 400, laps: 1, frames_per_s: 812.4 },
  };
  const train = {
    kind: 'train', status: 'running',
    params: { architecture: 'linear', label_shift_ms: 50, session_ids: ['s1', 's2'], tags: [] },
    progress: { phase: 'loading' },
  };
  return {
    eta: [formatEta(42.4), formatEta(65), formatEta(null), formatEta(-1)],
    progress: [
      formatProgress({ status: 'queued', queue_position: 0, progress: { phase: 'queued' } }),
      formatProgress({ status: 'running', progress: { phase: 'loading' } }),
      formatProgress({ status: 'running', progress: { phase: 'training', epoch: 3, max_epochs: 20 } }),
      formatProgress(record),
    ],
    data: [formatJobData(record), formatJobData(train)],
  };
}
"""


def test_jobs_panel_formats_progress_and_eta(modules: Any) -> None:
    out = modules.evaluate(JOBS_JS)
    assert out == {
        "eta": ["42 s", "1 m 05 s", "–", "–"],
        "progress": ["queued (#1)", "loading data…", "epoch 3 / 20", "400 frames, 1 lap (812 frames/s)"],
        "data": ["record 3 laps, teacher, speed fast, delay 0 ms · tartu17", "linear, shift 50 ms · s1, s2"],
    }


API_JS = """
async (answers) => {
  const { ApiClient } = await import('/js/api.js');
  const seen = [];
  const realFetch = globalThis.fetch;
  globalThis.fetch = async (url, init) => {
    seen.push(`${init.method} ${url}`);
    const [status, body] = answers.shift();
    return new Response(JSON.stringify(body), { status, headers: { "Content-Type": "application/json" } });
  };
  try {
    const api = new ApiClient(() => "t");
    try {
      const result = await api.command("car-1", { kind: "load_model" });
      return { ok: true, result, seen };
    } catch (err) {
      const { name, message, commandId, status } = err;
      return { ok: false, name, message, commandId, status, seen };
    }
  } finally {
    globalThis.fetch = realFetch;
  }
}
"""


def _cmd(status: str, detail: str | None = None) -> dict[str, Any]:
    return {"command_id": "c1", "car_id": "car-1", "kind": "load_model", "status": status, "detail": detail,
            "sent_at": 1.0, "finished_at": None}  # fmt: skip


def test_a_pending_command_is_waited_for_until_the_car_acks_it(modules: Any) -> None:
    out = modules.evaluate(API_JS, [[202, _cmd("pending")], [200, _cmd("pending")], [200, _cmd("acked")]])
    assert out["ok"] and out["result"]["status"] == "acked"
    assert out["seen"] == [
        "POST /api/cars/car-1/commands",
        "GET /api/cars/car-1/commands/c1?wait=4",
        "GET /api/cars/car-1/commands/c1?wait=4",
    ]
    failed = modules.evaluate(API_JS, [[202, _cmd("pending")], [200, _cmd("failed", "sha256 mismatch")]])
    assert not failed["ok"] and failed["message"] == "load_model failed: sha256 mismatch"
    assert failed["commandId"] == "c1"


def test_a_refused_or_unanswered_command_rejects_with_the_servers_words_and_its_id(modules: Any) -> None:
    refused = modules.evaluate(
        API_JS, [[409, {"detail": "load_model refused by car-1: busy", "command_id": "c7"}]]
    )
    assert (refused["ok"], refused["name"], refused["status"]) == (False, "ApiError", 409)
    assert refused["message"] == "load_model refused by car-1: busy" and refused["commandId"] == "c7"
    late = modules.evaluate(
        API_JS, [[504, {"detail": "load_model: no ack from car-1 within 2 s", "command_id": "c8"}]]
    )
    assert (
        late["status"] == 504
        and late["message"].startswith("load_model: no ack")
        and late["commandId"] == "c8"
    )
    gone = modules.evaluate(API_JS, [[409, {"detail": "car car-1 is not connected"}]])
    assert gone["commandId"] is None and gone["message"].endswith("409 car car-1 is not connected")
