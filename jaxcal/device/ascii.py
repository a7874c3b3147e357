"""ASCII lines: one sample per line, 12 decimal integers in burst order (raw LSB, no
flags), as many microcontroller bridges print them. The grammar (bytes):

    line      = blank* value (separator value){11} blank* [CR] LF
    value     = ["-"] digit{1,6}             digit = "0".."9" (ASCII only)
    separator = blank* "," blank*  |  blank+  blank = space or tab

- **Codes** (`codes='signed'`, the default): SUPPLY 0..16383, AUX_ADC 0..4095, the
  two's-complement words sign-extended: gyro/acc/mag −8192..8191, TEMP −2048..2047.
  With `codes='unsigned'` (firmware that prints the raw field, 16383 = −1) every word is
  0..16383 (TEMP, AUX_ADC 0..4095). A value outside the range of its word is a bad line:
  9000 on a gyro word is never read as −7384.
- **Line ends**: LF or CR LF. A bare CR is not a line end (a line holding one is bad).
- **Blank lines** (nothing but blanks and a CR) are skipped and not counted.
- Anything else is a **bad line**, counted in `bad_lines` and skipped: a wrong number of
  values, an empty field (`1,,2`), a trailing separator, `+5`, `0x10`, `1.5`, `20_68`
  (Python's `int()` would take it; this grammar does not), non-ASCII digits. A run of
  more than 4096 bytes without LF (binary noise, the wrong `--bridge`) is one bad line,
  however long it is and however it arrives: it is skipped up to and with its LF.

ASCII carries no ND/EA flags and no DIAG_STAT: those are recorded as 0. `t` is host time
since the port was opened; `seq` counts the lines accepted, from 0.
"""

from __future__ import annotations

import re
import time

import numpy as np

from . import adis16405 as adis
from ..errors import InputError
from .port import Batch, Bridge

ASCII_CODES = ("signed", "unsigned")
_BLANK = rb"[ \t]"
_VALUE = rb"-?[0-9]{1,6}"
_SEP = rb"(?:" + _BLANK + rb"*," + _BLANK + rb"*|" + _BLANK + rb"+)"
_LINE = re.compile(_BLANK + rb"*" + _VALUE + rb"(?:" + _SEP + _VALUE + rb"){11}" + _BLANK + rb"*\r?")
_NUMBER = re.compile(_VALUE)
_MAX_LINE = 4096


def parse_ascii_line(line: bytes, codes: str = "signed") -> np.ndarray | None:
    """One line (without its LF) → (12,) uint16 words (flags clear), or None if it is not
    a line of the grammar above with every value within its word's range."""
    if _LINE.fullmatch(line) is None:
        return None
    try:
        return adis.words_from_codes([int(f) for f in _NUMBER.findall(line)], codes)
    except ValueError:
        return None


def is_blank(line: bytes) -> bool:
    return not line.strip(b" \t\r")


class AsciiBridge(Bridge):
    """Lines of 12 integers (see the module docstring). `t` is host time since the port was
    opened; `seq` counts the lines accepted."""

    name = "ascii"

    def __init__(self, port, *, codes: str = "signed", **kw):
        super().__init__(port, **kw)
        if codes not in ASCII_CODES:
            raise InputError(f"--ascii-codes must be signed or unsigned, got {codes!r}")
        self.codes = codes
        self._buf = bytearray()
        self._overlong = False  # inside a run of more than _MAX_LINE bytes without LF: skip to its end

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
                if self._overlong:  # the end of an overlong run, already counted
                    self._overlong = False
                    continue
                if is_blank(line):
                    continue
                w = parse_ascii_line(line, self.codes)
                if w is None:
                    self.stats.bad_lines += 1
                else:
                    words.append(w)
            if words:
                break
            self._buf += self._read_bytes(deadline, "valid line")
            if len(self._buf) > _MAX_LINE and b"\n" not in self._buf:
                # no end of line in sight (binary noise, wrong --bridge): one bad line however
                # long the run, skipped up to its LF
                if not self._overlong:
                    self.stats.bad_lines += 1
                    self._overlong = True
                self._buf.clear()
        n = len(words)
        seq = self.stats.samples + np.arange(n)
        return self._count(Batch(np.full(n, self._now()), seq, np.array(words, dtype=np.uint16),
                                 np.zeros(n, dtype=np.int64)))

    def discard_pending(self):
        super().discard_pending()
        self._buf.clear()
        self._overlong = False
