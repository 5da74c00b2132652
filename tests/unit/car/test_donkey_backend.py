"""The Donkey hardware backend through fakes at the driver seam: an I2C bus and a VideoCapture of images."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from car_agent.backends.camera import CameraError, ThreadedCamera
from car_agent.backends.donkey import CameraSettings, DonkeyError, load_settings, open_donkey
from car_agent.backends.pca9685 import LED0_ON_L, MODE1, PRESCALE, prescale_for
from car_agent.drive import DriveLoop
from drivelab.core.types import Command, RealClock

pytestmark = pytest.mark.hardware

SETTINGS = """
[pwm]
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
max_throttle = 0.5
[camera]
width = 160
height = 120
timeout_s = 0.3
"""


class FakeI2C:
    """Registers of one PCA9685, as bytes written over the bus."""

    def __init__(self) -> None:
        self.regs: dict[tuple[int, int], int] = {}
        self.writes: list[tuple[int, int, int]] = []

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        assert 0 <= value <= 255
        self.writes.append((addr, reg, value))
        self.regs[(addr, reg)] = value

    def read_byte_data(self, addr: int, reg: int) -> int:
        return self.regs.get((addr, reg), 0)

    def ticks(self, channel: int, addr: int = 0x40) -> int:
        base = LED0_ON_L + 4 * channel
        return self.regs[(addr, base + 2)] | (self.regs[(addr, base + 3)] << 8)


class FakeVideoCapture:
    """cv2.VideoCapture's read/release over image files (BGR, as OpenCV delivers them), at ~fps."""

    def __init__(self, paths: list[Path], fps: float = 100.0) -> None:
        self.images = [np.asarray(cv2.imread(str(p))) for p in paths]
        self.i = 0
        self.fps = fps
        self.released = False
        self.fail = threading.Event()

    def read(self) -> tuple[bool, Any]:
        time.sleep(1.0 / self.fps)
        if self.fail.is_set():
            return False, None
        img = self.images[self.i % len(self.images)]
        self.i += 1
        return True, img.copy()

    def release(self) -> None:
        self.released = True


@pytest.fixture
def images(tmp_path: Path) -> list[Path]:
    paths = []
    for i, bgr in enumerate([(255, 0, 0), (0, 0, 255)]):  # blue, red
        img = np.zeros((240, 320, 3), np.uint8)
        img[:] = bgr
        path = tmp_path / f"frame{i}.png"
        cv2.imwrite(str(path), img)
        paths.append(path)
    return paths


def open_fake(
    tmp_path: Path, images: list[Path], text: str = SETTINGS
) -> tuple[Any, FakeI2C, FakeVideoCapture]:
    (tmp_path / "donkey.toml").write_text(text)
    bus, cap = FakeI2C(), FakeVideoCapture(images)

    def source(c: CameraSettings) -> FakeVideoCapture:
        return cap

    car = open_donkey(tmp_path / "donkey.toml", bus=lambda n: bus, source=source)
    return car, bus, cap


def test_pca9685_init_sets_the_prescaler_and_starts_neutral(tmp_path: Path, images: list[Path]) -> None:
    car, bus, _ = open_fake(tmp_path, images)
    try:
        assert bus.regs[(0x40, PRESCALE)] == prescale_for(60) == 101
        assert bus.regs[(0x40, MODE1)] & 0x80  # restarted after the prescale write
        assert bus.ticks(0) == 370 and bus.ticks(1) == 375  # ESC neutral, servo centred
    finally:
        car.close()


def test_calibration_maps_commands_to_pulses(tmp_path: Path, images: list[Path]) -> None:
    car, bus, _ = open_fake(tmp_path, images)
    try:
        assert car.apply(Command(1.0, 0.0)) == Command(1.0, 0.0)
        assert bus.ticks(1) == 460  # full left
        car.apply(Command(-1.0, 0.0))
        assert bus.ticks(1) == 290  # full right
        applied = car.apply(Command(0.0, 0.9))
        assert applied == Command(0.0, 0.5)  # max_throttle limit, reported as applied
        assert bus.ticks(0) == round(370 + 0.5 * 130)
        car.apply(Command(0.0, -0.5))
        assert bus.ticks(0) == round(370 - 0.5 * 150)
        car.apply(Command(float("nan"), 0.2))
        assert bus.ticks(1) == 375
        car.stop()
        assert (bus.ticks(0), bus.ticks(1)) == (370, 375)
    finally:
        car.close()


def test_camera_frames_come_back_rgb_resized_with_capture_times(tmp_path: Path, images: list[Path]) -> None:
    car, _, cap = open_fake(tmp_path, images)
    try:
        obs = [car.read() for _ in range(4)]
        assert all(o.image.shape == (120, 160, 3) and o.image.dtype == np.uint8 for o in obs)
        colours = {tuple(int(v) for v in o.image[60, 80]) for o in obs}
        assert colours <= {(0, 0, 255), (255, 0, 0)} and len(colours) == 2  # RGB blue and red
        assert [o.seq for o in obs] == [1, 2, 3, 4]
        assert all(b.capture_time > a.capture_time for a, b in itertools.pairwise(obs))
        cap.fail.set()
        with pytest.raises(CameraError, match="no camera frame"):
            for _ in range(3):  # a frame grabbed just before the failure may still come first
                car.read()
    finally:
        car.close()
    assert cap.released


def test_donkey_backend_in_the_drive_loop(tmp_path: Path, images: list[Path]) -> None:
    car, bus, _ = open_fake(tmp_path, images)
    loop = DriveLoop(car, lambda obs: Command(0.5, 0.3), RealClock(), hz=50.0)
    stats = loop.run(max_frames=5)
    assert stats.decisions == 5
    assert (bus.ticks(0), bus.ticks(1)) == (370, 375)  # the loop stops the car when it ends
    car.close()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("left_pwm = 460", "left_pwm = 290"), "differ"),
        (("stopped_pwm = 370", "stopped_pwm = 600"), "between"),
        (("channel = 0", "channel = 1"), "different PWM channels"),
        (("left_pwm = 460", "left_pwm = 5000"), "steering.left_pwm"),
        (("max_throttle = 0.5", "max_throttle = nan"), "max_throttle"),
        (("frequency_hz = 60", "frequency_hz = 60\nbogus = 1"), "pwm.bogus"),
        (("[camera]", "[camera"), "not valid TOML"),
    ],
)
def test_bad_settings_are_refused_with_the_field(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(SETTINGS.replace(*edit, 1))
    with pytest.raises(DonkeyError, match=message):
        load_settings(path)


def test_missing_settings_file_and_missing_smbus(tmp_path: Path) -> None:
    with pytest.raises(DonkeyError, match="cannot read"):
        load_settings(tmp_path / "nope.toml")
    (tmp_path / "ok.toml").write_text(SETTINGS)
    with pytest.raises(DonkeyError, match=r"smbus2|I2C bus"):  # no Pi here: no smbus2 or no bus
        open_donkey(tmp_path / "ok.toml")


def test_threaded_camera_returns_only_new_frames() -> None:
    class Slow:
        def __init__(self) -> None:
            self.n = 0

        def read(self) -> tuple[bool, Any]:
            time.sleep(0.05)
            self.n += 1
            return True, np.full((12, 16, 3), self.n, np.uint8)

        def release(self) -> None:
            pass

    cam = ThreadedCamera(Slow(), width=16, height=12, timeout_s=1.0)
    try:
        a, ta = cam.read()
        b, tb = cam.read()
        assert int(b[0, 0, 0]) > int(a[0, 0, 0]) and tb > ta
    finally:
        cam.close()
