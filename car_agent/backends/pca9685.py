"""PCA9685 16-channel PWM driver (the Donkey car's servo/ESC board), on an smbus-style I2C seam.

The seam is `I2CBus`: `write_byte_data(addr, reg, value)` and `read_byte_data(addr, reg)`, which is what
`smbus2.SMBus` offers on the Raspberry Pi, and what tests fake. Register map and the prescale formula are
from the NXP PCA9685 datasheet (25 MHz internal oscillator, 12-bit counter).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

from drivelab.core.errors import DrivelabError

MODE1 = 0x00
MODE2 = 0x01
PRESCALE = 0xFE
LED0_ON_L = 0x06
ALL_LED_ON_L = 0xFA
MODE1_RESTART = 0x80
MODE1_SLEEP = 0x10
MODE1_ALLCALL = 0x01
MODE2_OUTDRV = 0x04
OSC_HZ = 25_000_000


class PWMError(DrivelabError, RuntimeError):
    """The PWM board could not be opened or written."""


class I2CBus(Protocol):
    """The smbus2.SMBus subset the driver uses."""

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...


def open_i2c_bus(bus: int) -> I2CBus:
    """The Raspberry Pi's I2C bus through smbus2 (only needed on the car)."""
    try:
        from smbus2 import SMBus  # type: ignore[import-not-found]
    except ImportError as exc:
        raise PWMError("the Donkey backend needs smbus2 on the car: pip install smbus2") from exc
    try:
        return SMBus(bus)  # type: ignore[no-any-return]
    except OSError as exc:
        raise PWMError(f"cannot open I2C bus {bus}: {exc}") from exc


def prescale_for(frequency_hz: float) -> int:
    """PRESCALE register value for a PWM frequency (datasheet 7.3.5)."""
    return max(3, min(255, round(OSC_HZ / (4096 * frequency_hz)) - 1))


class PCA9685:
    """Sets 12-bit pulse widths ("ticks" of 1/4096 of the PWM period) on the board's channels."""

    def __init__(
        self,
        bus: I2CBus,
        address: int = 0x40,
        frequency_hz: float = 60.0,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.bus = bus
        self.address = address
        self._sleep = sleep
        try:
            self._write(ALL_LED_ON_L, 0, 0, 0, 0)  # all channels off until told otherwise
            self.bus.write_byte_data(address, MODE2, MODE2_OUTDRV)
            self.bus.write_byte_data(address, MODE1, MODE1_ALLCALL)
            sleep(0.005)  # oscillator start-up
            self.set_frequency(frequency_hz)
        except OSError as exc:
            raise PWMError(f"PCA9685 at 0x{address:02x} did not answer: {exc}") from exc

    def set_frequency(self, frequency_hz: float) -> None:
        """Set the PWM period; the prescaler may only be written while the oscillator sleeps."""
        old = self.bus.read_byte_data(self.address, MODE1)
        self.bus.write_byte_data(self.address, MODE1, (old & 0x7F) | MODE1_SLEEP)
        self.bus.write_byte_data(self.address, PRESCALE, prescale_for(frequency_hz))
        self.bus.write_byte_data(self.address, MODE1, old)
        self._sleep(0.005)
        self.bus.write_byte_data(self.address, MODE1, old | MODE1_RESTART)

    def set_pulse(self, channel: int, ticks: int) -> None:
        """Output a pulse `ticks`/4096 of the period long on `channel` (0..15)."""
        if not 0 <= channel <= 15:
            raise PWMError(f"PCA9685 channel must be 0..15, got {channel}")
        ticks = max(0, min(4095, int(ticks)))
        try:
            self._write(LED0_ON_L + 4 * channel, 0, 0, ticks & 0xFF, ticks >> 8)
        except OSError as exc:
            raise PWMError(f"PCA9685 write to channel {channel} failed: {exc}") from exc

    def _write(self, register: int, *values: int) -> None:
        for i, v in enumerate(values):
            self.bus.write_byte_data(self.address, register + i, v)
