"""Every rule `docs/stream-format.md` states about the reader, checked against the reader:
the garbage count (CRC-rejected frames included), the restart rule with the document's own
table of worked examples, where `seq` starts, and the bit order of the `nd`/`ea` masks."""

import pathlib
import re

import numpy as np
import pytest

from jaxcal.device import adis16405 as adis
from jaxcal.device.bridges import Batch, FrameParser, pack_frame
from jaxcal.device.recording import format_rows

DOC = (pathlib.Path(__file__).parent.parent / "docs" / "stream-format.md").read_text()
BODY = bytes(range(24))


def _table(after: str) -> list[list[str]]:
    """The rows of the first markdown table after the line starting with `after`."""
    lines = DOC[DOC.index(after):].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip("|").split("|")])
    return rows


def _flip(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[15] ^= 0x04  # a burst bit
    return bytes(b)


def test_the_documented_garbage_example():
    rng = np.random.default_rng(16)
    noise = lambda n: bytes(rng.choice(np.arange(256, dtype=np.uint8)[np.arange(256) != 0xAD], n))  # noqa: E731
    f = [pack_frame(k, 1221 * k, 0, rng.integers(0, 256, 24, dtype=np.uint8).tobytes()) for k in range(5)]
    data = noise(5) + f[0] + _flip(f[1]) + f[2] + _flip(f[3]) + noise(4) + f[4]
    p = FrameParser()
    out = p.feed(data)
    s = p.stats
    got = {"frames accepted": len(out), "CRC errors": s.crc_errors, "garbage bytes": s.garbage_bytes,
           "gaps": s.gaps, "frames missing": s.missing, "rejected by CRC": s.missing - s.dropped,
           "dropped": s.dropped}
    table = {row[0]: int(row[1]) for row in _table("Worked example (`tests/test_stream_format.py`")}
    assert table == got
    assert [o[0] for o in out] == [0, 2, 4]


def test_a_crc_error_is_not_garbage_and_a_wrecked_frame_before_noise_is():
    f = [pack_frame(k, k, 0, BODY) for k in range(3)]
    p = FrameParser()
    p.feed(f[0] + _flip(f[1]) + f[2])
    assert (p.stats.crc_errors, p.stats.garbage_bytes) == (1, 0)
    p = FrameParser()
    p.feed(f[0] + _flip(f[1]) + b"\x00" + f[2])
    assert (p.stats.crc_errors, p.stats.garbage_bytes) == (0, 37)


RESTART_ROWS = _table("| p | s | d |")


def test_the_restart_table_is_all_there():
    assert len(RESTART_ROWS) == 10


@pytest.mark.parametrize("row", RESTART_ROWS, ids=[f"{r[0]}->{r[1]}" for r in RESTART_ROWS])
def test_the_documented_restart_rule(row):
    p_seq, s_seq, d, verdict, recorded = int(row[0]), int(row[1]), int(row[2]), row[3], int(row[4])
    assert (s_seq - p_seq) % 65536 == d
    parser = FrameParser()
    out = parser.feed(pack_frame(p_seq, 1000, 0, BODY) + pack_frame(s_seq, 2000, 0, BODY))
    st = parser.stats
    assert out[0][0] == p_seq  # seq starts at the first frame's own counter
    assert out[1][0] == recorded
    if verdict.startswith("next frame"):
        assert (st.gaps, st.missing, st.restarts) == (0, 0, 0)
    elif verdict.startswith("gap"):
        missing = int(re.search(r"(\d+) missing", verdict).group(1))
        assert (st.gaps, st.missing, st.dropped, st.restarts) == (1, missing, missing, 0)
    else:
        assert verdict == "restart"
        assert (st.gaps, st.missing, st.restarts) == (0, 0, 1)


def test_restart_takes_the_new_clock_as_it_comes():
    parser = FrameParser()
    out = parser.feed(pack_frame(500, 9_000_000, 0, BODY) + pack_frame(0, 40, 0, BODY) + pack_frame(1, 1261, 0, BODY))
    assert [o[0] for o in out] == [500, 501, 502]
    assert [o[1] for o in out] == [9_000_000, 40, 1261]  # t may jump back at a restart; no 2**32 added


@pytest.mark.parametrize("first", [0, 1234, 65535])
def test_seq_starts_at_the_first_frames_own_counter(first):
    out = FrameParser().feed(b"".join(pack_frame(first + k, k, 0, BODY) for k in range(3)))
    assert [o[0] for o in out] == [first, first + 1, first + 2]


def test_nd_ea_mask_bit_order_is_the_burst_order():
    """bit k = word k: 0 SUPPLY, 1-3 X/Y/ZGYRO, 4-6 X/Y/ZACCL, 7-9 X/Y/ZMAGN, 10 TEMP, 11 AUX."""
    assert "bit 0 SUPPLY, bits 1–3 X/Y/ZGYRO" in DOC and "`ea` = 2 means EA on XGYRO only" in DOC
    w = np.zeros((3, 12), dtype=np.uint16)
    w[0, 1] |= adis.EA_BIT  # XGYRO
    w[1, 11] |= adis.ND_BIT  # AUX_ADC
    w[2] |= adis.ND_BIT | adis.EA_BIT
    b = adis.decode_burst(w)
    text = format_rows(Batch(np.zeros(3), np.arange(3), w, np.zeros(3, dtype=np.int64)), b)
    nd_ea = [tuple(int(v) for v in line.split(",")[14:16]) for line in text.splitlines()]
    assert nd_ea == [(0, 2), (2048, 0), (4095, 4095)]
