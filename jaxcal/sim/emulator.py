"""An ADIS16405 emulator on a pseudo-terminal, for tests and demos.

The emulator owns the master side of a pty (`os.openpty`); a client opens `emulator.path`
like any serial port, through pyserial. It plays one of the three bridges of
`jaxcal.device.bridges`:

- `usb-iss`: a Devantech USB-ISS with an ADIS16405 on its SPI bus. It answers `5A 01`
  (version), `5A 02 <mode> <divisor>` (ACK, or a NACK on request), and `61 …` SPI transfers,
  which go to a register-level model of the IMU: reads answer one 16-bit frame late (also
  across chip-select cycles), writes set one byte, `3E 00` as the first frame of a
  transfer starts a burst of 12 words, DIAG_STAT clears on read, and every burst delivers
  the next sample of the session (as if the IMU sampled faster than it is polled).
- `stream`: a microcontroller sending jaxcal stream frames (see `jaxcal.device.bridges`), paced
  at `rate` samples/s or as fast as the reader takes them (`rate=None`; the pty's flow
  control then blocks the sender, so nothing is lost).
- `ascii`: the same as lines of 12 integers.

What it sends comes from the simulator (`make_session`): the attitudes of a calibration
protocol, held still for `hold` samples each and joined by smooth rotations of `move`
samples, turned into raw accelerometer and magnetometer readings through the inverse SEM
with per-sample noise (`jaxcal.sim.simulator.simulate`), gyro rates from the motion plus bias
and noise, then quantised to the LSB and clipped to each register's range
(`adis16405.encode_burst`).

Faults (`Fault(kind, at, arg)`, `at` = sample index; for usb-iss the index of the burst
command, counting every `61 3E 00 …` received, answered well or not):

| kind | bridges | effect |
|---|---|---|
| `garbage` | all | `arg` random bytes (default 17) before the frame; ascii: a junk line; usb-iss: before the burst reply, in the same write (the reply is read shifted) |
| `drop` | all | `arg` bytes (default 5) of the frame are lost; ascii: the line's end, so it merges with the next line (both logged as not intact); usb-iss: the reply's last bytes (a truncated reply) |
| `crc` | stream | one burst byte flipped after the CRC was computed |
| `skip` | all | `arg` frames (default 1) never sent (the counter still advances); usb-iss: `arg` burst commands get no reply |
| `ea` | stream, usb-iss | EA set on every word, DIAG_STAT = `arg` (default 0x0001, supply low) |
| `stray` | usb-iss | `arg` random bytes (default 1) after the burst reply (the reply itself is intact) |
| `stale` | usb-iss | a stale `FF 00 00` (a late register-read reply) before the burst reply |
| `fail` | usb-iss | the documented failure reply `00 …` (as long as a good one) instead of the burst |
| `regfail` | usb-iss | the next `arg` (default 1) register transfers after the burst (e.g. its DIAG_STAT read) get `00 …`; the IMU never sees them |
| `disconnect` | all | the port closes (after the reader has drained what was sent) |
| `silence` | all | nothing more is sent or answered; the port stays open |

Every frame written is logged in `emulator.sent` (a `SentFrame` each), so a test can
compare a recording with what was sent; `emulator.commands` logs what a usb-iss client sent.

From the command line (prints the pty path, serves until the session ends or Ctrl-C):

    python -m jaxcal.sim.emulator --bridge stream --rate 819.2 --protocol paper-acc
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import math
import os
import select
import struct
import sys
import termios
import threading
import time
import tty

import numpy as np

from ..device import adis16405 as adis
from ..core import model
from ..device.bridges import BRIDGES, pack_frame

_JUNK = np.frombuffer(bytes(b for b in range(33, 127) if b not in b",-0123456789"), dtype=np.uint8)
FAULTS = ("garbage", "drop", "crc", "skip", "ea", "stray", "stale", "fail", "regfail", "disconnect", "silence")
_FAULT_BRIDGES = {"garbage": BRIDGES, "drop": BRIDGES, "crc": ("stream",), "skip": BRIDGES,
                  "ea": ("stream", "usb-iss"), "stray": ("usb-iss",), "stale": ("usb-iss",), "fail": ("usb-iss",),
                  "regfail": ("usb-iss",),
                  "disconnect": BRIDGES, "silence": BRIDGES}

# --- the session: what the IMU measures, sample by sample --------------------------------


@dataclasses.dataclass(frozen=True)
class Session:
    """Physical readings of one emulated session, (n,) or (n, 3): `gyro` °/s, `acc` mg,
    `mag` mG (raw, i.e. before the SEM correction), `supply_v`, `temp_c`, `aux_v`;
    `position` (n,) is the position index of each still sample, −1 while moving; `truth`
    holds each sensor's `model.Params`, `reference` the magnitudes (1000 mg, field in mG)."""

    gyro: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    supply_v: np.ndarray
    temp_c: np.ndarray
    aux_v: np.ndarray
    position: np.ndarray
    truth: dict
    reference: dict
    rate: float

    def __len__(self):
        return len(self.position)

    def words(self, gyro_range: int = 300) -> np.ndarray:
        """The device words (n, 12), ND set on every word, EA clear."""
        cache = self.__dict__.setdefault("_words", {})
        if gyro_range not in cache:
            cache[gyro_range] = adis.encode_burst(supply_v=self.supply_v, gyro=self.gyro, acc=self.acc, mag=self.mag,
                                                  temp_c=self.temp_c, aux_v=self.aux_v, gyro_range=gyro_range)
        return cache[gyro_range]


def _hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _exp_so3(phi):
    a = np.linalg.norm(phi)
    if a < 1e-12:
        return np.eye(3)
    K = _hat(phi / a)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _log_so3(R):
    """Rotation vector of R (robust near 0 and π)."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    a = math.acos(c)
    if a < 1e-9:
        return np.zeros(3)
    if math.pi - a < 1e-6:
        # near π the skew part vanishes: take the axis from the symmetric part (either sign is π)
        B = (R + np.eye(3)) / 2
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
        return a * axis / np.linalg.norm(axis)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return a * w / (2 * math.sin(a))


def make_session(*, protocol="paper-acc", preset: str = "adis16405-table1", hold: int = 250, move: int = 100,
                 seed: int = 0, start_position: int = 0, rate: float = adis.FULL_RATE_HZ,
                 gyro_bias_sd: float = 1.0, gyro_noise_sd: float = 0.9, noise_sd: dict | None = None,
                 supply_v: float = 5.0, temp_c: float = 25.0, aux_v: float = 0.0) -> Session:
    """A session fed by the simulator.

    **Arguments:**
    - `protocol`: 'paper-acc' (36 positions), 'paper-mag' (21), or a number N (random
      attitudes), as `jaxcal capture --protocol`.
    - `preset`: the simulator's unit ('adis16405-table1' or 'adis16405-random' drawn with `seed`).
    - `hold`, `move`: samples still at each position, samples of each rotation between them.
    - `start_position`: leave out the positions before it (a resumed session).
    - `rate`: samples/s (sets the timestamps and the gyro rates of the motion).
    - `noise_sd`: per-sample acc/mag noise sd (the simulator's data-sheet figures by default).
    """
    from ..device.recording import parse_protocol
    from .simulator import protocol_rotations, simulate

    sim_protocol, sensors, count = parse_protocol(protocol)
    if hold < 1 or move < 2:
        raise ValueError(f"hold must be >= 1 and move >= 2 samples, got {hold} and {move}")
    rng = np.random.default_rng(seed)
    # parse_protocol names the sensors whose coverage counts: ('mag',) for the 21-position set.
    C = protocol_rotations(sim_protocol, "mag" if sensors == ("mag",) else "acc",
                           None if sim_protocol == "paper" else count, rng)
    if not 0 <= start_position < len(C):
        raise ValueError(f"start_position must be in 0..{len(C) - 1}, got {start_position}")
    kw = dict(preset=preset, sensor="both", per_sample=True, noise_sd=noise_sd)
    still = simulate(rotations=C[start_position:], samples=hold, seed=seed, **kw)
    truth = still.truth
    # the rotations between positions: C(τ) = C_k · exp(s(τ) φ), s = (1 − cos πτ)/2
    tau = np.arange(1, move + 1) / (move + 1)
    s, ds = (1 - np.cos(np.pi * tau)) / 2, np.pi / 2 * np.sin(np.pi * tau) * rate / (move + 1)
    moves, rates = [], []
    for k in range(start_position, len(C) - 1):
        phi = _log_so3(C[k].T @ C[k + 1])
        moves += [C[k] @ _exp_so3(si * phi) for si in s]
        rates.append(np.degrees(phi)[None, :] * ds[:, None])  # body rate, °/s
    n_pos = len(C) - start_position
    pieces_acc, pieces_mag, pieces_gyro, position = [], [], [], []
    if moves:
        moving = simulate(rotations=np.array(moves), samples=1, seed=seed + 1, params=truth, **kw)
    bias = rng.normal(scale=gyro_bias_sd, size=3)
    for j in range(n_pos):
        sl = slice(j * hold, (j + 1) * hold)
        pieces_acc.append(still.acc[sl])
        pieces_mag.append(still.mag[sl])
        pieces_gyro.append(np.zeros((hold, 3)))
        position.append(np.full(hold, start_position + j))
        if j < n_pos - 1:
            ml = slice(j * move, (j + 1) * move)
            pieces_acc.append(moving.acc[ml])
            pieces_mag.append(moving.mag[ml])
            pieces_gyro.append(rates[j])
            position.append(np.full(move, -1))
    gyro = np.concatenate(pieces_gyro)
    n = len(gyro)
    gyro = gyro + bias + rng.normal(scale=gyro_noise_sd, size=(n, 3))
    return Session(
        gyro=gyro, acc=np.concatenate(pieces_acc), mag=np.concatenate(pieces_mag),
        supply_v=supply_v + rng.normal(scale=2e-3, size=n), temp_c=temp_c + rng.normal(scale=0.1, size=n),
        aux_v=np.full(n, aux_v), position=np.concatenate(position), truth=truth,
        reference=dict(still.reference), rate=rate,
    )


# --- the IMU on the SPI bus --------------------------------------------------------------


class SpiDevice:
    """Register-level ADIS16405 on SPI: 16-bit frames, reads answered one frame late."""

    def __init__(self, session: Session, *, product_id: int = 0x4015, gyro_range: int = 300):
        self.session = session
        self.regs = dict(adis.DEFAULTS)
        self.regs[adis.PRODUCT_ID] = product_id
        self.regs[adis.SENS_AVG] = adis.sens_avg_value(gyro_range, 2)
        self.regs[adis.DIAG_STAT] = 0
        self.index = -1  # current sample (none before the first burst)
        self.words = np.zeros(adis.BURST_WORDS, dtype=np.uint16)
        self._pending = 0

    def gyro_range(self) -> int:
        try:
            return adis.gyro_range(self.regs[adis.SENS_AVG])
        except ValueError:
            return 300

    def next_sample(self, index: int, diag: int = 0) -> np.ndarray:
        """Make sample `index` current (a new sample: ND on every word); `diag` flags are
        raised in DIAG_STAT. Returns the words as a burst delivers them."""
        self.index = index
        self.regs[adis.DIAG_STAT] |= diag
        w = self.session.words(self.gyro_range())[index % len(self.session)].copy()
        if self.regs[adis.DIAG_STAT]:
            w |= adis.EA_BIT
        self.words = w
        return w

    def _read(self, addr: int) -> int:
        addr &= 0x7E
        if addr in adis.BURST_ORDER:
            return int(self.words[adis.BURST_ORDER.index(addr)])
        value = self.regs.get(addr, 0)
        if addr == adis.DIAG_STAT:
            self.regs[adis.DIAG_STAT] = 0  # clears on read
        return value

    def _write(self, addr: int, byte: int):
        reg, high = addr & 0x7E, addr & 1
        old = self.regs.get(reg, 0)
        self.regs[reg] = (old & 0x00FF) | byte << 8 if high else (old & 0xFF00) | byte
        if reg == adis.GLOB_CMD and high and self.regs[reg] == adis.GLOB_CMDS["software_reset"]:
            pid = self.regs[adis.PRODUCT_ID]
            self.regs = dict(adis.DEFAULTS, **{adis.PRODUCT_ID: pid, adis.DIAG_STAT: 0})

    def transfer(self, mosi: bytes, burst_words=None) -> bytes:
        """One chip-select cycle. `burst_words` (12,) are clocked out if the cycle opens
        with `3E 00`."""
        out = bytearray()
        queue = []
        for f in range(len(mosi) // 2):
            hi, lo = mosi[2 * f], mosi[2 * f + 1]
            out += self._pending.to_bytes(2, "big")
            if queue:
                self._pending = queue.pop(0)
                continue
            if f == 0 and hi == adis.BURST_CMD and lo == 0 and burst_words is not None:
                queue = [int(w) for w in burst_words]
                self._pending = queue.pop(0)
            elif hi & adis.WRITE_BIT:
                self._write(hi & 0x7F, lo)
                self._pending = 0
            else:
                self._pending = self._read(hi)
        if len(mosi) % 2:  # a half frame: the device sees no complete word
            out.append(self._pending >> 8)
        return bytes(out)


# --- the emulator ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Fault:
    """A fault injected at sample (or burst) `at`; see the module docstring."""

    kind: str
    at: int
    arg: object = None

    @classmethod
    def parse(cls, text: str) -> "Fault":
        """'KIND@INDEX' or 'KIND@INDEX=ARG' (ARG an integer, 0x… allowed)."""
        try:
            kind, rest = text.split("@", 1)
            at, _, arg = rest.partition("=")
            return cls(kind, int(at), int(arg, 0) if arg else None)
        except ValueError:
            raise ValueError(f"a fault is KIND@INDEX[=ARG], e.g. crc@100 or ea@50=0x0001; got {text!r}") from None


@dataclasses.dataclass(frozen=True)
class SentFrame:
    """One sample as sent. `index` is the session sample, `seq` the running count (the
    stream's counter before wrapping), `words` (12,) what the reader should decode
    (for ascii: the flag-free words the line stands for), `intact` False when a fault
    wrecked or withheld it."""

    index: int
    seq: int
    t_us: int
    diag: int
    words: np.ndarray
    intact: bool = True
    fault: str | None = None


class Emulator:
    """An ADIS16405 behind a bridge, on a pty; see the module docstring.

    **Arguments:**
    - `bridge`: 'usb-iss', 'stream' or 'ascii'.
    - `session`: a `Session` (default `make_session()`).
    - `rate`: stream/ascii samples per second, None = as fast as the reader takes them.
    - `faults`: `Fault`s (or 'kind@at=arg' strings).
    - `product_id`, `gyro_range`: what the emulated IMU reports / is set to.
    - `nack`: usb-iss only: answer the set-SPI-mode command with `00 <nack>`.
    - `loop`: start the session again at its end; otherwise the emulator falls silent
      (`at_end='silence'`) or closes the port (`at_end='close'`).
    - `ascii_sep`, `ascii_unsigned`, `ascii_eol`: the ascii separator, whether signed words
      are written as unsigned 14/12-bit codes (16383 = −1), and the line end.
    """

    def __init__(self, bridge: str = "stream", session: Session | None = None, *, rate: float | None = None,
                 faults=(), product_id: int = 0x4015, gyro_range: int = 300, nack: int | None = None,
                 loop: bool = False, at_end: str = "silence", seed: int = 0, settle: float = 0.1,
                 ascii_sep: str = ",", ascii_unsigned: bool = False, ascii_eol: str = "\n", iss_firmware: int = 0x08):
        if bridge not in BRIDGES:
            raise ValueError(f"unknown bridge {bridge!r}; choose one of {', '.join(BRIDGES)}")
        if at_end not in ("silence", "close"):
            raise ValueError(f"at_end must be 'silence' or 'close', got {at_end!r}")
        self.bridge = bridge
        self.session = session if session is not None else make_session()
        self.rate = rate
        self.faults: dict[int, list[Fault]] = {}
        for f in faults:
            f = Fault.parse(f) if isinstance(f, str) else f
            if f.kind not in FAULTS:
                raise ValueError(f"unknown fault {f.kind!r}; choose one of {', '.join(FAULTS)}")
            if bridge not in _FAULT_BRIDGES[f.kind]:
                raise ValueError(f"fault {f.kind!r} does not apply to the {bridge} bridge")
            self.faults.setdefault(f.at, []).append(f)
        self.gyro_range = gyro_range
        self.nack = nack
        self.loop = loop
        self.at_end = at_end
        self.settle = settle
        self.ascii_sep = ascii_sep
        self.ascii_unsigned = ascii_unsigned
        self.ascii_eol = ascii_eol
        self.iss_firmware = iss_firmware
        self.device = SpiDevice(self.session, product_id=product_id, gyro_range=gyro_range)
        self.rng = np.random.default_rng(seed)
        self._merge_next = False
        self._iss_skip = 0
        self._reg_fail = 0
        self.sent: list[SentFrame] = []
        self.max_lag = 0.0  # paced stream/ascii: the most the sending fell behind schedule (s)
        self.commands: list[bytes] = []
        self.error: BaseException | None = None
        self.closed = threading.Event()
        self._stop = threading.Event()
        self._thread = None
        self.master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline, even before the client configures it
        self.path = os.ttyname(slave)
        os.close(slave)  # so that POLLHUP on the master tells whether a client has the port open
        os.set_blocking(self.master, False)

    # -- life cycle
    def start(self) -> "Emulator":
        self._thread = threading.Thread(target=self._main, name=f"adis16405-emulator-{self.bridge}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the port has been closed (a disconnect fault or at_end='close')."""
        return self.closed.wait(timeout)

    def intact(self) -> list[SentFrame]:
        return [f for f in self.sent if f.intact]

    def _close(self):
        if not self.closed.is_set():
            self.closed.set()
            try:
                os.close(self.master)
            except OSError:
                pass

    def _main(self):
        try:
            {"usb-iss": self._serve_iss, "stream": self._serve_stream, "ascii": self._serve_stream}[self.bridge]()
        except BaseException as e:  # kept for the test to see; the thread must not die silently
            self.error = e
        finally:
            if self.error is not None:
                self._close()

    # -- pty helpers
    def _client_connected(self) -> bool:
        events = select.poll()
        events.register(self.master, select.POLLIN | select.POLLOUT)
        ev = events.poll(0)
        return bool(ev) and not ev[0][1] & select.POLLHUP

    def _wait_client(self) -> bool:
        while not self._stop.is_set():
            if self._client_connected():
                # pyserial flushes its input right after opening: let it finish first
                self._stop.wait(self.settle)
                return True
            self._stop.wait(0.005)
        return False

    def _pending_input(self) -> int:
        """Bytes sent but not yet read by the client."""
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return 0
        try:
            return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
        finally:
            os.close(fd)

    def _disconnect(self):
        """Close the port once the client has read everything (a pty drops unread input)."""
        # FIONREAD sees only the line discipline's buffer, not the pty's flip buffer behind
        # it, which refills it a moment later: wait for it to stay empty for 50 ms
        deadline = time.monotonic() + 5.0
        empty_since = None
        while time.monotonic() < deadline and not self._stop.is_set():
            if self._pending_input():
                empty_since = None
            elif empty_since is None:
                empty_since = time.monotonic()
            elif time.monotonic() - empty_since >= 0.05:
                break
            time.sleep(0.002)
        self._close()

    def _write_all(self, data: bytes) -> bool:
        view = memoryview(data)
        poll = select.poll()
        poll.register(self.master, select.POLLOUT)
        while view:
            if self._stop.is_set():
                return False
            ev = poll.poll(50)
            if ev and ev[0][1] & select.POLLHUP:
                return False
            if not ev:
                continue
            try:
                view = view[os.write(self.master, view):]
            except BlockingIOError:
                continue
            except OSError:
                return False
        return True

    # -- stream and ascii
    def _t_us(self, k: int) -> int:
        return round(k * 1e6 / self.session.rate)

    def _encode(self, k: int, words: np.ndarray, diag: int) -> bytes:
        if self.bridge == "stream":
            return pack_frame(k, self._t_us(k), diag, words.astype(">u2").tobytes())
        codes = adis.burst_codes(words)
        if self.ascii_unsigned:
            codes = codes & adis.MASKS
        return (self.ascii_sep.join(str(int(c)) for c in codes) + self.ascii_eol).encode()

    def _frame(self, k: int, index: int, faults: list[Fault]):
        """Bytes for sample `k` (session index `index`) with its faults, and its log entry."""
        words = self.session.words(self.gyro_range)[index].copy()
        diag, pre, intact, kind = 0, b"", True, None
        for f in faults:
            if f.kind == "ea":
                diag = 0x0001 if f.arg is None else int(f.arg)
                words |= adis.EA_BIT
        if self.bridge == "ascii":
            words = words & adis.MASKS  # a line carries no flags
        data = self._encode(k, words, diag)
        for f in faults:
            if f.kind == "garbage":
                n = 17 if f.arg is None else int(f.arg)
                if self.bridge == "ascii":  # a line of junk that cannot pass for numbers
                    pre += bytes(self.rng.choice(_JUNK, n)) + b"\n"
                else:
                    pre += self.rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            elif f.kind == "drop":
                n = 5 if f.arg is None else int(f.arg)
                data = data[:-n] if self.bridge == "ascii" else data[:10] + data[10 + n:]
                intact, kind = False, "drop"
            elif f.kind == "crc":
                b = bytearray(data)
                b[12] ^= 0x01  # a burst byte, after the CRC was computed
                data, intact, kind = bytes(b), False, "crc"
        if self._merge_next and intact:
            intact, kind = False, "merged"  # the line before lost its end of line
        self._merge_next = self.bridge == "ascii" and kind == "drop"
        return pre + data, SentFrame(index, k, self._t_us(k), diag, words, intact, kind)

    def _serve_stream(self):
        if not self._wait_client():
            return
        n = len(self.session)
        k, t0, skip = 0, time.monotonic(), 0
        while not self._stop.is_set():
            if k >= n and not self.loop:
                if self.at_end == "close":
                    self._disconnect()
                return
            if self.rate is None:
                last = k + 32
            else:
                last = int((time.monotonic() - t0) * self.rate) + 1
                if last <= k:
                    self._stop.wait(min(0.002, (k + 1 - (time.monotonic() - t0) * self.rate) / self.rate))
                    continue
            chunk, log, stop = [], [], None
            while k < last and (self.loop or k < n) and stop is None:
                faults = self.faults.get(k, [])
                stop = next((f.kind for f in faults if f.kind in ("disconnect", "silence")), None)
                if stop:
                    break
                skip_f = next((f for f in faults if f.kind == "skip"), None)
                if skip_f is not None:
                    skip = 1 if skip_f.arg is None else int(skip_f.arg)
                if skip:
                    skip -= 1
                    w = self.session.words(self.gyro_range)[k % n]
                    log.append(SentFrame(k % n, k, self._t_us(k), 0, w, False, "skip"))
                    k += 1
                    continue
                data, entry = self._frame(k, k % n, faults)
                chunk.append(data)
                log.append(entry)
                k += 1
            if chunk:
                if not self._client_connected():
                    if not self._wait_client():
                        return
                if not self._write_all(b"".join(chunk)):
                    if self._stop.is_set():
                        return
                    continue  # the client left mid-write; what it had not read is gone
                if self.rate is not None:
                    # behind schedule means the pty was full: the reader did not keep up
                    self.max_lag = max(self.max_lag, time.monotonic() - t0 - k / self.rate)
            self.sent += log
            if stop == "disconnect":
                self._disconnect()
                return
            if stop == "silence":
                self._stop.wait()
                return

    # -- usb-iss
    def _serve_iss(self):
        poll = select.poll()
        poll.register(self.master, select.POLLIN)
        buf = bytearray()
        bursts, silent, mode = 0, False, 0x00
        while not self._stop.is_set():
            ev = poll.poll(20)
            if not ev:
                continue
            if ev[0][1] & select.POLLHUP and not ev[0][1] & select.POLLIN:
                time.sleep(0.005)  # no client: wait for one
                continue
            # a command is what arrives in one piece (one USB packet on the real adapter;
            # one write() of the client on a pty)
            while ev and ev[0][1] & select.POLLIN:
                try:
                    more = os.read(self.master, 4096)
                except OSError:  # BlockingIOError included; EIO once the client is gone
                    break
                if not more:
                    break
                buf += more
                ev = poll.poll(0)
            while buf and not silent:
                cmd, reply, burst_fault = self._iss_command(buf, mode, bursts)
                if cmd is None:
                    break  # incomplete
                del buf[:len(cmd)]
                self.commands.append(bytes(cmd))
                if burst_fault == "disconnect":
                    self._disconnect()
                    return
                if burst_fault == "silence":
                    silent = True
                    break
                if cmd[:2] == b"\x5a\x02" and reply == b"\xff\x00":
                    mode = cmd[2]
                if cmd[:1] == b"\x61" and cmd[1:3] == b"\x3e\x00":
                    bursts += 1
                if reply:
                    self._write_all(reply)
            if silent:
                buf.clear()

    def _iss_command(self, buf: bytearray, mode: int, bursts: int):
        """(command bytes, reply, fault kind) for the command at the start of `buf`, or
        (None, None, None) if it is not complete yet."""
        if buf[0] == 0x5A:
            if len(buf) < 2:
                return None, None, None
            if buf[1] == 0x01:
                return buf[:2], bytes([0x07, self.iss_firmware, mode]), None
            if buf[1] == 0x02:
                if len(buf) < 4:
                    return None, None, None
                if self.nack is not None:
                    return buf[:4], bytes([0x00, self.nack]), None
                if buf[2] not in (0x90, 0x91, 0x92, 0x93):
                    return buf[:4], b"\x00\x05", None
                return buf[:4], b"\xff\x00", None
            return buf[:2], b"\x00\x05", None
        if buf[0] == 0x61:
            data = bytes(buf[1:])
            if not 0 < len(data) <= 62 or mode not in (0x90, 0x91, 0x92, 0x93):
                return buf[:], b"\x00" + bytes(len(data)), None
            if data[:2] == b"\x3e\x00":
                return self._iss_burst(buf, data, bursts)
            if self._reg_fail:  # the adapter fails the transfer: the IMU is not clocked
                self._reg_fail -= 1
                return buf[:], b"\x00" + bytes(len(data)), None
            return buf[:], b"\xff" + self.device.transfer(data), None
        return buf[:1], b"\x00\x05", None

    def _iss_burst(self, buf: bytearray, data: bytes, k: int):
        """The reply to burst command `k` (0, 1, …), with its faults; logged in `sent`."""
        faults = self.faults.get(k, [])
        stop = next((f.kind for f in faults if f.kind in ("disconnect", "silence")), None)
        if stop:
            return buf[:], b"", stop
        n = len(self.session)
        if k >= n and not self.loop:
            return buf[:], b"", "silence" if self.at_end == "silence" else "disconnect"
        diag = 0
        for f in faults:
            if f.kind == "ea":
                diag = 0x0001 if f.arg is None else int(f.arg)
        burst = self.device.next_sample(k % n, diag)
        reply = b"\xff" + self.device.transfer(data, burst)
        pre, post, kind = b"", b"", None
        skip_f = next((f for f in faults if f.kind == "skip"), None)
        if skip_f is not None:
            self._iss_skip = 1 if skip_f.arg is None else int(skip_f.arg)
        reg_f = next((f for f in faults if f.kind == "regfail"), None)
        if reg_f is not None:
            self._reg_fail = 1 if reg_f.arg is None else int(reg_f.arg)
        for f in faults:
            if f.kind == "garbage":
                pre += self.rng.integers(0, 256, 17 if f.arg is None else int(f.arg), dtype=np.uint8).tobytes()
                kind = "garbage"
            elif f.kind == "stale":
                pre, kind = pre + b"\xff\x00\x00", "stale"
            elif f.kind == "stray":
                post += self.rng.integers(0, 256, 1 if f.arg is None else int(f.arg), dtype=np.uint8).tobytes()
            elif f.kind == "drop":
                reply, kind = reply[:-(5 if f.arg is None else int(f.arg))], "drop"
            elif f.kind == "fail":
                reply, kind = b"\x00" + bytes(len(data)), "fail"
        if self._iss_skip:
            self._iss_skip -= 1
            pre, reply, post, kind = b"", b"", b"", "skip"
        self.sent.append(SentFrame(k % n, k, 0, int(self.device.regs[adis.DIAG_STAT]), burst.copy(),
                                   kind is None, kind))
        return buf[:], pre + reply + post, None


# --- command line ------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxcal.sim.emulator",
                                description="Emulate an ADIS16405 behind a bridge on a pseudo-terminal; prints the port path.")
    p.add_argument("--bridge", choices=BRIDGES, default="stream")
    p.add_argument("--rate", type=float, default=adis.FULL_RATE_HZ,
                   help="stream/ascii samples/s (0 = as fast as the reader takes them); default 819.2")
    p.add_argument("--protocol", default="paper-acc", help="paper-acc, paper-mag or a number of random positions")
    p.add_argument("--preset", default="adis16405-table1", choices=("adis16405-table1", "adis16405-random"))
    p.add_argument("--hold", type=int, default=250, help="samples still at each position")
    p.add_argument("--move", type=int, default=100, help="samples of each rotation between positions")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start-position", type=int, default=0)
    p.add_argument("--product-id", type=lambda s: int(s, 0), default=0x4015)
    p.add_argument("--fault", action="append", default=[], metavar="KIND@INDEX[=ARG]",
                   help=f"inject a fault ({', '.join(FAULTS)}); repeatable")
    p.add_argument("--loop", action="store_true", help="repeat the session forever")
    p.add_argument("--at-end", choices=("silence", "close"), default="close")
    args = p.parse_args(argv)
    session = make_session(protocol=args.protocol, preset=args.preset, hold=args.hold, move=args.move,
                           seed=args.seed, start_position=args.start_position)
    emu = Emulator(args.bridge, session, rate=args.rate or None, faults=args.fault, product_id=args.product_id,
                   loop=args.loop, at_end=args.at_end, seed=args.seed)
    print(emu.path, flush=True)
    print(f"ADIS16405 emulator ({args.bridge}, {len(session)} samples, truth: "
          + "; ".join(f"{s} {model.to_dict(p)}" for s, p in session.truth.items()) + ")",
          file=sys.stderr, flush=True)
    emu.start()
    try:
        while not emu.wait(0.2):
            if not emu._thread.is_alive():
                break
    except KeyboardInterrupt:
        pass
    emu.stop()
    if emu.error is not None:
        raise emu.error
    print(f"sent {len(emu.sent)} samples; most behind schedule: {emu.max_lag * 1e3:.1f} ms", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
