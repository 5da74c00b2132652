"""The Donkey car hardware backend: camera + PCA9685 PWM steering and throttle, calibrated from a TOML file.

Calibration follows Donkey's own (`STEERING_LEFT_PWM`, `THROTTLE_FORWARD_PWM`, ... in its myconfig.py):
pulse widths in PCA9685 ticks (1/4096 of the PWM period, 60 Hz by default). Steering maps linearly
from left_pwm (steering +1, our left) to right_pwm (steering -1); throttle maps 0..1 onto
stopped_pwm..forward_pwm and -1..0 onto reverse_pwm..stopped_pwm. A settings file:

    [pwm]
    i2c_bus = 1
    address = 0x40
    frequency_hz = 60
    [steering]
    channel = 1
    left_pwm = 460
    right_pwm = 290
    [throttle]
    channel = 0
    forward_pwm = 500
    stopped_pwm = 370
    reverse_pwm = 220
    max_throttle = 0.6     # hard limit on forward and reverse throttle
    [camera]
    type = "opencv"        # or "picamera2"
    source = 0             # device index, file or URL (opencv)
    width = 160
    height = 120
    fps = 20
    rotate180 = false
"""

from __future__ import annotations

import threading
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from car_agent.backends.camera import CameraError, FrameSource, Picamera2Source, ThreadedCamera, open_opencv
from car_agent.backends.pca9685 import PCA9685, I2CBus, PWMError, open_i2c_bus
from drivelab.core.errors import DrivelabError
from drivelab.core.types import Command, Observation

Ticks = Annotated[int, Field(ge=0, le=4095)]
Channel = Annotated[int, Field(ge=0, le=15)]


class DonkeyError(DrivelabError, RuntimeError):
    """The Donkey backend cannot start: bad settings file, or hardware that does not answer."""


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class PWMSettings(_Section):
    i2c_bus: Annotated[int, Field(ge=0, le=32)] = 1
    address: Annotated[int, Field(ge=0x03, le=0x77)] = 0x40
    frequency_hz: Annotated[float, Field(ge=40.0, le=1000.0)] = 60.0


class SteeringSettings(_Section):
    channel: Channel = 1
    left_pwm: Ticks = 460
    right_pwm: Ticks = 290

    @model_validator(mode="after")
    def _distinct(self) -> SteeringSettings:
        if self.left_pwm == self.right_pwm:
            raise ValueError("steering left_pwm and right_pwm must differ")
        return self


class ThrottleSettings(_Section):
    channel: Channel = 0
    forward_pwm: Ticks = 500
    stopped_pwm: Ticks = 370
    reverse_pwm: Ticks = 220
    max_throttle: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0

    @model_validator(mode="after")
    def _ordered(self) -> ThrottleSettings:
        lo, hi = sorted((self.forward_pwm, self.reverse_pwm))
        if not lo < self.stopped_pwm < hi:
            raise ValueError("throttle stopped_pwm must lie strictly between reverse_pwm and forward_pwm")
        return self


class CameraSettings(_Section):
    type: Literal["opencv", "picamera2"] = "opencv"
    source: int | str = 0
    width: Annotated[int, Field(ge=16, le=4096)] = 160
    height: Annotated[int, Field(ge=12, le=4096)] = 120
    fps: Annotated[float, Field(gt=0.0, le=240.0)] = 20.0
    rotate180: bool = False
    timeout_s: Annotated[float, Field(gt=0.0, le=10.0)] = 1.0


class DonkeySettings(_Section):
    """The whole settings file, validated."""

    pwm: PWMSettings = PWMSettings()
    steering: SteeringSettings = SteeringSettings()
    throttle: ThrottleSettings = ThrottleSettings()
    camera: CameraSettings = CameraSettings()

    @model_validator(mode="after")
    def _channels(self) -> DonkeySettings:
        if self.steering.channel == self.throttle.channel:
            raise ValueError("steering and throttle must be on different PWM channels")
        return self


def load_settings(path: str | Path) -> DonkeySettings:
    """Read and validate a Donkey settings TOML file; raises DonkeyError with the offending field."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DonkeyError(f"cannot read Donkey settings {p}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise DonkeyError(f"{p} is not valid TOML: {exc}") from None
    try:
        return DonkeySettings.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(x) for x in first["loc"]) or "file"
        raise DonkeyError(f"{p}: {where}: {first['msg']}") from None


def steering_ticks(s: SteeringSettings, steering: float) -> int:
    """Pulse for a steering value in [-1, 1] (> 0 left)."""
    return round(s.right_pwm + (steering + 1.0) / 2.0 * (s.left_pwm - s.right_pwm))


def throttle_ticks(t: ThrottleSettings, throttle: float) -> int:
    """Pulse for a throttle value in [-1, 1]."""
    if throttle >= 0:
        return round(t.stopped_pwm + throttle * (t.forward_pwm - t.stopped_pwm))
    return round(t.stopped_pwm + throttle * (t.stopped_pwm - t.reverse_pwm))


class DonkeyBackend:
    """CarBackend of a Donkey car: a threaded camera and a PCA9685 driving the servo and the ESC."""

    def __init__(self, settings: DonkeySettings, pwm: PCA9685, camera: ThreadedCamera) -> None:
        self.settings = settings
        self.pwm = pwm
        self.camera = camera
        self._seq = 0
        self._lock = threading.Lock()
        self.stop()  # the ESC arms on the neutral pulse; the servo centres

    def read(self) -> Observation:
        image, t = self.camera.read()
        self._seq += 1
        return Observation(image=image, capture_time=t, seq=self._seq)

    def apply(self, command: Command) -> Command:
        c = command.clamped()
        limit = self.settings.throttle.max_throttle
        applied = Command(c.steering, max(-limit, min(limit, c.throttle)))
        with self._lock:
            self.pwm.set_pulse(
                self.settings.steering.channel, steering_ticks(self.settings.steering, applied.steering)
            )
            self.pwm.set_pulse(
                self.settings.throttle.channel, throttle_ticks(self.settings.throttle, applied.throttle)
            )
        return applied

    def stop(self) -> None:
        """Neutral throttle first (it matters more), then centred steering."""
        with self._lock:
            self.pwm.set_pulse(self.settings.throttle.channel, self.settings.throttle.stopped_pwm)
            self.pwm.set_pulse(self.settings.steering.channel, steering_ticks(self.settings.steering, 0.0))

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self.camera.close()


def open_donkey(
    path: str | Path,
    *,
    bus: Callable[[int], I2CBus] = open_i2c_bus,
    source: Callable[[CameraSettings], FrameSource] | None = None,
) -> DonkeyBackend:
    """Open the car a settings file describes; `bus` and `source` are the driver seams (tests fake them)."""
    settings = load_settings(path)
    cam = settings.camera

    def default_source(c: CameraSettings) -> FrameSource:
        if c.type == "picamera2":
            return Picamera2Source(c.width, c.height, c.fps)
        return open_opencv(c.source, c.width, c.height, c.fps)

    try:
        pwm = PCA9685(bus(settings.pwm.i2c_bus), settings.pwm.address, settings.pwm.frequency_hz)
        frames = (source or default_source)(cam)
    except (PWMError, CameraError) as exc:
        raise DonkeyError(str(exc)) from exc
    camera = ThreadedCamera(
        frames, width=cam.width, height=cam.height, rotate180=cam.rotate180, timeout_s=cam.timeout_s
    )
    return DonkeyBackend(settings, pwm, camera)
