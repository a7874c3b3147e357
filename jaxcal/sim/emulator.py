"""An ADIS16405 emulator on a pseudo-terminal, for tests and demos.

The emulator owns the master side of a pty (`os.openpty`); a client opens `emulator.path`
like any serial port, through pyserial. It plays one of the three bridges of
`jaxcal.device.bridges`:

- `usb-iss`: a Devantech USB-ISS with an ADIS16405 on its SPI bus. It answers `5A 01`
  (version), `5A 02 <mode> <divisor>` (ACK, or a NACK on request), and `61 …` SPI transfers,
  which go to a register-level model of the IMU (`jaxcal.sim.spi.SpiDevice`): reads answer one 16-bit frame late (also
  across chip-select cycles), writes set one byte, `3E 00` as the first frame of a
  transfer starts a burst of 12 words, DIAG_STAT clears on read, and every burst delivers
  the next sample of the session (as if the IMU sampled faster than it is polled).
- `stream`: a microcontroller sending jaxcal stream frames (see `jaxcal.device.stream`), paced
  at `rate` samples/s or as fast as the reader takes them (`rate=None`; the pty's flow
  control then blocks the sender, so nothing is lost).
- `ascii`: the same as lines of 12 integers.

What it sends comes from the simulator (`jaxcal.sim.session.make_session`, also importable
from here): the attitudes of a calibration
protocol, held still for `hold` samples each and joined by smooth rotations of `move`
samples, turned into raw accelerometer and magnetometer readings through the inverse SEM
with per-sample noise (`jaxcal.sim.simulator.simulate`), gyro rates from the motion plus bias
and noise, then quantised to the LSB and clipped to each register's range
(`adis16405.encode_burst`).

Faults (`Fault(kind, at, arg)`, `at` = sample index; for usb-iss the index of the burst
command, counting every `61 3E 00 …` received, answered well or not):

| kind | bridges | effect |
|---|---|---|
| `garbage` | all | `arg` random bytes (default 17) before the frame; ascii: a junk line; usb-iss: before the burst reply, in the same write (the first bytes read are shifted; the reply behind them is whole) |
| `drop` | all | `arg` bytes (default 5) of the frame are lost; ascii: the line's end, so it merges with the next line (both logged as not intact); usb-iss: the reply's last bytes (a truncated reply) |
| `crc` | stream | one burst byte flipped after the CRC was computed |
| `skip` | all | `arg` frames (default 1) never sent (the counter still advances); usb-iss: `arg` burst commands get no reply |
| `ea` | stream, usb-iss | EA set on every word, DIAG_STAT = `arg` (default 0x0001, supply low) |
| `stray` | usb-iss | `arg` random bytes (default 1) after the burst reply (the reply itself is intact) |
| `stale` | usb-iss | a stale `FF 00 00` (a late register-read reply) before the burst reply (whole behind it) |
| `fail` | usb-iss | the documented failure reply `00 …` (as long as a good one) instead of the burst |
| `regfail` | usb-iss | the next `arg` (default 1) register transfers after the burst (e.g. its DIAG_STAT read) get `00 …`; the IMU never sees them |
| `late` | usb-iss | the burst reply is held back and sent just ahead of the reply to the next command (a reply that comes after the reader gave up waiting for it) |
| `flip` | usb-iss | one bit of the burst reply flipped on the wire: `arg` = 0xWB flips bit B (0..F) of burst word W (0..B); default 0x6D, the sign bit of ZACCL (−1 g reads +26.3 g, +1 g reads −26.3 g) |
| `disconnect` | all | the port closes (after the reader has drained what was sent) |
| `silence` | all | nothing more is sent or answered; the port stays open |

Every frame written is logged in `emulator.sent` (a `SentFrame` each), so a test can
compare a recording with what was sent; `emulator.commands` logs what a usb-iss client sent.

From the command line (prints the pty path as its first line on stdout, then on stderr the
session's length; serves until the session ends — `--at-end close`, the default, closes the
port then — or, with `--at-end silence` or `--loop`, until Ctrl-C):

    python -m jaxcal.sim.emulator --bridge stream --rate 819.2 --protocol paper-acc
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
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
from ..device.bridges import BRIDGES, pack_frame
from .session import Session, make_session  # noqa: F401  (part of this module's interface)
from .spi import SpiDevice  # noqa: F401

_JUNK = np.frombuffer(bytes(b for b in range(33, 127) if b not in b",-0123456789"), dtype=np.uint8)
FAULTS = ("garbage", "drop", "crc", "skip", "ea", "stray", "stale", "fail", "regfail", "late", "flip", "disconnect",
          "silence")
_FAULT_BRIDGES = {"garbage": BRIDGES, "drop": BRIDGES, "crc": ("stream",), "skip": BRIDGES,
                  "ea": ("stream", "usb-iss"), "stray": ("usb-iss",), "stale": ("usb-iss",), "fail": ("usb-iss",),
                  "regfail": ("usb-iss",), "late": ("usb-iss",), "flip": ("usb-iss",),
                  "disconnect": BRIDGES, "silence": BRIDGES}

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
            if f.kind == "flip" and f.arg is not None and not 0 <= int(f.arg) < adis.BURST_WORDS * 16:
                raise ValueError(f"flip@{f.at}={f.arg}: give 0xWB, bit B (0..F) of burst word W (0..B)")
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
        self._iss_held = b""  # a late reply, sent ahead of the next one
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
                    self._write_all(self._iss_held + reply)  # a held (late) reply first: the adapter answers in order
                    self._iss_held = b""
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
        pre, post, kind, intact = b"", b"", None, True
        skip_f = next((f for f in faults if f.kind == "skip"), None)
        if skip_f is not None:
            self._iss_skip = 1 if skip_f.arg is None else int(skip_f.arg)
        reg_f = next((f for f in faults if f.kind == "regfail"), None)
        if reg_f is not None:
            self._reg_fail = 1 if reg_f.arg is None else int(reg_f.arg)
        # garbage, stale and stray bytes around a reply leave the reply itself whole (intact);
        # drop, fail, flip, late and skip wreck or withhold it
        for f in faults:
            if f.kind == "garbage":
                pre += self.rng.integers(0, 256, 17 if f.arg is None else int(f.arg), dtype=np.uint8).tobytes()
                kind = "garbage"
            elif f.kind == "stale":
                pre, kind = pre + b"\xff\x00\x00", "stale"
            elif f.kind == "stray":
                post += self.rng.integers(0, 256, 1 if f.arg is None else int(f.arg), dtype=np.uint8).tobytes()
                kind = "stray"
            elif f.kind == "drop":
                reply, kind, intact = reply[:-(5 if f.arg is None else int(f.arg))], "drop", False
            elif f.kind == "fail":
                reply, kind, intact = b"\x00" + bytes(len(data)), "fail", False
            elif f.kind == "flip":
                word, bit = divmod(0x6D if f.arg is None else int(f.arg), 16)
                b = bytearray(reply)
                b[3 + 2 * word + (bit < 8)] ^= 1 << bit % 8  # after FF and two don't-care bytes, big-endian
                reply, kind, intact = bytes(b), "flip", False
        if self._iss_skip:
            self._iss_skip -= 1
            pre, reply, post, kind, intact = b"", b"", b"", "skip", False
        elif any(f.kind == "late" for f in faults):
            self._iss_held, kind, intact = pre + reply + post, "late", False
            pre, reply, post = b"", b"", b""
        self.sent.append(SentFrame(k % n, k, 0, int(self.device.regs[adis.DIAG_STAT]), burst.copy(),
                                   intact, kind))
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
    p.add_argument("--at-end", choices=("silence", "close"), default="close",
                   help="when the session ends: close the port (default; a recorder then reports that the device "
                        "went away), or fall silent and keep it open until Ctrl-C")
    args = p.parse_args(argv)
    session = make_session(protocol=args.protocol, preset=args.preset, hold=args.hold, move=args.move,
                           seed=args.seed, start_position=args.start_position)
    emu = Emulator(args.bridge, session, rate=args.rate or None, faults=args.fault, product_id=args.product_id,
                   loop=args.loop, at_end=args.at_end, seed=args.seed)
    print(emu.path, flush=True)
    from ..core import model

    paced = args.rate and args.bridge != "usb-iss"  # usb-iss: as fast as the recorder polls
    length = f"{len(session)} samples" + (f" = {len(session) / args.rate:.1f} s at {args.rate:.1f}/s" if paced else "")
    print(f"ADIS16405 emulator ({args.bridge}, {length}, at end: {'loop' if args.loop else args.at_end}; truth: "
          + "; ".join(f"{s} {model.to_dict(p)}" for s, p in session.truth.items()) + ")",
          file=sys.stderr, flush=True)
    emu.start()
    try:
        while not emu.wait(0.2):
            # A session that ended in silence keeps the port open (and quiet) until Ctrl-C,
            # as --at-end silence says; only an error ends the process early.
            if not emu._thread.is_alive() and emu.error is not None:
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
