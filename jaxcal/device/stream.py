"""The jaxcal stream format: binary frames from a microcontroller bridge
(`docs/stream-format.md` is the specification). 36 bytes, big-endian:

    offset  size  field
         0     2  sync, AD 16
         2     2  seq: frame counter, +1 per frame, wraps 65535 -> 0
         4     4  t_us: bridge time of the sample in microseconds, wraps at 2**32
         8     2  diag: DIAG_STAT as read by the bridge when a word has EA set, else 0
        10    24  the 12 burst words exactly as clocked out of the IMU
        34     2  CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
                  XOR) of bytes 2..33 (seq through the burst)

What the reader counts (`Stats`):

- `garbage_bytes`: every byte that is not part of an accepted frame or of a CRC error
  (noise, a reader that joined mid-frame, a frame with bytes missing, and the 36 bytes of
  a CRC-failed frame that is *not* followed at once by another sync);
- `crc_errors`: frames whose CRC fails and that are followed at once by `AD 16`: such a
  frame is skipped whole (36 bytes, not counted as garbage); otherwise the sync is taken
  for a false one, 1 byte is counted as garbage and the search resumes one byte later;
- with d = (seq − previous seq) mod 65536: d = 1 is the next frame; 2 <= d <= 32768 is a
  `gap` of d − 1 `missing` frames (those not accounted for by CRC errors since the
  previous good frame are `dropped`); d = 0 or d >= 32769 (the counter went back by
  0..32767, modulo 65536) is a bridge `restart`: no frame is counted missing, the
  recorded seq continues with +1 and the bridge clock is taken as it comes.

The recorded `seq` starts at the first accepted frame's own counter (0..65535) and is
unwrapped from there (+d per frame, +1 at a restart); `t` is `t_us` unwrapped at 2**32,
in seconds.
"""

from __future__ import annotations

import binascii
import struct
import time

import numpy as np

from . import adis16405 as adis
from .port import Batch, Bridge, Stats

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
