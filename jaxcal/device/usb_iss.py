"""An ADIS16405 behind a Devantech USB-ISS USB-to-SPI adapter (`shared/reference/USB-ISS.md`).

**Start-up**: read the adapter version (`5A 01`, module id must be `07`), set SPI mode 3 at
1 MHz (`5A 02 93 05` → `FF 00`), read PRODUCT_ID (0x4015 or 0x4105, anything else stops
with the value named), optionally write SMPL_PRD, read SENS_AVG (the gyro range) and
optionally write it; then poll bursts (`61 3E 00` + 24 × `00`; reply `FF`, two don't-care
bytes, 12 words). When the burst has EA set, DIAG_STAT is read (it clears on read) and kept
with that sample. If SMPL_PRD selects the low-power mode (>= 0x0A, SCLK <= 300 kHz) the SPI
clock is lowered to 300 kHz (`5A 02 93 13`). Register reads take two transfers
(`61 addr 00`, then `61 00 00`), as SPI reads on the ADIS16405 answer one frame late.

**Exchanges that cannot shift.** A reply carries no framing of its own, so every command is
one exchange with these rules (issue 16):

1. Before the command, whatever is waiting in the input is read and discarded
   (`stray_bytes`): a late reply or a stray byte cannot become the start of the next reply.
2. The reply is the first n bytes that arrive after the command (n = its documented
   length: 3 for `5A 01`, 2 for `5A 02`, 1 + the bytes sent for `61 …`), waited for at
   most `wait` = min(1 s, timeout / 3) seconds.
3. The reply is checked: its length (a shorter one is *truncated*); its first byte (`FF`
   for `61` and `5A 02`; `00` is the documented failure reply, `07` for `5A 01`); for a
   burst, `adis16405.check_burst` (ND and EA the same on all 12 words, the 12-bit words'
   bits 13:12 clear (or TEMP's sign-extended), supply within 4.75..5.25 V ± 0.1 V and
   acceleration and field within 1.05 × ±18 g and ±2.5 gauss, temperature within
   −55..100 °C). With EA set, DIAG_STAT is read and the burst checked again with it: only
   a value that DIAG_STAT flags may leave its band (bit 0 supply low, bit 1 supply high,
   bit 4 overrange); otherwise the burst is rejected and sent again, as in rule 4.
4. When the first n bytes fail a check, or more bytes follow them at once, or the
   exchange before had no reply (its reply may come late, ahead of this one), the input
   is read until the port has been quiet for one read timeout, and two readings are
   checked: the first n bytes (stray bytes after the reply) and the last n (stray bytes
   ahead of it: a stale or late reply, garbage). The one that passes is the reply; the
   other bytes are `stray_bytes`. When both pass and differ, a burst that arrived behind
   a whole earlier reply (2n bytes or more) is the last reading — the adapter answers in
   order, so the earlier one is a late reply — and anything else is *rejected*, as when
   neither passes (`rejected_replies`; its first n bytes count as the reply, the rest as
   stray): a register reply has no check that tells it from other bytes. No reply within
   `wait` is *missing* (`missed_replies`); if it comes later, it is stray bytes. Then the
   same command is sent again (`retries`): at most `ISS_TRIES` = 3 tries per command. A
   burst sent again reads the IMU's current sample; the wrecked (or late) one is not
   recorded. A register read (`61 addr 00`, `61 00 00`) is retried as a pair: the second
   alone would answer for 0x00.
5. When the tries run out the recording stops: `Silence` if no reply came at all (in
   3 × `wait` <= `timeout` seconds), `BadReplies` naming each try's reason otherwise.
   A NACK of `5A 02` (`00 <reason>`) is an answer, not a fault: it stops at once.

A sample is returned only from a burst reply that passed every check (and, with EA, a
DIAG_STAT read whose two replies did). `t` is host time since the port was opened; `seq`
counts the bursts accepted, from 0. Samples the IMU makes between two polls are not seen (a
burst has no counter); a poll faster than the IMU's rate returns the same sample again with
ND clear (recorded, with `nd` = 0).
"""

from __future__ import annotations

import time

import numpy as np

from . import adis16405 as adis
from ..errors import InputError
from .port import BadReplies, Batch, Bridge, BridgeError, Silence

ISS_MODULE_ID = 0x07
ISS_SPI_MODE3 = 0x93
ISS_DIVISOR_1MHZ = 0x05  # SCK = 6 MHz / (divisor + 1)
ISS_DIVISOR_300KHZ = 0x13
ISS_NACK_REASONS = {0x05: "unknown command", 0x06: "internal error 1", 0x07: "internal error 2"}
ISS_MAX_TRANSFER = 62
#: Tries per command (the first and two more), and the longest wait for one reply (s).
ISS_TRIES = 3
ISS_MAX_WAIT = 1.0


class _Rejected(Exception):
    """A reply that failed a check; the message says which."""


class _Missing(Exception):
    """No reply within the wait."""


class _Refused(Exception):
    """A definite answer that says no (a NACK): not retried."""


def _hex(b: bytes, limit: int = 4) -> str:
    return b[:limit].hex(" ").upper() + (" …" if len(b) > limit else "")


class UsbIssBridge(Bridge):
    """An ADIS16405 behind a Devantech USB-ISS (see the module docstring).

    Extra arguments: `rate` (Hz: SMPL_PRD is set to the nearest rate and bursts are polled at
    it; None leaves SMPL_PRD alone and polls as fast as the adapter answers), `taps_log2`
    (SENS_AVG filter M), and `gyro_range` (written to SENS_AVG when given)."""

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
        self.wait = min(ISS_MAX_WAIT, self.timeout / ISS_TRIES)
        self._next_poll = None
        self._late_possible = False  # the last exchange had no reply: its reply may still come

    # -- bytes on the port
    def _port_call(self, fn, *a):
        import serial

        try:
            return fn(*a)
        except (serial.SerialException, OSError) as e:
            raise self._vanished(e) from None

    def _clear_input(self):
        """Read and count whatever is waiting (rule 1)."""
        while True:
            n = self._port_call(lambda: self.ser.in_waiting)
            if not n:
                return
            self.stats.stray_bytes += len(self._port_call(self.ser.read, n))

    def _drain(self) -> bytes:
        """Read bytes until one read timeout passes without any (rule 4)."""
        out = bytearray()
        while True:
            got = self._port_call(self.ser.read, max(1, self._port_call(lambda: self.ser.in_waiting)))
            if not got:
                return bytes(out)
            out += got

    def _collect(self, n: int) -> bytes:
        """The first `n` bytes after the command, or fewer when `wait` runs out; a reply
        that opens with `00` (failure or NACK, whose length is not sure) ends when the
        port falls quiet."""
        deadline = time.monotonic() + self.wait
        reply = bytearray()
        while len(reply) < n:
            chunk = self._port_call(self.ser.read, n - len(reply))
            reply += chunk
            if reply[:1] == b"\x00" and not chunk:
                break
            if not chunk and time.monotonic() >= deadline:
                break
        return bytes(reply)

    # -- one exchange, checked; and retries
    def _attempt(self, cmd: bytes, n_reply: int, check, *, self_checking: bool = False):
        """Send `cmd` once and return `check(reply)` (rules 1–4 of the module docstring);
        raises `_Missing` or `_Rejected` (counted, input drained), or `_Refused`.
        `self_checking`: the check tells a reply from other bytes (a burst), so that of two
        whole replies that both pass, the later one is this command's (rule 4)."""
        self._clear_input()
        self._port_call(self.ser.write, cmd)
        reply = self._collect(n_reply)
        if not reply:
            self.stats.missed_replies += 1
            self._late_possible = True
            raise _Missing(f"no reply within {self.wait:.3g} s")
        first, why = self._try_check(check, reply, n_reply)
        late_possible, self._late_possible = self._late_possible, False
        if why is None and not late_possible and not self._port_call(lambda: self.ser.in_waiting):
            return first  # the usual case: n bytes that pass, and nothing after them
        # More bytes than a reply, a reply that fails, or the first reply after a missing one
        # (it may be the late one, with this command's right behind it): read all there is,
        # then look at both readings, the first n bytes and the last n (bytes ahead of the reply).
        data = reply + self._drain()
        self.stats.stray_bytes += len(data) - min(len(data), n_reply)
        last, why_last = (first, why) if len(data) == len(reply) else self._try_check(check, data[-n_reply:], n_reply)
        if why is None and why_last is None:
            if data[:n_reply] == data[-n_reply:]:
                return first
            if self_checking and len(data) >= 2 * n_reply:
                return last  # two whole replies: the adapter answers in order, the earlier was late
            why = (f"two readings pass, {_hex(data[:n_reply])} and {_hex(data[-n_reply:])} "
                   f"({len(data)} bytes arrived for a {n_reply}-byte reply)")
        elif why is None or why_last is None:
            return first if why is None else last
        self.stats.rejected_replies += 1
        raise _Rejected(why)

    @staticmethod
    def _try_check(check, reply: bytes, n_reply: int):
        """(value, None) if `reply` passes, else (None, the reason)."""
        try:
            if len(reply) < n_reply and reply[:1] != b"\x00":
                raise _Rejected(f"truncated reply {_hex(reply)} ({len(reply)} of {n_reply} bytes)")
            return check(reply), None
        except _Rejected as e:
            return None, str(e)

    def _retry(self, label: str, fn):
        """`fn()` until it returns, at most `ISS_TRIES` times (rule 5); `label` names the
        command in the message when the tries run out."""
        reasons = []
        for attempt in range(ISS_TRIES):
            if attempt:
                self.stats.retries += 1
            try:
                return fn()
            except (_Missing, _Rejected) as e:
                reasons.append(str(e))
            except _Refused as e:
                raise BridgeError(str(e)) from None
        if all(r.startswith("no reply") for r in reasons):
            raise Silence(f"no reply from the USB-ISS on {self.port} to {label} within {self.timeout:g} s "
                          f"({ISS_TRIES} tries of {self.wait:.3g} s); check that --port is the USB-ISS "
                          f"(USB ID 04D8:FFEE) and that it is plugged in")
        tries = "; ".join(f"try {k + 1}: {r}" for k, r in enumerate(reasons))
        raise BadReplies(f"no valid reply from the USB-ISS on {self.port} to {label} in {ISS_TRIES} tries ({tries}); "
                         f"check the USB cable and the wiring and power of the IMU, then unplug and replug the adapter")

    def _exchange(self, cmd: bytes, n_reply: int, what: str, check, **kw):
        """One command, checked and retried: `check(reply)` of the first reply that passes."""
        return self._retry(f"{_hex(cmd)} ({what})", lambda: self._attempt(cmd, n_reply, check, **kw))

    def _check_transfer(self, n: int):
        def check(reply: bytes) -> bytes:
            if reply[0] == 0x00:
                raise _Rejected(f"failure reply {_hex(reply)} (the adapter could not do the transfer)")
            if reply[0] != 0xFF:
                raise _Rejected(f"reply {_hex(reply)} does not open with FF")
            return reply[1:]

        return check

    # -- adapter commands
    def _set_spi(self, divisor: int):
        cmd = bytes([0x5A, 0x02, ISS_SPI_MODE3, divisor])

        def check(reply):
            if reply[:1] == b"\x00" and len(reply) == 2:
                why = f"NACK 0x{reply[1]:02X}: {ISS_NACK_REASONS.get(reply[1], 'unknown reason')}"
                raise _Refused(f"the USB-ISS on {self.port} refused SPI mode 3 at {6000 / (divisor + 1):.0f} kHz "
                               f"({cmd.hex(' ').upper()} → {why}); unplug and replug the adapter, and check its firmware")
            if reply != b"\xff\x00":
                raise _Rejected(f"reply {_hex(reply)} is neither FF 00 (ACK) nor 00 <reason> (NACK)")

        self._exchange(cmd, 2, "set SPI mode 3", check)

    def _transfer_once(self, data: bytes) -> bytes:
        if not 0 < len(data) <= ISS_MAX_TRANSFER:
            raise ValueError(f"a USB-ISS transfer is 1..{ISS_MAX_TRANSFER} bytes, got {len(data)}")
        return self._attempt(b"\x61" + data, len(data) + 1, self._check_transfer(len(data)))

    def transfer(self, data: bytes, what: str = "SPI transfer") -> bytes:
        """One SPI transfer with CS held low (`61 d1 … dn`), checked and retried; returns
        the n bytes read."""
        return self._retry(f"{_hex(bytes([0x61]) + data)} ({what})", lambda: self._transfer_once(data))

    def read_register(self, addr: int) -> int:
        """A 16-bit register: `61 addr 00`, then `61 00 00` whose reply holds the value.
        The two are retried together: the second alone would answer for address 0x00.
        (DIAG_STAT clears on read: after a retry it may read 0 although EA was set.)"""
        def once():
            self._transfer_once(bytes([addr, 0x00]))
            r = self._transfer_once(b"\x00\x00")
            return r[0] << 8 | r[1]

        return self._retry(f"61 {addr:02X} 00, 61 00 00 (read register 0x{addr:02X})", once)

    def write_register(self, addr: int, value: int, *, both_bytes: bool = True):
        """Write the low byte at `addr` and (if `both_bytes`) the high byte at `addr + 1`."""
        self.transfer(bytes([adis.WRITE_BIT | addr, value & 0xFF]), f"write register 0x{addr:02X}")
        if both_bytes:
            self.transfer(bytes([adis.WRITE_BIT | (addr + 1), value >> 8 & 0xFF]), f"write register 0x{addr + 1:02X}")

    # -- start-up
    def _start(self):
        ids = []

        def check_version(v):
            if v[0] != ISS_MODULE_ID:
                ids.append(f"0x{v[0]:02X}")
                raise _Rejected(f"module id 0x{v[0]:02X}")
            return v

        try:
            v = self._exchange(b"\x5a\x01", 3, "read version", check_version)
        except BadReplies:
            if not ids:
                raise
            raise BridgeError(f"the device on {self.port} is not a USB-ISS: it answered 5A 01 with module id "
                              f"{', '.join(ids)} (a USB-ISS says 0x07); check --port and --bridge") from None
        self.version = {"module_id": v[0], "firmware": v[1], "mode": v[2]}
        self._set_spi(ISS_DIVISOR_1MHZ)
        pid = None
        for _ in range(ISS_TRIES):  # a wrong id may be a wrecked reply: ask again before refusing
            pid = self.read_register(adis.PRODUCT_ID)
            if pid in adis.PRODUCT_IDS:
                break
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

    def _check_words(self, words: np.ndarray, diag: int | None = None) -> np.ndarray:
        why = adis.check_burst(words[0], gyro_range=self.gyro_range, diag=diag)
        if why is not None:
            shown = " ".join(f"{int(w):04X}" for w in words[0, :4])
            raise _Rejected(f"burst words {shown} …: {why}")
        return words

    def _check_burst(self, reply: bytes) -> np.ndarray:
        return self._check_words(adis.words_from_bytes(self._check_transfer(adis.BURST_BYTES + 2)(reply)[2:]))

    def read(self, max_samples=None):
        self._pace()
        cmd = bytes([0x61, adis.BURST_CMD, 0x00]) + bytes(adis.BURST_BYTES)

        def once():
            """One burst and, with EA set, its DIAG_STAT, checked together: a value out of
            its band must be one that DIAG_STAT flags (rule 3)."""
            words = self._attempt(cmd, adis.BURST_BYTES + 3, self._check_burst, self_checking=True)
            t = self._now()
            if not (words & adis.EA_BIT).any():
                return words, t, 0
            diag = self.read_register(adis.DIAG_STAT)
            try:
                self._check_words(words, diag)
            except _Rejected:
                self.stats.rejected_replies += 1
                raise
            return words, t, diag

        words, t, diag = self._retry(f"{_hex(cmd)} (burst read)", once)
        return self._count(Batch(np.array([t]), np.array([self.stats.samples], dtype=np.int64), words,
                                 np.array([diag], dtype=np.int64)))

    def discard_pending(self):
        pass  # polled: nothing queues up
