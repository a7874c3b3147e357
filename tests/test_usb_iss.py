"""The USB-ISS bridge against a misbehaving adapter (issue 16), on the emulator over a real
pseudo-terminal: each fault of the issue on its own, several in one recording, and retries
running out. What must hold every time: every intact burst the emulator served is recorded,
in order, and nothing else (no row from a shifted or wrecked reply); the summary's counters
equal the faults injected."""

import numpy as np
import pytest
from _emulator_helpers import assert_matches_sent, read_record, session

from jaxcal.device import adis16405 as adis
from jaxcal.device.bridges import ISS_MAX_WAIT, ISS_TRIES, BridgeError, UsbIssBridge
from jaxcal.sim.emulator import Emulator

BURST = bytes([0x61, 0x3E, 0x00]) + bytes(24)
COUNT = 200


# 3 s: each try waits min(1 s, 3 s / 3) = 1 s for a reply, which a loaded machine still
# answers in time (a reply late only because the test machine was busy would be counted as
# missing, and the counts below would no longer be those of the faults injected)
def _record(run_cli, tmp_path, faults, count=COUNT, timeout=3, sess=None):
    out = tmp_path / "rec.csv"
    with Emulator("usb-iss", sess or session(), faults=faults) as emu:
        code, stdout, stderr = run_cli("record", "--port", emu.path, "--bridge", "usb-iss", "--out", out,
                                       "--count", count, "--timeout", timeout)
    assert emu.error is None
    return code, stdout, stderr, read_record(out), emu


def _counters(retries, rejected, missing, stray):
    return (f"{retries} retries ({rejected} rejected replies, {missing} missing replies), "
            f"{stray} stray bytes")


# (fault, the bursts it wrecks, retries, rejected replies, missing replies, stray bytes)
FAULTS = [
    ("stray@40", [], 0, 0, 0, 1),  # one stray byte after reply 40: cleared before command 41
    ("stray@40=9", [], 0, 0, 0, 9),
    ("stale@40", [], 0, 0, 0, 3),  # FF 00 00 ahead of reply 40: the reply behind it is found
    ("garbage@40=7", [], 0, 0, 0, 7),  # 7 garbage bytes ahead of reply 40: likewise
    # garbage and a truncated reply: neither reading passes; the first 27 bytes count as the
    # (rejected) reply, the 2 after them as stray
    ("garbage@40=7 drop@40", [40], 1, 1, 0, 2),
    ("drop@40", [40], 1, 1, 0, 0),  # a truncated reply (5 bytes short)
    ("skip@40", [40], 1, 0, 1, 0),  # no reply at all
    ("fail@40", [40], 1, 1, 0, 0),  # the documented failure reply 00 …
    # a late reply: missing within the wait, then sent ahead of the reply to the retry; it is
    # the earlier of two whole replies that arrive together, and its 27 bytes are stray
    ("late@40", [40], 1, 0, 1, 27),
    ("flip@40", [40], 1, 1, 0, 0),  # ZACCL's sign bit flipped on the wire: +26 g with EA clear
    ("flip@40=0x0B", [40], 1, 1, 0, 0),  # SUPPLY's bit 11: 0.05 V with EA clear
]


@pytest.mark.parametrize("fault, wrecked, retries, rejected, missing, stray", FAULTS,
                         ids=[f[0] for f in FAULTS])
def test_each_fault_alone_loses_only_the_wrecked_burst(run_cli, tmp_path, fault, wrecked, retries, rejected,
                                                       missing, stray):
    code, out, err, rec, emu = _record(run_cli, tmp_path, fault.split())
    assert code == 0, err
    assert [f.index for f in emu.sent if not f.intact] == wrecked
    assert_matches_sent(rec, emu.intact()[:COUNT])  # every intact burst, in order, and nothing else
    assert f"{COUNT} samples, 0 EA events, {_counters(retries, rejected, missing, stray)}" in out
    # the burst was sent again once for each retry, right after the wrecked one
    assert sum(c == BURST for c in emu.commands) == COUNT + retries
    np.testing.assert_array_equal(rec["seq"], np.arange(COUNT))


def test_the_shifted_reply_of_the_issue_is_not_recorded(run_cli, tmp_path):
    """A stale FF 00 00 ahead of a reply: the old reader recorded the shifted bytes (supply
    0.33 V, 25 g). Now the shifted reading is refused and the whole reply behind the stale
    bytes is recorded instead; every row is physical."""
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["stale@40", "stale@41"])
    assert code == 0, err
    assert all(f.intact for f in emu.sent)
    assert (np.abs(rec["supply_v"] - 5.0) < 0.05).all()
    assert (np.abs(np.column_stack([rec["acc_x"], rec["acc_y"], rec["acc_z"]])) < 1100).all()
    assert_matches_sent(rec, emu.sent[:COUNT])
    assert _counters(0, 0, 0, 6) in out


def test_every_fault_in_one_recording_counted_exactly(run_cli, tmp_path):
    faults = ["stray@20=5", "stale@40", "garbage@60=7", "drop@80=3", "skip@100", "fail@120", "ea@140=0x0010",
              "stray@141", "fail@160", "fail@161",  # two in a row: the third try succeeds
              "late@170", "flip@180", "ea@190=0x0001", "flip@190"]
    code, out, err, rec, emu = _record(run_cli, tmp_path, faults)
    assert code == 0, err
    assert [f.index for f in emu.sent if not f.intact] == [80, 100, 120, 160, 161, 170, 180, 190]
    assert_matches_sent(rec, emu.intact()[:COUNT])
    # retries: drop, skip, fail ×3, late, flip ×2; missing: skip, late; stray: 5 + 3 + 7 + 1 + 27 (the late reply)
    assert f"{COUNT} samples, 1 EA events, {_counters(8, 6, 2, 5 + 3 + 7 + 1 + 27)}" in out
    row = np.flatnonzero(rec["ea"])
    assert len(row) == 1 and rec["diag"][row[0]] == 0x0010  # DIAG_STAT read after the EA burst


def test_a_flagged_burst_is_checked_against_its_diag_stat(run_cli, tmp_path):
    """EA lifts the range checks only for what DIAG_STAT flags: a burst with EA whose
    DIAG_STAT says supply low (bit 0), and whose ZACCL sign bit flipped on the wire (+26 g),
    is refused, since no overrange (bit 4) explains 26 g; the burst is sent again."""
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["ea@40=0x0001", "flip@40"])
    assert code == 0, err
    assert [f.index for f in emu.sent if not f.intact] == [40]
    assert_matches_sent(rec, emu.intact()[:COUNT])
    assert (rec["ea"] == 0).all() and (rec["diag"] == 0).all()  # the flagged burst was not written
    assert f"{COUNT} samples, 0 EA events, {_counters(1, 1, 0, 0)}" in out
    k = [i for i, c in enumerate(emu.commands) if c == BURST][40]
    assert emu.commands[k + 1:k + 4] == [b"\x61\x3c\x00", b"\x61\x00\x00", BURST]  # DIAG_STAT, then again


def test_a_weak_rail_flags_every_burst_and_the_checks_still_hold(run_cli, tmp_path):
    """A USB rail below 4.75 V (the adapter gives at most 80 mA and the IMU draws 70): the
    IMU sets DIAG_STAT bit 0, and EA, on every burst. The 4.55 V supply is recorded, as
    DIAG_STAT explains it; the acceleration and field checks still apply, so the burst whose
    ZACCL sign bit flipped (+26 g) is refused and read again."""
    weak = session(supply_v=4.55)
    faults = [f"ea@{k}=0x0001" for k in range(COUNT + 1)] + ["flip@60"]
    code, out, err, rec, emu = _record(run_cli, tmp_path, faults, sess=weak)
    assert code == 0, err
    assert [f.index for f in emu.sent if not f.intact] == [60]
    assert_matches_sent(rec, emu.intact()[:COUNT])
    assert (rec["ea"] == 4095).all() and (rec["diag"] == 0x0001).all() and (rec["supply_v"] < 4.6).all()
    assert f"{COUNT} samples, {COUNT} EA events, {_counters(1, 1, 0, 0)}" in out


def test_retries_running_out_stop_with_every_reason(run_cli, tmp_path):
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["fail@40", "drop@41", "skip@42"])
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert f"no valid reply from the USB-ISS on {emu.path} to 61 3E 00 00 … (burst read) in 3 tries" in err
    assert "try 1: failure reply 00 00 00 00 … (the adapter could not do the transfer)" in err
    assert "try 2: truncated reply FF 00 00 88 … (22 of 27 bytes)" in err
    assert "try 3: no reply within 1 s" in err
    assert "SPI mode" not in err  # the old message blamed the adapter's mode
    assert "holds the 40 samples received before that" in err
    assert_matches_sent(rec, emu.sent[:40])
    assert "recorded 40 samples" in out and _counters(2, 2, 1, 0) in out


def test_a_shifted_reading_that_fails_is_named(run_cli, tmp_path):
    """Garbage ahead of a truncated reply, three times: no reading passes; the reason is
    the first reading's (here a burst whose flags disagree, or a first byte other than FF)."""
    faults = [f for k in (40, 41, 42) for f in (f"stale@{k}", f"drop@{k}=2")]
    code, out, err, rec, emu = _record(run_cli, tmp_path, faults)
    assert code == 2
    assert err.count("ND differs between the words of one burst") == 3
    assert_matches_sent(rec, emu.sent[:40])
    # each try: 28 bytes (FF 00 00 and a reply 2 bytes short), one rejected reply of 27 and 1 stray
    assert "recorded 40 samples" in out and _counters(2, 3, 0, 3) in out


def test_failure_replies_running_out(run_cli, tmp_path):
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["fail@10", "fail@11", "fail@12"])
    assert code == 2
    assert err.count("failure reply 00") == 3 and "holds the 10 samples" in err
    assert_matches_sent(rec, emu.sent[:10])
    assert "recorded 10 samples" in out and _counters(2, 3, 0, 0) in out


def test_missing_replies_running_out_is_silence_with_the_time_it_took(run_cli, tmp_path):
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["skip@30=3"])
    assert code == 2
    assert (f"no reply from the USB-ISS on {emu.path} to 61 3E 00 00 … (burst read) within 3 s "
            f"(3 tries of 1 s)") in err
    assert_matches_sent(rec, emu.sent[:30])
    assert _counters(2, 0, 3, 0) in out


def test_a_missing_reply_within_the_tries_is_recovered(run_cli, tmp_path):
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["skip@30=2"])
    assert code == 0, err
    assert_matches_sent(rec, emu.intact()[:COUNT])
    assert _counters(2, 0, 2, 0) in out


def test_default_timeout_message_rounds_the_wait(run_cli, tmp_path):
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["skip@5=3"], timeout=2)
    assert code == 2 and "within 2 s (3 tries of 0.667 s)" in err
    assert_matches_sent(rec, emu.sent[:5])
    assert _counters(2, 0, 3, 0) in out


def test_wait_per_try_follows_the_timeout():
    assert ISS_TRIES == 3 and ISS_MAX_WAIT == 1.0
    assert UsbIssBridge("loop://", timeout=0.6).wait == pytest.approx(0.2)
    assert UsbIssBridge("loop://", timeout=2.0).wait == pytest.approx(2 / 3)
    assert UsbIssBridge("loop://", timeout=30).wait == 1.0


def test_input_is_cleared_before_every_command(run_cli, tmp_path):
    """Bytes that arrive between two exchanges are read and counted before the next command
    is sent: a USB-ISS that echoes garbage after every reply still records every burst."""
    faults = [f"stray@{k}=2" for k in range(0, COUNT, 10)]
    code, out, err, rec, emu = _record(run_cli, tmp_path, faults)
    assert code == 0, err
    assert_matches_sent(rec, emu.sent[:COUNT])
    assert _counters(0, 0, 0, 2 * len(faults)) in out


def test_emulator_refuses_a_fault_of_another_bridge():
    with pytest.raises(ValueError, match="fault 'crc' does not apply to the usb-iss bridge"):
        Emulator("usb-iss", session(), faults=["crc@3"])
    with pytest.raises(ValueError, match="fault 'stale' does not apply to the stream bridge"):
        Emulator("stream", session(), faults=["stale@3"])
    with pytest.raises(ValueError, match="fault 'late' does not apply to the ascii bridge"):
        Emulator("ascii", session(), faults=["late@3"])
    with pytest.raises(ValueError, match=r"flip@3=192: give 0xWB, bit B \(0..F\) of burst word W \(0..B\)"):
        Emulator("usb-iss", session(), faults=["flip@3=0xC0"])


def test_check_burst_passes_every_emulated_burst():
    w = session().words()
    assert all(adis.check_burst(x) is None for x in w)


@pytest.mark.parametrize("fails", [1, 2])
def test_a_failed_diag_stat_read_is_retried_as_a_pair(run_cli, tmp_path, fails):
    """DIAG_STAT after an EA burst: a failure reply to its first transfer is retried with
    both transfers (the second alone would answer for address 0x00), and the value kept is
    the register's."""
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["ea@50=0x0011", f"regfail@50={fails}"])
    assert code == 0, err
    assert_matches_sent(rec, emu.sent[:COUNT])
    assert rec["diag"][50] == 0x0011 and np.count_nonzero(rec["diag"]) == 1
    k = [i for i, c in enumerate(emu.commands) if c == BURST][50]
    assert emu.commands[k + 1:k + 4 + fails] == [b"\x61\x3c\x00"] * (fails + 1) + [b"\x61\x00\x00", BURST]
    assert f"1 EA events, {_counters(fails, fails, 0, 0)}" in out


def test_register_reads_running_out(run_cli, tmp_path):
    code, out, err, rec, emu = _record(run_cli, tmp_path, ["ea@50", "regfail@50=3"])
    assert code == 2
    assert f"no valid reply from the USB-ISS on {emu.path} to 61 3C 00, 61 00 00 (read register 0x3C) in 3 tries" in err
    assert "holds the 50 samples received before that" in err  # the EA burst without its DIAG_STAT is not written
    assert_matches_sent(rec, emu.sent[:50])
    assert "recorded 50 samples" in out and f"0 EA events, {_counters(2, 3, 0, 0)}" in out  # (not delivered)


def test_docs_state_the_policy_the_code_follows():
    import pathlib

    doc = (pathlib.Path(__file__).parent.parent / "docs" / "recording.md").read_text()
    assert f"**wait = min({ISS_MAX_WAIT:g} s, timeout / {ISS_TRIES})**" in doc
    assert f"**At most {ISS_TRIES} tries** per command" in doc
    lo, hi = adis.SUPPLY_BAND_V
    assert f"{lo}–{hi} V ± {adis.SUPPLY_MARGIN_V:g} V" in doc
    assert f"{adis.RANGE_MARGIN:g} × ±{adis.ACC_RANGE_MG / 1000:g} g, {adis.RANGE_MARGIN:g} × ±{adis.MAG_RANGE_MG / 1000:g} gauss" in doc
    t0, t1 = adis.TEMP_LIMITS_C
    assert f"−{-t0:g} … +{t1:g} °C" in doc
    # and the recorded output it shows is what this build prints
    assert _counters(3, 2, 1, 11) in doc


# --- the two readings of a reply, on a scripted port ------------------------------------

class ScriptedPort:
    """A stand-in for the serial port: each write gets the next scripted answer."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.buf = bytearray()
        self.writes = []

    @property
    def in_waiting(self):
        return len(self.buf)

    def write(self, data):
        self.writes.append(bytes(data))
        self.buf += self.answers.pop(0)

    def read(self, n):
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out


def _bridge(answers):
    br = UsbIssBridge("scripted", timeout=0.3)
    br.ser = ScriptedPort(answers)
    br._t0 = 0.0
    return br


def _reply(words):
    return b"\xff\x00\x00" + np.asarray(words, dtype=">u2").tobytes()


def test_a_reply_behind_stray_bytes_is_found_and_one_before_them_kept():
    w = session().words()[:3]
    br = _bridge([b"\x42" + _reply(w[0]), _reply(w[1]) + b"\x42\x43", _reply(w[2])])
    got = [br.read().words[0].tolist() for _ in range(3)]
    assert got == w.tolist()
    assert (br.stats.stray_bytes, br.stats.rejected_replies, br.stats.retries) == (3, 0, 0)


def test_two_readings_that_both_pass_are_refused_and_retried():
    """A register read answered FF FF 40 15: FF FF 40 and FF 40 15 both open with FF; which
    is the reply cannot be told, so it is asked again."""
    br = _bridge([b"\xff\x00\x00", b"\xff\xff\x40\x15", b"\xff\x00\x00", b"\xff\x40\x15"])
    assert br.read_register(adis.PRODUCT_ID) == 0x4015
    assert (br.stats.rejected_replies, br.stats.retries, br.stats.stray_bytes) == (1, 1, 1)
    assert br.ser.writes == [b"\x61\x56\x00", b"\x61\x00\x00"] * 2


def test_a_register_reply_with_one_stray_byte_after_it_is_kept():
    br = _bridge([b"\xff\x00\x00", b"\xff\x40\x15\x99"])
    assert br.read_register(adis.PRODUCT_ID) == 0x4015
    assert (br.stats.rejected_replies, br.stats.stray_bytes) == (0, 1)


def test_a_late_burst_reply_ahead_of_the_retrys_is_stray():
    """No reply within the wait; then the late reply arrives with the reply to the retry
    right behind it: the later of the two whole bursts is recorded, the late one is 27
    stray bytes."""
    w = session().words()[:2]
    br = _bridge([b"", _reply(w[0]) + _reply(w[1])])
    assert br.read().words[0].tolist() == w[1].tolist()
    s = br.stats
    assert (s.missed_replies, s.retries, s.rejected_replies, s.stray_bytes, s.samples) == (1, 1, 0, 27, 1)


def test_two_whole_register_replies_are_refused():
    """A register reply has no check of its own: FF 00 00 FF 40 15 may be a late reply and
    this one, or this one and stray bytes, so the read is asked again."""
    br = _bridge([b"\xff\x00\x00", b"\xff\x00\x00\xff\x40\x15", b"\xff\x00\x00", b"\xff\x40\x15"])
    assert br.read_register(adis.PRODUCT_ID) == 0x4015
    assert (br.stats.rejected_replies, br.stats.retries, br.stats.stray_bytes) == (1, 1, 3)
    assert br.ser.writes == [b"\x61\x56\x00", b"\x61\x00\x00"] * 2


VERSION, ACK = b"\x07\x08\x00", b"\xff\x00"
READ_PID = [b"\xff\x00\x00", b"\xff\x40\x15"]
READ_SENS = [b"\xff\x00\x00", b"\xff\x04\x02"]


def test_start_up_finds_the_version_behind_a_stray_byte():
    br = _bridge([b"\x99" + VERSION, ACK, *READ_PID, *READ_SENS])
    br._start()
    assert br.version == {"module_id": 7, "firmware": 8, "mode": 0} and br.product_id == 0x4015
    assert br.gyro_range == 300 and (br.stats.stray_bytes, br.stats.retries) == (1, 0)


def test_start_up_retries_a_garbled_ack_but_not_a_nack():
    br = _bridge([VERSION, b"\xff\x01", ACK, *READ_PID, *READ_SENS])
    br._start()
    assert br.ser.writes[1:3] == [b"\x5a\x02\x93\x05"] * 2 and br.stats.rejected_replies == 1
    br = _bridge([VERSION, b"\x00\x06"])
    with pytest.raises(BridgeError, match=r"refused SPI mode 3 at 1000 kHz \(5A 02 93 05 → NACK 0x06: internal error 1\)"):
        br._start()
    assert len(br.ser.writes) == 2  # a NACK is an answer: not asked again


def test_start_up_asks_again_before_refusing_a_product_id():
    br = _bridge([VERSION, ACK, b"\xff\x00\x00", b"\xff\x41\x16", *READ_PID, *READ_SENS])
    br._start()
    assert br.product_id == 0x4015
