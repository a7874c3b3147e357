"""ADIS16405 decoding: the data-sheet example, hand-made words for every register type with
its flags, stripped 14-bit codes, DIAG_STAT, SENS_AVG and SMPL_PRD."""

import numpy as np
import pytest

from jaxcal.device import adis16405 as adis

ND, EA = adis.ND_BIT, adis.EA_BIT


def burst(**words):
    """A (12,) word array, zeros except the named slots (names of `BURST_NAMES`)."""
    w = np.zeros(adis.BURST_WORDS, dtype=np.uint16)
    for name, value in words.items():
        w[adis.BURST_NAMES.index(name)] = value
    return w


def test_register_map_and_burst_order():
    assert (adis.SUPPLY_OUT, adis.XGYRO_OUT, adis.XACCL_OUT, adis.XMAGN_OUT, adis.TEMP_OUT, adis.AUX_ADC) == (
        0x02, 0x04, 0x0A, 0x10, 0x16, 0x18)
    assert (adis.SMPL_PRD, adis.SENS_AVG, adis.DIAG_STAT, adis.GLOB_CMD, adis.PRODUCT_ID) == (0x36, 0x38, 0x3C, 0x3E, 0x56)
    assert adis.BURST_ORDER == tuple(range(0x02, 0x1A, 2))
    assert adis.BURST_CMD == 0x3E and adis.BURST_BYTES == 24
    assert set(adis.PRODUCT_IDS) == {0x4015, 0x4105}


@pytest.mark.parametrize("slot", ["gyro_x", "gyro_y", "gyro_z"])
def test_datasheet_example_0x3B4A_is_minus_60_3_dps(slot):
    b = adis.decode_burst(burst(**{slot: 0x3B4A}))
    k = "xyz".index(slot[-1])
    assert b.codes[adis.BURST_NAMES.index(slot)] == -1206
    assert b.gyro[k] == pytest.approx(-60.3, abs=1e-12)
    assert not b.nd.any() and not b.ea.any()


def test_gyro_scale_follows_the_range():
    w = burst(gyro_x=0x3B4A)
    assert adis.decode_burst(w, gyro_range=150).gyro[0] == pytest.approx(-30.15)
    assert adis.decode_burst(w, gyro_range=75).gyro[0] == pytest.approx(-15.075)
    with pytest.raises(ValueError, match="300, 150 or 75"):
        adis.decode_burst(w, gyro_range=200)


# (slot, word, expected code, physical value, ND, EA) for every register type
WORDS = [
    ("supply", 0x0814, 2068, 5.000424, False, False),           # 5.0 V ≈ 0x0814
    ("supply", 0x8814, 2068, 5.000424, True, False),
    ("supply", 0x3FFF, 16383, 16383 * 2.418e-3, False, False),  # unsigned 14 bits: no sign
    ("supply", 0xFFFF, 16383, 16383 * 2.418e-3, True, True),
    ("gyro_y", 0x1FFF, 8191, 409.55, False, False),
    ("gyro_y", 0x2000, -8192, -409.6, False, False),
    ("gyro_y", 0xFFFF, -1, -0.05, True, True),                  # flags do not leak into the value
    ("gyro_z", 0x8000, 0, 0.0, True, False),
    ("gyro_z", 0x4001, 1, 0.05, False, True),
    ("acc_x", 0x8001, 1, 3.33, True, False),
    ("acc_y", 0xBFFF, -1, -3.33, True, False),
    ("acc_z", 0xC000 | (-300 & 0x3FFF), -300, -999.0, True, True),
    ("mag_x", 0x3FFE, -2, -1.0, False, False),
    ("mag_y", 0x8384, 900, 450.0, True, False),
    ("mag_z", 0x5FFF, 8191, 4095.5, False, True),
    ("temp", 0x0000, 0, 25.0, False, False),                    # 0x000 ≈ 25 °C
    ("temp", 0x8FFF, -1, 24.86, True, False),                   # 12-bit two's complement
    ("temp", 0x07FF, 2047, 25 + 2047 * 0.14, False, False),
    ("temp", 0x3800, -2048, 25 - 2048 * 0.14, False, False),    # bits 13:12 are not data
    ("temp", 0xC001, 1, 25.14, True, True),
    ("aux", 0x0FFF, 4095, 4095 * 0.806e-3, False, False),       # unsigned 12 bits
    ("aux", 0xB000, 0, 0.0, True, False),
    ("aux", 0x4800, 2048, 2048 * 0.806e-3, False, True),
]


@pytest.mark.parametrize("slot, word, code, value, nd, ea", WORDS)
def test_hand_made_words(slot, word, code, value, nd, ea):
    k = adis.BURST_NAMES.index(slot)
    b = adis.decode_burst(burst(**{slot: word}))
    assert b.codes[k] == code
    assert bool(b.nd[k]) is nd and bool(b.ea[k]) is ea
    assert not np.delete(b.nd, k).any() and not np.delete(b.ea, k).any()
    field = {"supply": b.supply_v, "temp": b.temp_c, "aux": b.aux_v}.get(slot)
    if field is None:
        field = {"gyro": b.gyro, "acc": b.acc, "mag": b.mag}[slot[:-2]]["xyz".index(slot[-1])]
    assert float(field) == pytest.approx(value, abs=1e-9)


def test_vectorised_over_many_bursts_and_flag_masks():
    rng = np.random.default_rng(1)
    words = rng.integers(0, 1 << 16, size=(5, 7, 12)).astype(np.uint16)
    b = adis.decode_burst(words)
    assert b.gyro.shape == (5, 7, 3) and b.supply_v.shape == (5, 7) and b.nd.shape == (5, 7, 12)
    one = adis.decode_burst(words[3, 4])
    np.testing.assert_array_equal(b.codes[3, 4], one.codes)
    np.testing.assert_array_equal(b.acc[3, 4], one.acc)
    nd, ea = adis.decode_burst(np.array([burst(supply=ND, aux=ND | EA, gyro_x=EA)])).flag_masks()
    assert nd.tolist() == [1 | 1 << 11] and ea.tolist() == [1 << 1 | 1 << 11]


def test_words_from_bytes_is_big_endian():
    data = bytes([0x3B, 0x4A]) + bytes(22)
    w = adis.words_from_bytes(data)
    assert w.shape == (1, 12) and w[0, 0] == 0x3B4A
    assert adis.words_from_bytes(data * 3).shape == (3, 12)
    with pytest.raises(ValueError, match="multiple of 24"):
        adis.words_from_bytes(data[:-1])


def test_sign_extend():
    assert adis.sign_extend([0, 1, 0x1FFF, 0x2000, 0x3FFF], 14).tolist() == [0, 1, 8191, -8192, -1]
    assert adis.sign_extend([0x7FF, 0x800, 0xFFF], 12).tolist() == [2047, -2048, -1]


def test_stripped_codes_16383_is_minus_one():
    """Public logs with the flags stripped but not sign-extended: 16383 = −1."""
    codes = burst(supply=2068, gyro_x=16383, gyro_y=8192, gyro_z=8191, acc_z=16084, mag_x=16383, temp=4095, aux=4095)
    b = adis.decode_codes(codes.astype(np.int64))
    assert b.gyro.tolist() == pytest.approx([-0.05, -409.6, 409.55])
    assert b.acc[2] == pytest.approx(-300 * 3.33)
    assert b.mag[0] == -0.5 and b.temp_c == pytest.approx(24.86) and b.aux_v == pytest.approx(4095 * 0.806e-3)
    assert not b.nd.any() and not b.ea.any()
    # the already sign-extended form means the same
    signed = np.where(adis.SIGNED, adis.sign_extend(codes.astype(np.int64) & adis.MASKS, adis.BITS), codes)
    np.testing.assert_array_equal(adis.decode_codes(signed).codes, b.codes)


@pytest.mark.parametrize("slot, code", [("gyro_x", 16384), ("gyro_x", -8193), ("temp", 4096), ("temp", -2049),
                                        ("aux", -1), ("supply", 16384)])
def test_stripped_codes_out_of_range(slot, code):
    with pytest.raises(ValueError, match=f"{slot} code {code} is outside"):
        adis.decode_codes(burst().astype(np.int64) + np.eye(12, dtype=np.int64)[adis.BURST_NAMES.index(slot)] * code)


def test_wrong_shapes_and_types():
    with pytest.raises(ValueError, match="12 values"):
        adis.decode_burst(np.zeros((3, 11), dtype=np.uint16))
    with pytest.raises(ValueError, match="integers"):
        adis.decode_burst(np.zeros(12))


def test_diag_stat_flags_follow_the_data_sheet():
    assert adis.decode_diag(0x0001) == ("supply_low",)
    assert adis.decode_diag(0x0002) == ("supply_high",)
    assert adis.decode_diag(0x0008) == ("spi_failure",)
    assert adis.decode_diag(0x0010) == ("overrange",)
    # data-sheet order (the Linux driver swaps the X/Z gyro bits)
    assert adis.decode_diag(0x0400) == ("x_gyro_self_test",)
    assert adis.decode_diag(0x1000) == ("z_gyro_self_test",)
    assert adis.decode_diag(0x8000) == ("z_accel_self_test",)
    assert adis.decode_diag(0x2000) == ("x_accel_self_test",)
    assert adis.decode_diag(0x0300) == ("alarm_2", "alarm_1")
    assert adis.decode_diag(0x0080) == ("bit_7",)
    assert adis.decode_diag(0) == ()
    assert len(adis.decode_diag(0xFF7F)) == 15
    assert adis.describe_diag(0x0011) == "0x0011: sensor overrange, power supply below 4.75 V"
    t = adis.diag_table(np.array([0x0001, 0x0010, 0]))
    assert t["supply_low"].tolist() == [True, False, False] and t["overrange"].tolist() == [False, True, False]
    with pytest.raises(ValueError, match="16-bit"):
        adis.decode_diag(0x10000)


def test_gyro_range_from_sens_avg():
    assert adis.gyro_range(0x0402) == 300  # the default
    assert adis.gyro_range(0x0204) == 150
    assert adis.gyro_range(0x0106) == 75
    for bad in (0x0002, 0x0602, 0x0702):
        with pytest.raises(ValueError, match="select no gyro range"):
            adis.gyro_range(bad)
    assert adis.sens_avg_value(75, 4) == 0x0104
    assert adis.gyro_range(adis.sens_avg_value(150, 2)) == 150


def test_sample_rate_and_smpl_prd():
    assert adis.sample_rate(0x0001) == pytest.approx(819.2, rel=1e-4)
    assert adis.sample_rate(0x0081) == pytest.approx(1 / (2 * 18.921e-3))
    assert adis.smpl_prd_for_rate(819.2) == 0x0001
    assert adis.smpl_prd_for_rate(5000) == 0x0001  # no faster setting than the rated 819.2
    assert adis.smpl_prd_for_rate(100) == 0x0F  # 102.4 Hz
    assert adis.smpl_prd_for_rate(1.0) == 0x80 | 52  # slow time base
    assert adis.smpl_prd_for_rate(20) >= adis.LOW_POWER_SMPL_PRD


def test_encode_is_the_inverse_of_decode():
    rng = np.random.default_rng(2)
    n = 50
    phys = dict(supply_v=rng.uniform(4.7, 5.3, n), gyro=rng.uniform(-290, 290, (n, 3)), acc=rng.uniform(-2e4, 2e4, (n, 3)),
                mag=rng.uniform(-2500, 2500, (n, 3)), temp_c=rng.uniform(-40, 85, n), aux_v=rng.uniform(0, 3.3, n))
    words = adis.encode_burst(**phys, nd=True)
    b = adis.decode_burst(words)
    assert b.nd.all() and not b.ea.any()
    assert np.abs(b.gyro - phys["gyro"]).max() <= 0.025 + 1e-9
    assert np.abs(b.acc - phys["acc"]).max() <= 3.33 / 2 + 1e-9
    assert np.abs(b.mag - phys["mag"]).max() <= 0.25 + 1e-9
    assert np.abs(b.temp_c - phys["temp_c"]).max() <= 0.07 + 1e-9
    # the ADC saturates: clipped to the 14-bit range, not wrapped
    w = adis.encode_burst(supply_v=5.0, gyro=[500, -500, 0], acc=[40000, -40000, 0], mag=[0, 0, 0], temp_c=25, aux_v=9,
                          nd=False, ea=True)
    c = adis.decode_burst(w).codes
    assert c[1:3].tolist() == [8191, -8192] and c[4:6].tolist() == [8191, -8192] and c[11] == 4095
    assert (w & EA).all() and not (w & ND).any()


# --- strict code forms (the ascii bridge) ------------------------------------------------

@pytest.mark.parametrize("form, slot, code, ok", [
    ("signed", "gyro_x", -8192, True), ("signed", "gyro_x", 8191, True), ("signed", "gyro_x", 9000, False),
    ("signed", "gyro_x", 16383, False), ("signed", "temp", -2048, True), ("signed", "temp", 2048, False),
    ("signed", "supply", 16383, True), ("signed", "supply", -1, False), ("signed", "aux", 4096, False),
    ("unsigned", "gyro_x", 16383, True), ("unsigned", "gyro_x", -1, False), ("unsigned", "temp", 4095, True),
    ("unsigned", "temp", -5, False), ("unsigned", "supply", 16384, False),
    ("either", "gyro_x", 9000, True), ("either", "gyro_x", -8192, True), ("either", "gyro_x", -8193, False)])
def test_code_forms(form, slot, code, ok):
    codes = np.zeros(12, dtype=np.int64)
    codes[adis.BURST_NAMES.index(slot)] = code
    if ok:
        w = adis.words_from_codes(codes, form)
        assert adis.burst_codes(w)[adis.BURST_NAMES.index(slot)] == (
            adis.sign_extend(code & adis.MASKS[adis.BURST_NAMES.index(slot)], adis.BITS[adis.BURST_NAMES.index(slot)])
            if adis.SIGNED[adis.BURST_NAMES.index(slot)] else code)
    else:
        with pytest.raises(ValueError, match=f"{slot} code {code} is outside the .*range"):
            adis.words_from_codes(codes, form)


def test_code_form_must_be_known():
    with pytest.raises(ValueError, match="form must be one of either, signed, unsigned"):
        adis.words_from_codes(np.zeros(12, dtype=np.int64), "hex")


# --- plausibility of a burst (the usb-iss bridge) ----------------------------------------

def _good(**kw):
    args = dict(supply_v=5.0, gyro=[1.0, -2.0, 3.0], acc=[10.0, -20.0, -1000.0], mag=[100.0, -50.0, 400.0],
                temp_c=25.0, aux_v=0.1)
    args.update(kw)
    return adis.encode_burst(**args)


def test_check_burst_accepts_real_bursts_with_or_without_nd_and_ea():
    assert adis.check_burst(_good()) is None
    assert adis.check_burst(_good(nd=False)) is None  # polled faster than the IMU samples
    assert adis.check_burst(_good(ea=True)) is None
    assert adis.check_burst(_good(gyro=[409.0, -409.0, 0.0])) is None  # the gyro saturates, it is not refused


@pytest.mark.parametrize("kw, ea, reason", [
    (dict(supply_v=4.6), False, "supply 4.599 V outside 4.75..5.25 V"), (dict(supply_v=5.4), False, "supply 5.399 V"),
    (dict(acc=[0.0, 19000.0, 0.0]), False, "acc_y 19001 mg beyond the ±18000 mg range"), (dict(mag=[0.0, 0.0, -2700.0]), False, "mag_z -2700"),
    (dict(temp_c=-60.0), False, "temperature -60"), (dict(temp_c=-60.0), True, "temperature -60")])
def test_check_burst_refuses_values_out_of_their_band(kw, ea, reason):
    assert reason in adis.check_burst(_good(ea=ea, **kw))


@pytest.mark.parametrize("kw", [dict(supply_v=4.6), dict(acc=[0.0, 19000.0, 0.0]), dict(mag=[0.0, 0.0, -2700.0])])
def test_check_burst_takes_flagged_out_of_band_values(kw):
    # with EA set the IMU says so itself (DIAG_STAT supply or overrange flag)
    assert adis.check_burst(_good(ea=True, **kw)) is None


@pytest.mark.parametrize("kw, diag, reason", [
    (dict(supply_v=4.6), 0x0001, None), (dict(supply_v=4.6), 0x0013, None),
    (dict(supply_v=4.6), 0x0010, "supply 4.599 V outside 4.75..5.25 V and DIAG_STAT 0x0010 does not flag it "
                                 "(bit 0: supply below 4.75 V)"),
    (dict(supply_v=4.6), 0x0002, "(bit 0: supply below"), (dict(supply_v=4.6), 0x0000, "DIAG_STAT 0x0000"),
    (dict(supply_v=5.4), 0x0002, None), (dict(supply_v=5.4), 0x0001, "(bit 1: supply above 5.25 V)"),
    (dict(acc=[0.0, 19000.0, 0.0]), 0x0010, None),
    (dict(acc=[0.0, 19000.0, 0.0]), 0x0001, "acc_y 19001 mg beyond the ±18000 mg range and DIAG_STAT 0x0001 "
                                            "does not flag it (bit 4: sensor overrange)"),
    (dict(mag=[0.0, 0.0, -2700.0]), 0x0011, None), (dict(mag=[0.0, 0.0, -2700.0]), 0x0003, "mag_z -2700"),
    (dict(temp_c=-60.0), 0xFFFF, "temperature -60"),  # no flag covers the temperature
])
def test_check_burst_with_ea_takes_only_what_diag_stat_flags(kw, diag, reason):
    """With EA set and DIAG_STAT read, a value out of its band must be one DIAG_STAT flags:
    bit 0 supply low, bit 1 supply high, bit 4 overrange (data-sheet DIAG_STAT)."""
    why = adis.check_burst(_good(ea=True, **kw), diag=diag)
    assert why is None if reason is None else reason in why


def test_check_burst_with_ea_clear_takes_no_flag():
    # EA clear: no DIAG_STAT flag is set, whatever value is passed
    assert "with EA clear" in adis.check_burst(_good(supply_v=4.6), diag=0xFFFF)


def test_check_burst_edges_of_the_bands():
    assert adis.check_burst(_good(supply_v=4.66)) is None and adis.check_burst(_good(supply_v=5.34)) is None
    assert adis.check_burst(_good(acc=[18890.0, 0, 0])) is None and adis.check_burst(_good(mag=[2620.0, 0, 0])) is None


def test_check_burst_refuses_mixed_flags_and_bits_outside_a_12_bit_word():
    w = _good()
    w[5] ^= adis.ND_BIT  # clear it on XACCL only
    assert adis.check_burst(w).startswith("ND differs between the words of one burst (set on supply, gyro_x")
    w = _good(ea=True)
    w[0] ^= adis.EA_BIT
    assert adis.check_burst(w).startswith("EA differs")
    for k, kw in ((10, {}), (11, {}), (10, dict(temp_c=20.0))):
        w = _good(**kw)
        w[k] = w[k] | 0x1000
        assert "has bits 13:12 set" in adis.check_burst(w)


def test_check_burst_takes_temp_sign_extended_to_14_bits():
    w = _good(temp_c=20.0)  # below 25 °C: a negative code, -36 LSB
    assert w[10] & 0x0FFF == 0x0FDC and adis.check_burst(w) is None
    w[10] |= 0x3000  # the same value written as a 14-bit word
    assert adis.check_burst(w) is None and adis.decode_burst(w).temp_c == pytest.approx(25 - 36 * 0.14)
    w = _good(temp_c=30.0)  # positive: bits 13:12 may not be set
    w[10] |= 0x3000
    assert "not sign-extended" in adis.check_burst(w)


def test_check_burst_refuses_every_shift_of_a_reply():
    """A USB-ISS reply (FF, 2 don't-care bytes, 24 burst bytes) read from 1..26 bytes too
    early or too late, over many real bursts (the emulator's session): never accepted."""
    from _emulator_helpers import session

    words = session().words()[::7]
    stream = b"".join(b"\xff\x00\x00" + w.astype(">u2").tobytes() for w in words)
    n = 27
    for shift in range(1, n):
        for k in range(len(words) - 1):
            start = k * n + shift
            burst = adis.words_from_bytes(stream[start + 3:start + n])[0]
            assert adis.check_burst(burst) is not None, (shift, k)
