"""The three bridges: the stream frame parser, ascii lines, the USB-ISS command sequence,
and each bridge end to end over a real pseudo-terminal opened through pyserial, with
injected faults counted exactly and every error path with its own test."""

import socket
import threading
import time

import numpy as np
import pytest
from _emulator_helpers import assert_matches_sent, read_record, session

from jaxcal import errors as jaxcal_errors
from jaxcal.device import adis16405 as adis
from jaxcal.device.bridges import (SYNC, BridgeError, FrameParser, PortVanished, Stats, StreamBridge, crc16, open_port,
                            pack_frame, parse_ascii_line)
from jaxcal.sim.emulator import Emulator, SpiDevice


def frames(n, start=0, t_step=1221):
    rng = np.random.default_rng(start)
    words = rng.integers(0, 1 << 16, size=(n, 12)).astype(">u2")
    return [pack_frame(start + k, (start + k) * t_step, 0, words[k].tobytes()) for k in range(n)], words


# --- the stream format -------------------------------------------------------------------

def test_crc_is_ccitt_false():
    assert crc16(b"123456789") == 0x29B1


def test_frame_layout_matches_the_documented_example():
    w = np.array([0x8814, 0xBB4A, 0x8014, 0xBFEC, 0x8000, 0x8000, 0xBED4, 0x80C8, 0xBF38, 0x8384, 0x8000, 0x8000], dtype=">u2")
    doc = bytes.fromhex("AD 16 00 01 00 00 04 C5 00 00 88 14 BB 4A 80 14 BF EC 80 00 80 00 BE D4 80 C8 BF 38 "
                        "83 84 80 00 80 00 66 8A")
    assert pack_frame(1, 1221, 0, w.tobytes()) == doc
    assert doc[:2] == SYNC and len(doc) == 36
    # and the documented example is in docs/stream-format.md
    import pathlib
    text = (pathlib.Path(__file__).parent.parent / "docs" / "stream-format.md").read_text()
    assert "66 8A" in text and "88 14 BB 4A 80 14 BF EC" in text


def test_parser_reads_clean_frames_fed_byte_by_byte():
    data, words = frames(20)
    p = FrameParser()
    out = []
    for b in b"".join(data):
        out += p.feed(bytes([b]))
    assert [f[0] for f in out] == list(range(20))
    assert b"".join(f[3] for f in out) == words.tobytes()
    assert p.stats == Stats()


def test_parser_resynchronises_after_garbage_and_counts_it():
    data, _ = frames(10)
    rng = np.random.default_rng(5)
    junk = [rng.integers(0, 256, k, dtype=np.uint8).tobytes() for k in (13, 1, 50)]
    junk[2] = junk[2][:20] + SYNC + junk[2][22:]  # a false sync inside the garbage
    stream = junk[0] + b"".join(data[:4]) + junk[1] + b"".join(data[4:7]) + junk[2] + b"".join(data[7:])
    p = FrameParser()
    out = p.feed(stream)
    assert [f[0] for f in out] == list(range(10))
    assert p.stats.garbage_bytes == 64 and p.stats.crc_errors == 0 and p.stats.gaps == 0


def test_parser_counts_crc_errors_and_gaps():
    data, _ = frames(12)
    bad = bytearray(data[3])
    bad[20] ^= 0x40
    bad2 = bytearray(data[4])
    bad2[35] ^= 0x01  # the CRC itself
    stream = b"".join(data[:3]) + bad + bad2 + b"".join(data[5:8]) + b"".join(data[10:])
    p = FrameParser()
    out = p.feed(stream)
    assert [f[0] for f in out] == [0, 1, 2, 5, 6, 7, 10, 11]
    s = p.stats
    assert (s.crc_errors, s.gaps, s.missing, s.dropped, s.garbage_bytes) == (2, 2, 4, 2, 0)


def test_parser_truncated_frame_is_garbage_and_a_dropped_frame():
    data, _ = frames(6)
    cut = data[2][:10] + data[2][17:]  # 7 bytes lost on the wire
    p = FrameParser()
    out = p.feed(b"".join(data[:2]) + cut + b"".join(data[3:]))
    assert [f[0] for f in out] == [0, 1, 3, 4, 5]
    assert (p.stats.garbage_bytes, p.stats.crc_errors, p.stats.missing, p.stats.dropped) == (29, 0, 1, 1)


def test_parser_unwraps_sequence_and_time():
    body = bytes(24)
    seqs = [65533, 65534, 65535, 0, 1]
    ts = [2**32 - 3000, 2**32 - 1500, 10, 1510, 3010]
    p = FrameParser()
    out = p.feed(b"".join(pack_frame(s, t, 0, body) for s, t in zip(seqs, ts)))
    assert [f[0] for f in out] == [65533, 65534, 65535, 65536, 65537]
    assert [f[1] for f in out] == [2**32 - 3000, 2**32 - 1500, 2**32 + 10, 2**32 + 1510, 2**32 + 3010]
    assert p.stats.gaps == 0
    # a jump far backwards is a bridge restart, not 65000 lost frames
    out = p.feed(pack_frame(0, 50, 0, body))
    assert p.stats.restarts == 1 and p.stats.missing == 0 and out[0][0] == 65538


def test_parser_limits_frames_per_call():
    data, _ = frames(5)
    p = FrameParser()
    assert [f[0] for f in p.feed(b"".join(data), max_frames=2)] == [0, 1]
    assert [f[0] for f in p.feed(b"")] == [2, 3, 4]


# --- ascii lines -------------------------------------------------------------------------

@pytest.mark.parametrize("line, codes", [(b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,0", "signed"),
                                         (b"2068 -1206 20 -20 0 0 -300 200 -200 900 0 0\r", "signed"),
                                         (b"  2068, -1206,\t20, -20, 0, 0, -300, 200, -200, 900, 0, 0 ", "signed"),
                                         (b"2068,15178,20,16364,0,0,16084,200,16184,900,0,0", "unsigned")])
def test_ascii_lines(line, codes):
    w = parse_ascii_line(line, codes)
    assert adis.burst_codes(w).tolist() == [2068, -1206, 20, -20, 0, 0, -300, 200, -200, 900, 0, 0]
    assert not (w & (adis.ND_BIT | adis.EA_BIT)).any()


@pytest.mark.parametrize("line", [b"1,2,3", b"1,2,3,4,5,6,7,8,9,10,11,12,13", b"a,2,3,4,5,6,7,8,9,10,11,12",
                                  b"0,16384,0,0,0,0,0,0,0,0,0,0", b"0,-8193,0,0,0,0,0,0,0,0,0,0",
                                  b"-1,0,0,0,0,0,0,0,0,0,0,0", b"0,0,0,0,0,0,0,0,0,0,4096,0", b"0,0,0,0,0,0,0,0,0,0,0,-1",
                                  b"1.5,0,0,0,0,0,0,0,0,0,0,0"])
def test_ascii_bad_lines(line):
    assert parse_ascii_line(line) is None


SIGNED_LINE = [2068, -1206, 20, -20, 0, 0, -300, 200, -200, 900, 0, 0]


@pytest.mark.parametrize("line", [b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,0\r",  # CR LF: the CR stays
                                  b"2068\t-1206\t20\t-20\t0\t0\t-300\t200\t-200\t900\t0\t0",
                                  b"2068 , -1206 ,20, -20 0 0 -300 200,-200 900 0 0",  # comma or blanks, per gap
                                  b"02068,-1206,020,-20,-0,0,-300,200,-200,900,000000,0"])  # leading zeros, -0
def test_ascii_grammar_accepts(line):
    assert adis.burst_codes(parse_ascii_line(line)).tolist() == SIGNED_LINE


@pytest.mark.parametrize("line", [
    b"20_68,-1206,20,-20,0,0,-300,200,-200,900,0,0",  # int() takes underscores; the grammar does not
    b"2068,+1206,20,-20,0,0,-300,200,-200,900,0,0",  # no plus sign
    b"2068,,-1206,20,-20,0,0,-300,200,-200,900,0,0",  # an empty field
    b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,0,",  # a trailing separator
    b"0x814,-1206,20,-20,0,0,-300,200,-200,900,0,0",  # decimal only
    "2068,-1206,20,-20,0,0,-300,200,-200,900,0,\u0663".encode(),  # an Arabic-Indic digit (int() takes it)
    b"2068,-1206,20,-20,0,0\r-300,200,-200,900,0,0",  # a bare CR is no line end
    b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,0\r\r",
    b"2068;-1206;20;-20;0;0;-300;200;-200;900;0;0",  # only commas and blanks separate
    b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,0000000",  # at most 6 digits
    b"2068,9000,20,-20,0,0,-300,200,-200,900,0,0",  # 9000 on a signed word: not -369.2 deg/s
    b"2068,-1206,20,-20,0,0,-300,200,-200,900,2048,0",  # TEMP is 12-bit signed
    b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,4096",  # AUX_ADC is 12-bit unsigned
])
def test_ascii_grammar_refuses(line):
    assert parse_ascii_line(line) is None


def test_ascii_unsigned_codes_are_strict_too():
    assert parse_ascii_line(b"2068,16383,0,0,0,0,0,0,0,0,4095,0", "unsigned") is not None
    assert adis.burst_codes(parse_ascii_line(b"2068,16383,0,0,0,0,0,0,0,0,4095,0", "unsigned"))[[1, 10]].tolist() \
        == [-1, -1]
    assert parse_ascii_line(b"2068,-1,0,0,0,0,0,0,0,0,0,0", "unsigned") is None  # no negative raw code
    assert parse_ascii_line(b"2068,16384,0,0,0,0,0,0,0,0,0,0", "unsigned") is None


def test_ascii_bridge_blank_lines_crlf_and_bad_lines_counted():
    """Over loop://: blank lines (also CR-only) are skipped uncounted; CR LF is a line end;
    each refused line is one bad line."""
    from jaxcal.device.bridges import AsciiBridge

    good = b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,0"
    data = (b"\n \t\n\r\n" + good + b"\r\n" + b"20_68,1,2,3,4,5,6,7,8,9,10,11\n" + good + b"\n"
            + b"2068,9000,20,-20,0,0,-300,200,-200,900,0,0\r\n" + good + b"\n")
    with AsciiBridge("loop://", timeout=0.5) as br:
        br.ser.write(data)
        got = []
        while len(got) < 3:
            got += adis.burst_codes(br.read().words).tolist()
        assert got == [SIGNED_LINE] * 3 and br.stats.bad_lines == 2 and br.stats.samples == 3


def test_ascii_bridge_codes_must_be_known():
    from jaxcal.device.bridges import AsciiBridge

    with pytest.raises(jaxcal_errors.InputError, match="--ascii-codes must be signed or unsigned"):
        AsciiBridge("loop://", codes="hex")


def test_ascii_end_to_end_crlf(run_cli, tmp_path):
    with Emulator("ascii", session(), ascii_eol="\r\n", faults=["garbage@30=5"]) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "ascii", "--count", 100)
    assert code == 0, err
    assert_matches_sent(read_record(path), emu.intact()[:100])
    assert "100 samples, 1 bad lines" in out


def test_ascii_unsigned_codes_refused_by_default(run_cli, tmp_path):
    """A firmware that prints raw codes, recorded without --ascii-codes unsigned: every line
    holds a negative value written as 8192..16383 (z points down), so every line is refused
    and counted, none decoded to a wrong sign, and the recording stops on silence."""
    with Emulator("ascii", session(), ascii_unsigned=True) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "ascii", "--count", 20, "--timeout", 2)
    assert code == 2 and "no valid line from the ascii bridge" in err
    assert len(read_record(path)["t"]) == 0
    assert all((adis.burst_codes(f.words) < 0).any() for f in emu.sent)
    assert f"0 samples, {len(emu.sent)} bad lines" in out


# --- ports -------------------------------------------------------------------------------

def test_open_port_failures_say_what_to_try(tmp_path):
    with pytest.raises(BridgeError, match="cannot open --port .*nope.*list_ports"):
        open_port(str(tmp_path / "nope"))
    with pytest.raises(BridgeError, match="cannot open --port bogus://x"):
        open_port("bogus://x")


def test_stream_bridge_over_loop_url():
    data, words = frames(8)
    with StreamBridge("loop://", timeout=0.5) as br:
        br.ser.write(b"\x00\x01" + b"".join(data))  # loop:// hands back what is written
        got = []
        while len(got) < 8:
            b = br.read()
            got += list(b.seq)
            assert b.words.dtype == np.uint16
        assert got == list(range(8)) and br.stats.garbage_bytes == 2


def test_stream_bridge_over_socket_url_and_the_socket_closing():
    data, words = frames(30)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def serve():
        conn, _ = srv.accept()
        time.sleep(0.2)  # pyserial discards what is waiting when it opens a socket
        conn.sendall(b"".join(data))
        conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    got = []
    with StreamBridge(f"socket://127.0.0.1:{srv.getsockname()[1]}", timeout=2) as br:
        with pytest.raises(PortVanished, match="went away after 30 samples"):
            while True:
                b = br.read()
                got.append(b.words)
    srv.close()
    np.testing.assert_array_equal(np.concatenate(got), words.astype(np.uint16))


# --- end to end over a pseudo-terminal ---------------------------------------------------

def _record(run_cli, tmp_path, emu, bridge, *extra, name="rec.csv"):
    out = tmp_path / name
    code, stdout, stderr = run_cli("record", "--port", emu.path, "--bridge", bridge, "--out", out, *extra)
    return code, stdout, stderr, out


def test_stream_end_to_end_with_every_fault_counted(run_cli, tmp_path):
    faults = ["garbage@100=40", "crc@200", "drop@300=7", "skip@400=3", "ea@500=0x0011", "garbage@600=3",
              "crc@700", "crc@701"]
    with Emulator("stream", session(), faults=faults) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "stream", "--count", 1500)
    assert code == 0, err
    assert emu.error is None
    rec = read_record(path)
    sent = emu.intact()[:1500]
    assert_matches_sent(rec, sent, stream_time=True)
    assert [f.index for f in emu.sent if not f.intact] == [200, 300, 400, 401, 402, 700, 701]
    assert "1500 samples, 3 CRC errors, 4 gaps (7 frames missing: 3 rejected by CRC, 4 dropped), " \
           "72 garbage bytes, 1 EA events" in out
    row = np.flatnonzero(rec["seq"] == 500)[0]
    assert rec["ea"][row] == 4095 and rec["diag"][row] == 0x0011
    assert (rec["ea"][np.arange(len(rec["ea"])) != row] == 0).all() and (rec["nd"] == 4095).all()


def test_ascii_end_to_end(run_cli, tmp_path):
    faults = ["garbage@50=20", "drop@80=4", "skip@120=2", "garbage@200=1"]
    with Emulator("ascii", session(), faults=faults) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "ascii", "--count", 400)
    assert code == 0, err
    rec = read_record(path)
    sent = emu.intact()[:400]
    assert_matches_sent(rec, sent)
    assert [f.index for f in emu.sent if not f.intact] == [80, 81, 120, 121]
    assert "400 samples, 3 bad lines" in out
    assert (rec["nd"] == 0).all() and (rec["ea"] == 0).all() and (rec["diag"] == 0).all()
    np.testing.assert_array_equal(rec["seq"], np.arange(400))  # the lines accepted, from 0


def test_ascii_blank_separated_unsigned_codes(run_cli, tmp_path):
    with Emulator("ascii", session(), ascii_sep="  ", ascii_unsigned=True) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "ascii", "--count", 200, "--ascii-codes", "unsigned")
    assert code == 0, err
    rec = read_record(path)
    assert_matches_sent(rec, emu.intact()[:200])
    assert (rec["acc_z"][:150] < -900).all()  # z down at the first position: negative codes came back negative


def test_usb_iss_end_to_end_command_sequence_and_diag(run_cli, tmp_path):
    with Emulator("usb-iss", session(), faults=["ea@100=0x0001", "ea@250=0x8010"]) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 300)
    assert code == 0, err
    rec = read_record(path)
    assert_matches_sent(rec, emu.sent[:300])
    assert rec["diag"][100] == 0x0001 and rec["diag"][250] == 0x8010
    assert np.count_nonzero(rec["diag"]) == 2 and np.count_nonzero(rec["ea"]) == 2
    assert "300 samples, 2 EA events" in out
    burst = bytes([0x61, 0x3E, 0x00]) + bytes(24)
    cmds = emu.commands
    assert cmds[:6] == [b"\x5a\x01", b"\x5a\x02\x93\x05", b"\x61\x56\x00", b"\x61\x00\x00",
                        b"\x61\x38\x00", b"\x61\x00\x00"]
    polls = cmds[6:]
    # a burst per sample, and DIAG_STAT read (two transfers) after each burst with EA set
    diag_read = [b"\x61\x3c\x00", b"\x61\x00\x00"]
    assert polls[:100] == [burst] * 100
    assert polls[100] == burst and polls[101:103] == diag_read and polls[103] == burst
    assert sum(c == burst for c in polls) == 300 and len(polls) == 304
    assert emu.device.regs[adis.DIAG_STAT] == 0  # cleared by the reads


def test_usb_iss_sets_rate_and_gyro_range(run_cli, tmp_path):
    with Emulator("usb-iss", session()) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 40, "--rate", 200,
                                       "--gyro-range", 75, "--avg", 4)
    assert code == 0, err
    cmds = emu.commands
    assert cmds[4] == b"\x61\xb6\x07"  # SMPL_PRD = 0x07: 204.8 Hz, still normal mode (< 0x0A)
    assert cmds[5:9] == [b"\x61\x38\x00", b"\x61\x00\x00", b"\x61\xb8\x04", b"\x61\xb9\x01"]  # SENS_AVG ±75, 16 taps
    assert emu.device.regs[adis.SENS_AVG] == 0x0104 and emu.device.regs[adis.SMPL_PRD] == 0x07
    rec = read_record(path)
    assert_matches_sent(rec, emu.sent[:40], gyro_range=75)
    # Polled at the device rate, never faster (each row is a new sample). Only the lower bound
    # is a property of the recorder: a loaded machine may poll later, never earlier.
    assert rec["t"][-1] - rec["t"][0] >= 0.9 * 39 / 204.8


def test_usb_iss_low_power_rate_lowers_the_spi_clock(run_cli, tmp_path):
    with Emulator("usb-iss", session()) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 2, "--rate", 100)
    assert code == 0, err
    # SMPL_PRD = 0x0F (102.4 Hz) is >= 0x0A: low-power mode, SCLK <= 300 kHz
    assert emu.commands[4:6] == [b"\x61\xb6\x0f", b"\x5a\x02\x93\x13"]


def test_usb_iss_accepts_both_product_ids(run_cli, tmp_path):
    with Emulator("usb-iss", session(), product_id=0x4105) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 5)
    assert code == 0, err
    assert len(read_record(path)["t"]) == 5


@pytest.mark.parametrize("pid, hint", [(0x4016, "check the wiring"), (0x0000, "nothing drives MISO"),
                                       (0xFFFF, "nothing drives MISO")])
def test_usb_iss_wrong_product_id_stops_naming_it(run_cli, tmp_path, pid, hint):
    with Emulator("usb-iss", session(), product_id=pid) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 5)
    assert code == 2
    assert f"PRODUCT_ID on the usb-iss bridge at {emu.path} reads 0x{pid:04X}, not an ADIS16405" in err
    assert "0x4015 or 0x4105" in err and hint in err
    assert len(err.strip().splitlines()) == 1
    assert not any(c[:2] == b"\x61\x3e" for c in emu.commands)  # no burst was attempted


def test_usb_iss_nack_on_spi_mode(run_cli, tmp_path):
    with Emulator("usb-iss", session(), nack=0x05) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 5)
    assert code == 2
    assert f"the USB-ISS on {emu.path} refused SPI mode 3" in err and "NACK 0x05: unknown command" in err
    assert emu.commands == [b"\x5a\x01", b"\x5a\x02\x93\x05"]


def test_usb_iss_silence_names_bridge_and_port(run_cli, tmp_path):
    with Emulator("usb-iss", session(), faults=["silence@40"]) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 100, "--timeout", 3)
    assert code == 2
    assert f"no reply from the USB-ISS on {emu.path}" in err and "within 3 s" in err
    assert "holds the 40 samples received before that" in err
    rec = read_record(path)
    assert_matches_sent(rec, emu.sent[:40])


def test_usb_iss_on_something_that_is_not_a_usb_iss(run_cli, tmp_path):
    with Emulator("ascii", session()) as emu:  # a bridge that talks, but not USB-ISS
        code, out, err, path = _record(run_cli, tmp_path, emu, "usb-iss", "--count", 5)
    assert code == 2
    assert f"the device on {emu.path} is not a USB-ISS" in err


@pytest.mark.parametrize("bridge, counters", [("usb-iss", "0 retries"), ("ascii", "0 bad lines")])
def test_port_vanishes_mid_recording(run_cli, tmp_path, bridge, counters):
    with Emulator(bridge, session(), faults=["disconnect@60"]) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, bridge, "--count", 200)
    assert code == 2
    assert f"the {bridge} bridge on {emu.path} went away after 60 samples" in err
    assert_matches_sent(read_record(path), emu.sent[:60])
    assert len(emu.sent) == 60 and "recorded 60 samples" in out and counters in out, out


def test_stream_silence_names_bridge_and_port(run_cli, tmp_path):
    with Emulator("stream", session(), faults=["silence@300"]) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "stream", "--count", 1000, "--timeout", 2)
    assert code == 2
    assert f"no valid frame from the stream bridge on {emu.path} for 2 s" in err
    assert_matches_sent(read_record(path), emu.intact()[:300], stream_time=True)


def test_ascii_silence_names_bridge_and_port(run_cli, tmp_path):
    with Emulator("ascii", session(), faults=["silence@10"]) as emu:
        code, out, err, path = _record(run_cli, tmp_path, emu, "ascii", "--count", 50, "--timeout", 2)
    assert code == 2
    assert f"no valid line from the ascii bridge on {emu.path} for 2 s" in err
    assert_matches_sent(read_record(path), emu.intact()[:10])


def test_spi_device_answers_one_frame_late():
    dev = SpiDevice(session(), product_id=0x4015)
    assert dev.transfer(bytes([adis.PRODUCT_ID, 0])) == b"\x00\x00"
    assert dev.transfer(bytes([adis.SMPL_PRD, 0])) == b"\x40\x15"  # PRODUCT_ID, one frame late
    assert dev.transfer(b"\x00\x00") == b"\x00\x01"  # SMPL_PRD default
    dev.regs[adis.DIAG_STAT] = 0x0004
    dev.transfer(bytes([adis.DIAG_STAT, 0]))
    assert dev.transfer(b"\x00\x00") == b"\x00\x04" and dev.regs[adis.DIAG_STAT] == 0  # clears on read
    dev.transfer(bytes([adis.WRITE_BIT | adis.SENS_AVG, 0x04]))
    dev.transfer(bytes([adis.WRITE_BIT | adis.SENS_AVG + 1, 0x02]))
    assert dev.regs[adis.SENS_AVG] == 0x0204 and dev.gyro_range() == 150
    w = dev.next_sample(3)
    r = dev.transfer(bytes([adis.BURST_CMD, 0]) + bytes(24), burst_words=w)
    assert adis.words_from_bytes(r[2:])[0].tolist() == w.tolist()


def test_ascii_bridge_survives_binary_noise_without_line_ends():
    import os
    import tty

    from jaxcal.device.bridges import AsciiBridge

    master, slave = os.openpty()
    tty.setraw(slave)
    with AsciiBridge(os.ttyname(slave), timeout=0.5) as br:
        os.write(master, bytes(range(1, 10)) * 1000 + b"\n" + b"1,2,3,4,5,6,7,8,9,10,11,12\n")
        b = br.read()
        assert adis.burst_codes(b.words).tolist() == [list(range(1, 13))]
        # the noise is one bad line, however the pty cut it into reads
        assert br.stats.bad_lines == 1
        assert len(br._buf) == 0
    os.close(slave)
    os.close(master)


class _ChunkedPort:
    """A stand-in for a slow serial port: `data`, at most `chunk` bytes per read."""

    def __init__(self, data: bytes, chunk: int):
        self.data, self.chunk = bytearray(data), chunk

    @property
    def in_waiting(self):
        return min(len(self.data), self.chunk)

    def read(self, n):
        out = bytes(self.data[:min(n, self.chunk)])
        del self.data[:len(out)]
        return out


@pytest.mark.parametrize("chunk", [1000, 4097, 20000])
def test_ascii_an_overlong_run_is_one_bad_line_however_it_arrives(chunk):
    """9000 bytes without LF, then a good line: one bad line whether the run arrives in
    pieces smaller than the 4096-byte limit, just above it, or whole (the rule of the docs)."""
    from jaxcal.device.bridges import AsciiBridge

    good = b"2068,-1206,20,-20,0,0,-300,200,-200,900,0,0\n"
    br = AsciiBridge("unused", timeout=1)
    br.ser, br._t0 = _ChunkedPort(bytes(range(1, 10)) * 1000 + b"\n" + good, chunk), 0.0
    assert adis.burst_codes(br.read().words).tolist() == [SIGNED_LINE]
    assert br.stats.bad_lines == 1 and br.stats.samples == 1 and not br._buf


def test_emulator_command_line(run_cli, tmp_path):
    import os
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "jaxcal.sim.emulator", "--bridge", "usb-iss", "--protocol", "9",
                             "--hold", "20", "--move", "5", "--product-id", "0x4105", "--fault", "ea@3=0x0010"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAXCAL_CACHE_DIR": "off"})
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        code, out, err = run_cli("record", "--port", path, "--bridge", "usb-iss", "--out", tmp_path / "r.csv",
                                 "--count", 10)
        assert code == 0, err
        rec = read_record(tmp_path / "r.csv")
        assert len(rec["t"]) == 10 and rec["diag"].tolist() == [0, 0, 0, 0x0010] + [0] * 6
    finally:
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=20)
    assert "ADIS16405 emulator (usb-iss" in stderr and "sent 10 samples" in stderr


def _emulator_process(*args):
    import os
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "jaxcal.sim.emulator", "--bridge", "stream", "--protocol", "9",
                             "--hold", "20", "--move", "5", "--rate", "0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAXCAL_CACHE_DIR": "off"})
    return proc, proc.stdout.readline().strip()


def test_emulator_command_line_session_end_closes_the_port(run_cli, tmp_path):
    """The default (--at-end close): a recording longer than the session holds every sample
    and ends with exit 2, the device gone; the emulator says the session's length first."""
    proc, path = _emulator_process()
    try:
        code, _, err = run_cli("record", "--port", path, "--bridge", "stream", "--out", tmp_path / "r.csv",
                               "--duration", 600)
        assert code == 2 and "went away after 220 samples" in err, err
        assert len(read_record(tmp_path / "r.csv")["t"]) == 220  # 9 x 20 still + 8 x 5 moving
    finally:
        _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "(stream, 220 samples, at end: close;" in stderr, stderr


def test_emulator_command_line_at_end_silence_keeps_the_port_open(run_cli, tmp_path):
    """--at-end silence keeps the port open and quiet until Ctrl-C (the command line closed
    it when the session ended, so --at-end silence behaved as close): a second recorder
    after the session finds the port and no data."""
    import signal

    proc, path = _emulator_process("--at-end", "silence")
    try:
        code, _, err = run_cli("record", "--port", path, "--bridge", "stream", "--out", tmp_path / "a.csv",
                               "--count", 220)
        assert code == 0, err
        code, _, err = run_cli("record", "--port", path, "--bridge", "stream", "--out", tmp_path / "b.csv",
                               "--timeout", 1, "--count", 1)
        assert code == 2 and "no valid frame from the stream bridge" in err and "went away" not in err, err
        assert proc.poll() is None  # still serving
    finally:
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    assert "at end: silence" in stderr and "sent 220 samples" in stderr, stderr
