"""A register-level ADIS16405 on its SPI bus, for `jaxcal.sim.emulator`'s usb-iss bridge:
16-bit frames, reads answered one frame late (also across chip-select cycles), writes of
one byte, `3E 00` as the first frame of a transfer starting a burst of 12 words, DIAG_STAT
clearing on read, a software reset through GLOB_CMD."""

from __future__ import annotations

import numpy as np

from ..device import adis16405 as adis
from .session import Session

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
