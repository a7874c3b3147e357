"""Transports that bring ADIS16405 samples from a serial port: `usb-iss`, `stream`, `ascii`.

Every port is opened with `serial.serial_for_url`, so a device path (`/dev/ttyUSB0`,
`/dev/ttyACM0`, `COM3`) and pyserial's URLs (`loop://`, `socket://host:port`,
`rfc2217://host:port`) all work. Each bridge yields `Batch`es of raw 16-bit burst words
(ND/EA flags included) with a time and a sequence number; decoding to physical units is
`jaxcal.device.adis16405.decode_burst`, with the gyro range in `bridge.gyro_range`.

**usb-iss** — a Devantech USB-ISS USB-to-SPI adapter wired to the IMU
(`shared/reference/USB-ISS.md`). On open: read the adapter version (`5A 01`, module id must
be `07`), set SPI mode 3 at 1 MHz (`5A 02 93 05` → `FF 00`), read PRODUCT_ID (0x4015 or
0x4105, anything else stops with the value named), optionally write SMPL_PRD, read SENS_AVG
(the gyro range) and optionally write it; then poll bursts (`61 3E 00` + 24 × `00`; reply
`FF`, two don't-care bytes, 12 words). When a burst word has EA set, DIAG_STAT is read
(it clears on read) and kept with that sample. If SMPL_PRD selects the low-power mode
(>= 0x0A, SCLK <= 300 kHz) the SPI clock is lowered to 300 kHz (`5A 02 93 13`).
Register reads take two transfers (`61 addr 00`, then `61 00 00`), as SPI reads on the
ADIS16405 answer one frame late; no pipelining.

**stream** — binary frames from a microcontroller bridge, defined by jaxcal
(`docs/stream-format.md`). 36 bytes, big-endian:

    offset  size  field
         0     2  sync, AD 16
         2     2  seq: frame counter, +1 per frame, wraps 65535 -> 0
         4     4  t_us: bridge time of the sample in microseconds, wraps at 2**32
         8     2  diag: DIAG_STAT as read by the bridge when a word has EA set, else 0
        10    24  the 12 burst words exactly as clocked out of the IMU
        34     2  CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
                  XOR) of bytes 2..33 (seq through the burst)

The reader looks for the sync bytes, checks the CRC and resynchronises after anything
else: bytes that belong to no frame are counted as `garbage_bytes`; a frame whose CRC fails
is counted in `crc_errors` when another frame begins right after it (otherwise its bytes
count as garbage: a false sync in noise cannot be told from a wrecked frame), and the
search resumes one byte later. Sequence gaps are counted in `gaps` (events) and `missing`
(frames); `dropped` are the missing frames not accounted for by CRC rejections. A jump of
more than 32767 backwards is taken as a bridge restart (`restarts`), not as loss.

**ascii** — text lines of 12 integers in burst order (raw LSB, no flags), separated by
commas and/or blanks. Signed words may be given sign-extended (−8192..8191) or as unsigned
two's-complement codes (0..16383, 16383 = −1); each value is checked against its register's
range. Lines that are not 12 such integers are counted in `bad_lines` and skipped. ASCII
carries no ND/EA flags and no DIAG_STAT: those are recorded as 0.

Failures raise `BridgeError` (a `jaxcal.files.io.InputError`): `PortVanished` when the port
goes away, `Silence` when nothing valid arrives for `timeout` seconds (both name the bridge
and the port).
"""

from __future__ import annotations

import binascii
import dataclasses
import re
import struct
import time

import numpy as np

from . import adis16405 as adis
from ..errors import InputError

BRIDGES = ("usb-iss", "stream", "ascii")

# --- errors ------------------------------------------------------------------------------


class BridgeError(InputError):
    """A bridge could not deliver samples; the message names the bridge and the port."""


class PortVanished(BridgeError):
    """The port went away (adapter unplugged, bridge reset, socket closed)."""


class Silence(BridgeError):
    """Nothing valid arrived within the timeout."""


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
    a sample with EA set on any word)."""

    samples: int = 0
    ea_events: int = 0
    crc_errors: int = 0
    bad_lines: int = 0
    garbage_bytes: int = 0
    gaps: int = 0
    missing: int = 0
    dropped: int = 0
    restarts: int = 0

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
        return ", ".join(parts)


# --- the stream frame format -------------------------------------------------------------

SYNC = b"\xad\x16"
_HEAD = struct.Struct(">HIH")  # seq, t_us, diag
FRAME_BYTES = len(SYNC) + _HEAD.size + adis.BURST_BYTES + 2
_CRC_END = FRAME_BYTES - 2


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); check value of b'123456789' is 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


def pack_frame(seq: int, t_us: int, diag: int, burst: bytes) -> bytes:
    """One stream frame (see the module docstring); `seq` and `t_us` are wrapped."""
    if len(burst) != adis.BURST_BYTES:
        raise ValueError(f"a burst is {adis.BURST_BYTES} bytes, got {len(burst)}")
    body = _HEAD.pack(seq & 0xFFFF, t_us & 0xFFFFFFFF, diag & 0xFFFF) + bytes(burst)
    return SYNC + body + crc16(body).to_bytes(2, "big")


class FrameParser:
    """Incremental parser of the stream format: `feed(bytes)` → list of
    `(seq, t_us, diag, burst_bytes)` with the sequence and time unwrapped; counters in
    `stats`."""

    def __init__(self, stats: Stats | None = None):
        self.stats = stats if stats is not None else Stats()
        self._buf = bytearray()
        self._crc_since_good = 0
        self.reset_sequence()

    def reset_sequence(self):
        """Forget the last sequence number (after deliberately discarding input)."""
        self._seq = None  # last raw seq
        self._seq_unwrapped = -1
        self._t_raw = None
        self._t_wraps = 0

    def clear(self):
        self._buf.clear()
        self._crc_since_good = 0
        self.reset_sequence()

    def feed(self, data: bytes, max_frames: int | None = None) -> list:
        self._buf += data
        buf, st, out = self._buf, self.stats, []
        pos, n = 0, len(buf)
        while max_frames is None or len(out) < max_frames:
            i = buf.find(SYNC, pos)
            if i < 0:
                # keep a trailing first sync byte: it may be half of a sync
                keep = 1 if n > pos and buf[n - 1] == SYNC[0] else 0
                st.garbage_bytes += n - pos - keep
                pos = n - keep
                break
            st.garbage_bytes += i - pos
            pos = i
            if n - i < FRAME_BYTES:
                break
            frame = bytes(buf[i:i + FRAME_BYTES])
            if crc16(frame[2:_CRC_END]) == int.from_bytes(frame[_CRC_END:], "big"):
                out.append(self._accept(frame))
                pos = i + FRAME_BYTES
                continue
            # A wrecked frame or a false sync: a frame that starts right after it decides.
            if n - i < FRAME_BYTES + len(SYNC):
                break  # wait for the bytes that decide
            if buf[i + FRAME_BYTES:i + FRAME_BYTES + len(SYNC)] == SYNC:
                st.crc_errors += 1
                self._crc_since_good += 1
                pos = i + FRAME_BYTES
            else:
                st.garbage_bytes += 1
                pos = i + 1
        del buf[:pos]
        return out

    def _accept(self, frame: bytes):
        seq, t_us, diag = _HEAD.unpack_from(frame, 2)
        st = self.stats
        if self._seq is not None:
            gap = (seq - self._seq - 1) & 0xFFFF
            if gap > 0x7FFF:  # far backwards: the bridge restarted its counter (and its clock)
                st.restarts += 1
                gap = 0
            else:
                if gap:
                    st.gaps += 1
                    st.missing += gap
                    st.dropped += max(0, gap - self._crc_since_good)
                if t_us < self._t_raw:
                    self._t_wraps += 1
            self._seq_unwrapped += gap + 1
        else:
            self._seq_unwrapped = seq
        self._seq, self._t_raw = seq, t_us
        self._crc_since_good = 0
        return self._seq_unwrapped, t_us + (self._t_wraps << 32), diag, frame[10:_CRC_END]


# --- ascii lines -------------------------------------------------------------------------

_SPLIT = re.compile(rb"[,\s]+")
_MAX_LINE = 4096


def parse_ascii_line(line: bytes) -> np.ndarray | None:
    """12 integers in burst order → (12,) uint16 words (flags clear), or None if the line
    is not 12 integers within their registers' ranges (`adis16405.words_from_codes`)."""
    fields = _SPLIT.split(line.strip())
    if len(fields) != adis.BURST_WORDS:
        return None
    try:
        return adis.words_from_codes([int(f) for f in fields])
    except ValueError:
        return None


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


class StreamBridge(Bridge):
    """The jaxcal stream format (see the module docstring and `docs/stream-format.md`).
    `t` is the bridge's timestamp (s, unwrapped), `seq` its frame counter (unwrapped)."""

    name = "stream"

    def __init__(self, port, **kw):
        super().__init__(port, **kw)
        self.parser = FrameParser(self.stats)

    def read(self, max_samples=None):
        deadline = time.monotonic() + self.timeout
        frames = self.parser.feed(b"", max_samples)
        while not frames:
            frames = self.parser.feed(self._read_bytes(deadline, "valid frame"), max_samples)
        seq, t_us, diag, bursts = zip(*frames)
        return self._count(Batch(np.array(t_us) * 1e-6, np.array(seq, dtype=np.int64),
                                 adis.words_from_bytes(b"".join(bursts)), np.array(diag, dtype=np.int64)))

    def discard_pending(self):
        super().discard_pending()
        self.parser.clear()


class AsciiBridge(Bridge):
    """Lines of 12 integers (see the module docstring). `t` is host time since the port was
    opened; `seq` counts the lines accepted."""

    name = "ascii"

    def __init__(self, port, **kw):
        super().__init__(port, **kw)
        self._buf = bytearray()

    def read(self, max_samples=None):
        deadline = time.monotonic() + self.timeout
        words = []
        while True:
            while max_samples is None or len(words) < max_samples:
                end = self._buf.find(b"\n")
                if end < 0:
                    break
                line = bytes(self._buf[:end])
                del self._buf[:end + 1]
                if not line.strip():
                    continue
                w = parse_ascii_line(line)
                if w is None:
                    self.stats.bad_lines += 1
                else:
                    words.append(w)
            if words:
                break
            self._buf += self._read_bytes(deadline, "valid line")
            if len(self._buf) > _MAX_LINE and b"\n" not in self._buf:
                # no end of line in sight (binary noise, wrong --bridge): one bad line, start over
                self.stats.bad_lines += 1
                self._buf.clear()
        n = len(words)
        seq = self.stats.samples + np.arange(n)
        return self._count(Batch(np.full(n, self._now()), seq, np.array(words, dtype=np.uint16),
                                 np.zeros(n, dtype=np.int64)))

    def discard_pending(self):
        super().discard_pending()
        self._buf.clear()


# --- USB-ISS -----------------------------------------------------------------------------

ISS_MODULE_ID = 0x07
ISS_SPI_MODE3 = 0x93
ISS_DIVISOR_1MHZ = 0x05  # SCK = 6 MHz / (divisor + 1)
ISS_DIVISOR_300KHZ = 0x13
ISS_NACK_REASONS = {0x05: "unknown command", 0x06: "internal error 1", 0x07: "internal error 2"}
ISS_MAX_TRANSFER = 62


class UsbIssBridge(Bridge):
    """An ADIS16405 behind a Devantech USB-ISS (see the module docstring).

    Extra arguments: `rate` (Hz: SMPL_PRD is set to the nearest rate and bursts are polled at
    it; None leaves SMPL_PRD alone and polls as fast as the adapter answers), `taps_log2`
    (SENS_AVG filter M), and `gyro_range` (written to SENS_AVG when given).
    `t` is host time since the port was opened; `seq` counts the bursts. Samples the IMU
    makes between two polls are not seen (a burst has no counter); a poll faster than the
    IMU's rate returns the same sample again with ND clear (recorded, with `nd` = 0)."""

    name = "usb-iss"

    def __init__(self, port, *, rate: float | None = None, taps_log2: int | None = None, **kw):
        self._set_range = kw.get("gyro_range")
        super().__init__(port, **kw)
        if rate is not None and not (rate > 0 and rate <= adis.FULL_RATE_HZ * 1.0001):
            raise InputError(f"--rate must be in (0, {adis.FULL_RATE_HZ:.1f}] Hz (the ADIS16405's range), got {rate}")
        if taps_log2 is not None and not 0 <= taps_log2 <= 7:
            raise InputError(f"the SENS_AVG filter setting must be 0..7 (2**M taps), got {taps_log2}")
        self.rate = rate
        self.taps_log2 = taps_log2
        self.product_id = None
        self.version = None
        self.smpl_prd = None
        self.sens_avg = None
        self._next_poll = None

    # -- adapter commands
    def _exchange(self, cmd: bytes, n_reply: int, what: str) -> bytes:
        """Send one command and read its `n_reply`-byte reply (a NACK may be shorter)."""
        import serial

        try:
            self.ser.write(cmd)
        except (serial.SerialException, OSError) as e:
            raise self._vanished(e) from None
        deadline = time.monotonic() + self.timeout
        reply = bytearray()
        while len(reply) < n_reply:
            try:
                chunk = self.ser.read(n_reply - len(reply))
            except (serial.SerialException, OSError) as e:
                raise self._vanished(e) from None
            reply += chunk
            if reply[:1] == b"\x00" and not chunk:
                break  # a NACK: do not wait for bytes that will not come
            if not chunk and time.monotonic() >= deadline:
                raise Silence(f"no reply from the USB-ISS on {self.port} to {cmd[:4].hex(' ').upper()}"
                              f"{' …' if len(cmd) > 4 else ''} ({what}) within {self.timeout:g} s; check that "
                              f"--port is the USB-ISS (USB ID 04D8:FFEE) and that it is plugged in")
        return bytes(reply)

    def _set_spi(self, divisor: int):
        cmd = bytes([0x5A, 0x02, ISS_SPI_MODE3, divisor])
        reply = self._exchange(cmd, 2, "set SPI mode 3")
        if reply != b"\xff\x00":
            reason = reply[1] if len(reply) > 1 else None
            why = (f"NACK 0x{reason:02X}: {ISS_NACK_REASONS.get(reason, 'unknown reason')}" if reply[:1] == b"\x00"
                   else f"reply {reply.hex(' ').upper()}")
            raise BridgeError(f"the USB-ISS on {self.port} refused SPI mode 3 at "
                              f"{6000 / (divisor + 1):.0f} kHz ({cmd.hex(' ').upper()} → {why}); "
                              f"unplug and replug the adapter, and check its firmware")

    def transfer(self, data: bytes) -> bytes:
        """One SPI transfer with CS held low (`61 d1 … dn`); returns the n bytes read."""
        if not 0 < len(data) <= ISS_MAX_TRANSFER:
            raise ValueError(f"a USB-ISS transfer is 1..{ISS_MAX_TRANSFER} bytes, got {len(data)}")
        reply = self._exchange(b"\x61" + data, len(data) + 1, "SPI transfer")
        if reply[0] != 0xFF:
            raise BridgeError(f"the USB-ISS on {self.port} failed an SPI transfer "
                              f"(61 {data[:2].hex(' ').upper()} … → {reply[:4].hex(' ').upper()}"
                              f"{' …' if len(reply) > 4 else ''}); is it still in SPI mode?")
        return reply[1:]

    def read_register(self, addr: int) -> int:
        """A 16-bit register: `61 addr 00`, then `61 00 00` whose reply holds the value."""
        self.transfer(bytes([addr, 0x00]))
        r = self.transfer(b"\x00\x00")
        return r[0] << 8 | r[1]

    def write_register(self, addr: int, value: int, *, both_bytes: bool = True):
        """Write the low byte at `addr` and (if `both_bytes`) the high byte at `addr + 1`."""
        self.transfer(bytes([adis.WRITE_BIT | addr, value & 0xFF]))
        if both_bytes:
            self.transfer(bytes([adis.WRITE_BIT | (addr + 1), value >> 8 & 0xFF]))

    # -- start-up
    def _start(self):
        v = self._exchange(b"\x5a\x01", 3, "read version")
        if v[0] != ISS_MODULE_ID:
            raise BridgeError(f"the device on {self.port} is not a USB-ISS: it answered 5A 01 with module id "
                              f"0x{v[0]:02X} (a USB-ISS says 0x07); check --port and --bridge")
        self.version = {"module_id": v[0], "firmware": v[1], "mode": v[2]}
        self._set_spi(ISS_DIVISOR_1MHZ)
        pid = self.read_register(adis.PRODUCT_ID)
        if pid not in adis.PRODUCT_IDS:
            hint = (" (nothing drives MISO: check power, CS and the MISO wire)" if pid in (0x0000, 0xFFFF)
                    else "; check the wiring and that the IMU is an ADIS16405")
            raise BridgeError(f"PRODUCT_ID on the {self.name} bridge at {self.port} reads 0x{pid:04X}, not an ADIS16405 "
                              f"(expected 0x4015 or 0x4105){hint}")
        self.product_id = pid
        if self.rate is not None:
            self.smpl_prd = adis.smpl_prd_for_rate(self.rate)
            # SMPL_PRD's high byte is not used; one byte write
            self.write_register(adis.SMPL_PRD, self.smpl_prd, both_bytes=False)
            if self.smpl_prd >= adis.LOW_POWER_SMPL_PRD:
                self._set_spi(ISS_DIVISOR_300KHZ)  # low-power mode: SCLK <= 300 kHz
            self._interval = 1.0 / adis.sample_rate(self.smpl_prd)
        sens = self.read_register(adis.SENS_AVG)
        if self._set_range is not None or self.taps_log2 is not None:
            rng = self._set_range or self._range_of(sens)
            taps = self.taps_log2 if self.taps_log2 is not None else sens & 0x7
            sens = adis.sens_avg_value(rng, taps)
            self.write_register(adis.SENS_AVG, sens)
        self.sens_avg = sens
        self.gyro_range = self._range_of(sens)

    def _range_of(self, sens: int) -> int:
        try:
            return adis.gyro_range(sens)
        except ValueError as e:
            raise BridgeError(f"{e}; on {self.port}: pass --gyro-range to set it") from None

    # -- polling
    def _pace(self):
        if self.rate is None:
            return
        now = time.monotonic()
        if self._next_poll is None or now - self._next_poll > self._interval:
            self._next_poll = now  # late by more than a period: restart the schedule, no catch-up burst
        else:
            time.sleep(max(0.0, self._next_poll - now))
        self._next_poll += self._interval

    def read(self, max_samples=None):
        self._pace()
        r = self.transfer(bytes([adis.BURST_CMD, 0x00]) + bytes(adis.BURST_BYTES))
        t = self._now()
        words = adis.words_from_bytes(r[2:])
        diag = self.read_register(adis.DIAG_STAT) if (words & adis.EA_BIT).any() else 0
        return self._count(Batch(np.array([t]), np.array([self.stats.samples], dtype=np.int64), words,
                                 np.array([diag], dtype=np.int64)))

    def discard_pending(self):
        pass  # polled: nothing queues up


def make_bridge(name: str, port: str, **kw) -> Bridge:
    """The bridge called `name` ('usb-iss', 'stream' or 'ascii') on `port` (not yet open).
    `rate` and `taps_log2` apply to usb-iss only."""
    if name not in BRIDGES:
        raise InputError(f"unknown bridge {name!r}; choose one of {', '.join(BRIDGES)}")
    if name == "usb-iss":
        return UsbIssBridge(port, **kw)
    kw.pop("rate", None)
    kw.pop("taps_log2", None)
    return (StreamBridge if name == "stream" else AsciiBridge)(port, **kw)
