"""What every bridge shares: the errors, the `Batch` of samples, the `Stats` counters,
opening a port, and the `Bridge` base class (port, silence timeout, context manager).

The bridges themselves live in `stream.py`, `ascii.py` and `usb_iss.py`; `bridges.py`
gathers them and picks one by name (`make_bridge`).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from . import adis16405 as adis
from ..errors import InputError

# --- errors ------------------------------------------------------------------------------


class BridgeError(InputError):
    """A bridge could not deliver samples; the message names the bridge and the port."""


class PortVanished(BridgeError):
    """The port went away (adapter unplugged, bridge reset, socket closed)."""


class Silence(BridgeError):
    """Nothing valid arrived within the timeout."""


class BadReplies(BridgeError):
    """The adapter kept answering, but no reply passed its checks in the tries allowed."""


# --- samples -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Batch:
    """Samples read together: `t` (n,) s, `seq` (n,) int, `words` (n, 12) uint16 in
    `adis16405.BURST_ORDER` (flags included), `diag` (n,) DIAG_STAT (0 if not read)."""

    t: np.ndarray
    seq: np.ndarray
    words: np.ndarray
    diag: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def empty(cls) -> "Batch":
        return cls(np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, adis.BURST_WORDS), dtype=np.uint16),
                   np.zeros(0, dtype=np.int64))


@dataclasses.dataclass
class Stats:
    """What a bridge saw. `samples` and `ea_events` count delivered samples (an EA event is
    a sample with EA set on any word).

    stream: `crc_errors`, `garbage_bytes`, `gaps`, `missing`, `dropped`, `restarts`
    (see `stream.py`). ascii: `bad_lines`. usb-iss: `retries` (commands sent again),
    `rejected_replies` (a reply came and failed a check), `missed_replies` (no reply
    within the wait), `stray_bytes` (bytes that were no reply to the command just sent:
    found in the input before a command, or left over after a rejected reply)."""

    samples: int = 0
    ea_events: int = 0
    crc_errors: int = 0
    bad_lines: int = 0
    garbage_bytes: int = 0
    gaps: int = 0
    missing: int = 0
    dropped: int = 0
    restarts: int = 0
    retries: int = 0
    rejected_replies: int = 0
    missed_replies: int = 0
    stray_bytes: int = 0

    def summary(self, bridge: str) -> str:
        """One line, with only the counters that apply to `bridge`."""
        parts = [f"{self.samples} samples"]
        if bridge == "stream":
            parts.append(f"{self.crc_errors} CRC errors")
            parts.append(f"{self.gaps} gaps ({self.missing} frames missing: {self.missing - self.dropped} "
                         f"rejected by CRC, {self.dropped} dropped)")
            parts.append(f"{self.garbage_bytes} garbage bytes")
            if self.restarts:
                parts.append(f"{self.restarts} bridge restarts")
        if bridge == "ascii":
            parts.append(f"{self.bad_lines} bad lines")
        if bridge != "ascii":
            parts.append(f"{self.ea_events} EA events")
        if bridge == "usb-iss":
            parts.append(f"{self.retries} retries ({self.rejected_replies} rejected replies, "
                         f"{self.missed_replies} missing replies)")
            parts.append(f"{self.stray_bytes} stray bytes")
        return ", ".join(parts)


# --- ports -------------------------------------------------------------------------------


def open_port(url: str, *, baudrate: int = 115200, timeout: float = 0.05):
    """`serial.serial_for_url(url)`, with failures as `BridgeError`s that say what to try."""
    import serial

    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, write_timeout=2.0)
    except (serial.SerialException, OSError, ValueError) as e:
        raise BridgeError(
            f"cannot open --port {url}: {e}; give a serial device (/dev/ttyUSB0, /dev/ttyACM0, COM3) or a "
            f"pyserial URL (socket://host:port, rfc2217://host:port); `python -m serial.tools.list_ports` lists ports"
        ) from None


class Bridge:
    """Common part of the bridges: the port, the counters and the silence timeout.

    **Arguments:**
    - `port`: anything `serial.serial_for_url` opens.
    - `timeout`: seconds without a valid sample before `Silence` is raised.
    - `baudrate`: for UART bridges (USB CDC devices such as the USB-ISS ignore it).
    - `gyro_range`: ±°/s the IMU is set to (stream/ascii cannot ask it; usb-iss reads it
      from SENS_AVG unless given, and then writes it).
    """

    name = ""

    def __init__(self, port: str, *, timeout: float = 2.0, baudrate: int = 115200, gyro_range: int | None = None):
        if not timeout > 0:
            raise InputError(f"the timeout must be positive seconds, got {timeout}")
        if gyro_range is not None and gyro_range not in adis.GYRO_DPS_PER_LSB:
            raise InputError(f"--gyro-range must be 300, 150 or 75 (°/s), got {gyro_range}")
        self.port = port
        self.timeout = float(timeout)
        self.baudrate = baudrate
        self.gyro_range = gyro_range or 300
        self.stats = Stats()
        self.ser = None
        self._t0 = None

    # context manager
    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def open(self):
        """Open the port and run the bridge's start-up sequence."""
        self.ser = open_port(self.port, baudrate=self.baudrate, timeout=min(0.05, self.timeout))
        self._t0 = time.monotonic()
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self):
        if self.ser is not None:
            try:
                self.ser.close()
            except Exception:  # closing a vanished port may fail; nothing is left to save
                pass
            self.ser = None

    def _start(self):
        pass

    def read(self, max_samples: int | None = None) -> Batch:
        """Block until at least one sample (at most `max_samples`) has arrived; raises
        `Silence` after `timeout` s without one and `PortVanished` if the port goes away."""
        raise NotImplementedError

    def discard_pending(self):
        """Drop whatever has queued up (e.g. while waiting for a person), without counting
        it as lost."""
        try:
            self.ser.reset_input_buffer()
        except Exception as e:
            raise self._vanished(e) from None

    def _now(self) -> float:
        return time.monotonic() - self._t0

    def _vanished(self, e) -> PortVanished:
        return PortVanished(f"the {self.name} bridge on {self.port} went away after {self.stats.samples} samples ({e})")

    def _silence(self, what: str) -> Silence:
        return Silence(f"no {what} from the {self.name} bridge on {self.port} for {self.timeout:g} s; "
                       f"check that it is plugged in, powered and that --port and --bridge are right")

    def _count(self, batch: Batch) -> Batch:
        self.stats.samples += len(batch)
        self.stats.ea_events += int(np.count_nonzero((batch.words & adis.EA_BIT).any(axis=1)))
        return batch

    def _read_bytes(self, deadline: float, what: str) -> bytes:
        """Whatever is waiting on the port (at least one byte), or `Silence` at `deadline`."""
        import serial

        while True:
            try:
                data = self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError) as e:
                raise self._vanished(e) from None
            if data:
                return data
            if time.monotonic() >= deadline:
                raise self._silence(what)
