"""The ADIS16405 register map and pure, vectorised decoding of its output words.

Facts from the ADIS16400/ADIS16405 data sheet (Rev. B) as collected in
`shared/reference/ADIS16405.md`. Every output word carries two flags and a data field:

    bit 15  ND   new data since the last read
    bit 14  EA   some DIAG_STAT flag is set
    13:0 (or 11:0)  data: two's complement for gyro, accelerometer, magnetometer and
                    temperature, unsigned for supply and auxiliary ADC

A **burst** (`0x3E, 0x00` with CS held low) returns 12 big-endian words in `BURST_ORDER`:
SUPPLY, XGYRO, YGYRO, ZGYRO, XACCL, YACCL, ZACCL, XMAGN, YMAGN, ZMAGN, TEMP, AUX_ADC. It has
no DIAG_STAT word and no checksum.

Units everywhere in jaxcal: supply and aux in V, gyro in °/s (at the configured range),
accelerometer in mg, magnetometer in mG (1 mgauss = 1 mG), temperature in °C.

Three entry points, all numpy and batched over any leading axes:

- `decode_burst(words)`: 16-bit words *with* flags → `Burst` (physical values, per-word
  ND and EA, data codes).
- `decode_codes(codes)`: data codes whose flag bits were already stripped, as some public
  logs store them: either unsigned 14-bit (16383 = −1) or already sign-extended.
- `encode_burst(...)`: the inverse, physical values → device words (quantised to the LSB,
  clipped to the data range, flags set); the emulator uses it.

`decode_diag` names the DIAG_STAT flags; `gyro_range` reads the range from SENS_AVG.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

# --- register map (byte addresses; a 16-bit register sits at an even address) -----------

FLASH_CNT = 0x00
SUPPLY_OUT = 0x02
XGYRO_OUT = 0x04
YGYRO_OUT = 0x06
ZGYRO_OUT = 0x08
XACCL_OUT = 0x0A
YACCL_OUT = 0x0C
ZACCL_OUT = 0x0E
XMAGN_OUT = 0x10
YMAGN_OUT = 0x12
ZMAGN_OUT = 0x14
TEMP_OUT = 0x16
AUX_ADC = 0x18
XGYRO_OFF = 0x1A
YGYRO_OFF = 0x1C
ZGYRO_OFF = 0x1E
XACCL_OFF = 0x20
YACCL_OFF = 0x22
ZACCL_OFF = 0x24
XMAGN_HIF = 0x26
YMAGN_HIF = 0x28
ZMAGN_HIF = 0x2A
XMAGN_SIF = 0x2C
YMAGN_SIF = 0x2E
ZMAGN_SIF = 0x30
GPIO_CTRL = 0x32
MSC_CTRL = 0x34
SMPL_PRD = 0x36
SENS_AVG = 0x38
DIAG_STAT = 0x3C
GLOB_CMD = 0x3E
PRODUCT_ID = 0x56

#: The first byte of a burst-read frame (`BURST_CMD, 0x00`); the same address as GLOB_CMD,
#: which a *read* of turns into a burst.
BURST_CMD = 0x3E
#: Set on the first byte of a frame to write one byte to a register.
WRITE_BIT = 0x80

#: PRODUCT_ID values of an ADIS16405: the data sheet's table prints 0x4105; ADI's part-number
#: rule and public drivers give 0x4015 (= 16405). Both are accepted.
PRODUCT_IDS = (0x4015, 0x4105)

#: Power-on defaults of the control registers.
DEFAULTS = {MSC_CTRL: 0x0006, SMPL_PRD: 0x0001, SENS_AVG: 0x0402, GPIO_CTRL: 0x0000}

#: GLOB_CMD commands (write).
GLOB_CMDS = {"software_reset": 0xBE80, "precision_autonull": 0xBE10, "flash_update": 0xBE08,
             "dac_latch": 0xBE04, "factory_restore": 0xBE02, "autonull": 0xBE01}

# --- burst layout ------------------------------------------------------------------------

BURST_ORDER = (SUPPLY_OUT, XGYRO_OUT, YGYRO_OUT, ZGYRO_OUT, XACCL_OUT, YACCL_OUT, ZACCL_OUT,
               XMAGN_OUT, YMAGN_OUT, ZMAGN_OUT, TEMP_OUT, AUX_ADC)
BURST_NAMES = ("supply", "gyro_x", "gyro_y", "gyro_z", "acc_x", "acc_y", "acc_z",
               "mag_x", "mag_y", "mag_z", "temp", "aux")
BURST_WORDS = len(BURST_ORDER)
BURST_BYTES = 2 * BURST_WORDS

ND_BIT = 0x8000
EA_BIT = 0x4000

#: Data bits of each burst word. SUPPLY_OUT is 14 bits in the data sheet and 12 in ADI's
#: register map; the data sheet is followed (the two agree below 9.9 V, i.e. always).
BITS = np.array([14, 14, 14, 14, 14, 14, 14, 14, 14, 14, 12, 12])
#: Which burst words are two's complement (supply and aux are unsigned).
SIGNED = np.array([False] + [True] * 9 + [True, False])
MASKS = (1 << BITS) - 1
#: The data range of each burst word's code.
CODE_MIN = np.where(SIGNED, -(1 << (BITS - 1)), 0)
CODE_MAX = np.where(SIGNED, (1 << (BITS - 1)) - 1, MASKS)

# --- scales ------------------------------------------------------------------------------

SUPPLY_V_PER_LSB = 2.418e-3
ACC_MG_PER_LSB = 3.33
MAG_MG_PER_LSB = 0.5
TEMP_C_PER_LSB = 0.14
TEMP_C_AT_ZERO = 25.0
AUX_V_PER_LSB = 0.806e-3
#: Gyro scale (°/s per LSB) for each range setting (±°/s).
GYRO_DPS_PER_LSB = {300: 0.05, 150: 0.025, 75: 0.0125}
#: SENS_AVG bits 10:8 → gyro range (±°/s).
_RANGE_BITS = {0b100: 300, 0b010: 150, 0b001: 75}

#: Sample-period time bases of SMPL_PRD (bit 7 = 0 or 1), seconds.
TIME_BASE_S = (0.61035e-3, 18.921e-3)
#: SMPL_PRD values at or above this select the low-power mode (SCLK <= 300 kHz).
LOW_POWER_SMPL_PRD = 0x0A
#: The default output rate (SMPL_PRD = 0x0001).
FULL_RATE_HZ = 1.0 / (TIME_BASE_S[0] * 2)

# --- DIAG_STAT ---------------------------------------------------------------------------

#: DIAG_STAT bit → (flag name, meaning), data-sheet bit order (the Linux driver swaps the X/Z
#: gyro self-test bits; the data sheet is followed). Bit 7 is not used.
DIAG_FLAGS = {
    15: ("z_accel_self_test", "Z accelerometer self-test failure"),
    14: ("y_accel_self_test", "Y accelerometer self-test failure"),
    13: ("x_accel_self_test", "X accelerometer self-test failure"),
    12: ("z_gyro_self_test", "Z gyroscope self-test failure"),
    11: ("y_gyro_self_test", "Y gyroscope self-test failure"),
    10: ("x_gyro_self_test", "X gyroscope self-test failure"),
    9: ("alarm_2", "alarm 2 active"),
    8: ("alarm_1", "alarm 1 active"),
    6: ("flash_checksum", "flash test checksum failure"),
    5: ("self_test", "self-test error"),
    4: ("overrange", "sensor overrange"),
    3: ("spi_failure", "SPI communication failure"),
    2: ("flash_update_failure", "flash update failure"),
    1: ("supply_high", "power supply above 5.25 V"),
    0: ("supply_low", "power supply below 4.75 V"),
}


def decode_diag(value: int) -> tuple[str, ...]:
    """The names of the DIAG_STAT flags set in `value`, most significant bit first; a set
    bit 7 (unused) shows up as `'bit_7'`."""
    value = int(value)
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"DIAG_STAT is a 16-bit register; got {value}")
    return tuple(DIAG_FLAGS[b][0] if b in DIAG_FLAGS else f"bit_{b}"
                 for b in range(15, -1, -1) if value >> b & 1)


def describe_diag(value: int) -> str:
    """DIAG_STAT in words, e.g. `'0x0001: power supply below 4.75 V'`."""
    names = decode_diag(value)
    meanings = {n: m for n, m in DIAG_FLAGS.values()}
    return f"0x{int(value):04X}: " + (", ".join(meanings.get(n, n) for n in names) or "no flag set")


def diag_table(values) -> dict[str, np.ndarray]:
    """Vectorised `decode_diag`: flag name → boolean array shaped like `values`."""
    v = np.asarray(values).astype(np.int64)
    return {name: (v >> bit & 1).astype(bool) for bit, (name, _) in DIAG_FLAGS.items()}


# --- configuration registers -------------------------------------------------------------

def gyro_range(sens_avg: int) -> int:
    """The gyro range (±°/s: 300, 150 or 75) set by SENS_AVG bits 10:8."""
    bits = (int(sens_avg) >> 8) & 0b111
    if bits not in _RANGE_BITS:
        raise ValueError(
            f"SENS_AVG = 0x{int(sens_avg):04X}: bits 10:8 = {bits:03b} select no gyro range "
            f"(100 = ±300, 010 = ±150, 001 = ±75 °/s)"
        )
    return _RANGE_BITS[bits]


def sens_avg_value(gyro_range_dps: int, taps_log2: int) -> int:
    """The SENS_AVG word for a gyro range (±°/s) and 2**taps_log2 averaging taps."""
    inverse = {v: k for k, v in _RANGE_BITS.items()}
    if gyro_range_dps not in inverse:
        raise ValueError(f"gyro range must be 300, 150 or 75 °/s, got {gyro_range_dps}")
    if not 0 <= taps_log2 <= 7:
        raise ValueError(f"SENS_AVG filter setting M (2**M taps) must be 0..7, got {taps_log2}")
    return inverse[gyro_range_dps] << 8 | taps_log2


def sample_rate(smpl_prd: int) -> float:
    """Output rate (Hz) set by SMPL_PRD: tS = tB · (NS + 1), NS = bits 6:0, tB by bit 7."""
    smpl_prd = int(smpl_prd)
    return 1.0 / (TIME_BASE_S[smpl_prd >> 7 & 1] * ((smpl_prd & 0x7F) + 1))


def smpl_prd_for_rate(rate_hz: float) -> int:
    """The SMPL_PRD value whose output rate is closest to `rate_hz` (checked against both
    time bases); 819.2 Hz is the fastest."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"the sample rate must be a positive number of Hz, got {rate_hz}")
    # NS = 0 on the fast time base would be 1638.4 Hz, beyond the rated 819.2 SPS
    candidates = [base << 7 | ns for base in (0, 1) for ns in range(128) if base or ns]
    # compare on a log scale: a ratio error, not an absolute one
    return min(candidates, key=lambda v: (abs(math.log(sample_rate(v) / rate_hz)), v))


# --- decoding ----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Burst:
    """Decoded bursts; leading axes as the input (written `n` below).

    - `supply_v` (n,), `gyro` (n, 3) °/s, `acc` (n, 3) mg, `mag` (n, 3) mG, `temp_c` (n,),
      `aux_v` (n,)
    - `codes` (n, 12): data codes (LSB) in `BURST_ORDER`, sign-extended where signed
    - `nd`, `ea` (n, 12): the ND and EA flag of each word (all False from `decode_codes`)
    """

    supply_v: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    temp_c: np.ndarray
    aux_v: np.ndarray
    codes: np.ndarray
    nd: np.ndarray
    ea: np.ndarray

    def flag_masks(self) -> tuple[np.ndarray, np.ndarray]:
        """ND and EA as 12-bit masks per burst (bit k = word k of `BURST_ORDER`)."""
        weights = 1 << np.arange(BURST_WORDS)
        return self.nd @ weights, self.ea @ weights


def sign_extend(codes, bits):
    """Two's-complement value of unsigned `bits`-bit codes (0x3FFF → −1 for 14 bits)."""
    codes = np.asarray(codes).astype(np.int64)
    bits = np.asarray(bits)
    sign = np.left_shift(1, bits - 1)
    return (codes ^ sign) - sign


def words_from_bytes(data) -> np.ndarray:
    """Big-endian burst bytes (any multiple of 24) → (n, 12) uint16 words."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        data = bytes(data)
    if len(data) % BURST_BYTES:
        raise ValueError(f"burst data must be a multiple of {BURST_BYTES} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=">u2").reshape(-1, BURST_WORDS).astype(np.uint16)


def _check_last_axis(a, what):
    if a.shape[-1:] != (BURST_WORDS,):
        raise ValueError(f"{what} must have {BURST_WORDS} values on the last axis (burst order), got shape {a.shape}")


def _physical(codes: np.ndarray, gyro_range_dps: int):
    """Data codes (…, 12) → the physical fields of `Burst`."""
    if gyro_range_dps not in GYRO_DPS_PER_LSB:
        raise ValueError(f"gyro range must be 300, 150 or 75 °/s, got {gyro_range_dps}")
    c = codes.astype(np.float64)
    return dict(
        supply_v=c[..., 0] * SUPPLY_V_PER_LSB,
        gyro=c[..., 1:4] * GYRO_DPS_PER_LSB[gyro_range_dps],
        acc=c[..., 4:7] * ACC_MG_PER_LSB,
        mag=c[..., 7:10] * MAG_MG_PER_LSB,
        temp_c=TEMP_C_AT_ZERO + c[..., 10] * TEMP_C_PER_LSB,
        aux_v=c[..., 11] * AUX_V_PER_LSB,
    )


def burst_codes(words) -> np.ndarray:
    """Data codes (…, 12) int64 of burst words: flags masked off, sign-extended where signed."""
    w = np.asarray(words)
    _check_last_axis(w, "burst words")
    raw = w.astype(np.int64) & MASKS
    return np.where(SIGNED, sign_extend(raw, BITS), raw)


def decode_burst(words, *, gyro_range: int = 300) -> Burst:
    """Decode 16-bit burst words (…, 12) in `BURST_ORDER` into physical units.

    **Arguments:**
    - `words`: integer array, the words exactly as read (ND and EA in bits 15 and 14).
    - `gyro_range`: the configured gyro range in ±°/s (300, 150 or 75; see `gyro_range()`).

    **Returns:** a `Burst`.
    """
    w = np.asarray(words)
    if not np.issubdtype(w.dtype, np.integer):
        raise ValueError(f"burst words must be integers, got dtype {w.dtype}")
    codes = burst_codes(w)
    w = w.astype(np.int64)
    return Burst(**_physical(codes, gyro_range), codes=codes, nd=(w & ND_BIT) != 0, ea=(w & EA_BIT) != 0)


CODE_FORMS = ("either", "signed", "unsigned")


def words_from_codes(codes, form: str = "either") -> np.ndarray:
    """Data codes whose flag bits were stripped (…, 12, burst order) → words with the
    flags clear (uint16).

    `form` says how the two's-complement words (gyro, acc, mag, temp) are written:

    - `'signed'`: sign-extended, −8192..8191 (−2048..2047 for TEMP); strict, no
      ambiguity: 9000 on a gyro word is an error, not −7384;
    - `'unsigned'`: the raw two's-complement code, 0..16383 (0..4095), 16383 = −1;
    - `'either'` (the default, for public logs stored either way): −8192..16383, a value
      in 8192..16383 read as unsigned.

    SUPPLY and AUX_ADC are unsigned in every form (0..16383 and 0..4095). A value outside
    the range of its form raises `ValueError` naming it."""
    if form not in CODE_FORMS:
        raise ValueError(f"form must be one of {', '.join(CODE_FORMS)}, got {form!r}")
    c = np.asarray(codes)
    _check_last_axis(c, "codes")
    c = c.astype(np.int64)
    lo = np.zeros(BURST_WORDS, dtype=np.int64) if form == "unsigned" else CODE_MIN
    hi = CODE_MAX if form == "signed" else MASKS
    bad = (c < lo) | (c > hi)
    if bad.any():
        idx = np.argwhere(bad)[0]
        k = idx[-1]
        kind = {"signed": "signed ", "unsigned": "unsigned "}.get(form, "") if SIGNED[k] else ""
        raise ValueError(
            f"{BURST_NAMES[k]} code {int(c[tuple(idx)])} is outside the {BITS[k]}-bit {kind}range "
            f"{int(lo[k])}..{int(hi[k])}"
        )
    return (c & MASKS).astype(np.uint16)


def decode_codes(codes, *, gyro_range: int = 300) -> Burst:
    """Decode data codes whose flag bits were already stripped (see `words_from_codes`)."""
    return decode_burst(words_from_codes(codes), gyro_range=gyro_range)


# --- plausibility of a burst (for transports without a checksum) ----------------------

#: The supply band of the data sheet (V) and the margin allowed around it before a burst
#: is taken for a wrecked one unless DIAG_STAT flags the supply (the IMU's own comparator
#: sets DIAG_STAT bit 0/1, and with it EA, outside the band; the margin keeps a rail at the
#: edge from being refused).
SUPPLY_BAND_V = (4.75, 5.25)
SUPPLY_MARGIN_V = 0.10
#: Rated ranges (data-sheet Table 1): acc ±18 g, mag ±2.5 gauss. The gyro is not checked:
#: a hand turns a unit faster than ±300 °/s, and its output then simply saturates at the
#: ADC's ±409.55 °/s (every code of the 14-bit word is a rate it can report).
ACC_RANGE_MG = 18000.0
MAG_RANGE_MG = 2500.0
#: A reading up to this factor beyond its rated range is accepted without the overrange flag
#: (it need not trip exactly at the rated value); beyond it, DIAG_STAT must flag it.
RANGE_MARGIN = 1.05
#: Temperature accepted at all: the operating range −40..+85 °C with 15 °C to spare.
TEMP_LIMITS_C = (-55.0, 100.0)
_UNUSED_12 = 0x3000  # bits 13:12 of the 12-bit words (TEMP, AUX_ADC) carry no data
#: The DIAG_STAT bits that explain a value outside its band: supply below / above it, and
#: a sensor overrange (acc, mag).
DIAG_SUPPLY_LOW, DIAG_SUPPLY_HIGH, DIAG_OVERRANGE = 1 << 0, 1 << 1, 1 << 4


def check_burst(words, *, gyro_range: int = 300, diag: int | None = None) -> str | None:
    """Why one burst (12 words with flags, `BURST_ORDER`) cannot be what the IMU clocked
    out, or None if it passes every check. The checks, in order:

    1. ND is the same on all 12 words, and so is EA (one burst is one sample; EA mirrors
       DIAG_STAT, which is one register);
    2. each code fits its word: bits 13:12 of the 12-bit AUX_ADC word are 0, those of TEMP
       0 or a sign extension of its bit 11;
    3. supply within `SUPPLY_BAND_V` ± `SUPPLY_MARGIN_V`, unless DIAG_STAT flags it (bit 0
       below the band, bit 1 above it);
    4. acc and mag within `RANGE_MARGIN` × their rated range (±18 g, ±2.5 gauss), unless
       DIAG_STAT flags a sensor overrange (bit 4);
    5. temperature within `TEMP_LIMITS_C` (no flag covers it).

    The flags that can excuse a value: none when EA is clear (no DIAG_STAT flag is set);
    with EA set, those of `diag`, DIAG_STAT as read right after the burst. `diag=None` (not
    read yet) excuses every flagged value, so that a caller checks the burst, reads
    DIAG_STAT, and checks it again with the value.

    A burst read shifted by any number of bytes, or taken from another reply, fails one
    of these with near certainty (check 1 alone passes random data with odds ~1e-6)."""
    w = np.asarray(words).astype(np.int64).reshape(BURST_WORDS)
    nd, ea = (w & ND_BIT) != 0, (w & EA_BIT) != 0
    if nd.any() != nd.all():
        return f"ND differs between the words of one burst (set on {_names(nd)})"
    if ea.any() != ea.all():
        return f"EA differs between the words of one burst (set on {_names(ea)})"
    # TEMP: bits 13:12 clear, or a sign extension of bit 11 (a 14-bit copy of the same
    # value, 0x3FF0 for -16 LSB, is no sign of a shift); AUX_ADC (unsigned): clear
    hi = int(w[10]) & _UNUSED_12
    if hi and not (hi == _UNUSED_12 and w[10] & 0x0800):
        return f"temp word 0x{int(w[10]):04X} has bits 13:12 set and is not sign-extended (a 12-bit register)"
    if w[11] & _UNUSED_12:
        return f"aux word 0x{int(w[11]):04X} has bits 13:12 set (a 12-bit unsigned register)"
    b = decode_burst(w, gyro_range=gyro_range)
    flags = 0 if not ea[0] else 0xFFFF if diag is None else int(diag)

    def unflagged(bit: int, what: str) -> str:
        return ("with EA clear" if not ea[0] else
                f"and DIAG_STAT 0x{flags:04X} does not flag it (bit {bit.bit_length() - 1}: {what})")

    lo, hi = SUPPLY_BAND_V
    for out, bit, what in ((b.supply_v < lo - SUPPLY_MARGIN_V, DIAG_SUPPLY_LOW, f"supply below {lo} V"),
                           (b.supply_v > hi + SUPPLY_MARGIN_V, DIAG_SUPPLY_HIGH, f"supply above {hi} V")):
        if out and not flags & bit:
            return f"supply {float(b.supply_v):.3f} V outside {lo}..{hi} V {unflagged(bit, what)}"
    if not flags & DIAG_OVERRANGE:
        for name, v, rng, unit in (("acc", b.acc, ACC_RANGE_MG, "mg"), ("mag", b.mag, MAG_RANGE_MG, "mG")):
            k = int(np.argmax(np.abs(v)))
            if abs(v[k]) > RANGE_MARGIN * rng:
                return (f"{name}_{'xyz'[k]} {float(v[k]):.6g} {unit} beyond the ±{rng:g} {unit} range "
                        f"{unflagged(DIAG_OVERRANGE, 'sensor overrange')}")
    if not TEMP_LIMITS_C[0] <= b.temp_c <= TEMP_LIMITS_C[1]:
        return f"temperature {float(b.temp_c):.1f} °C outside {TEMP_LIMITS_C[0]:g}..{TEMP_LIMITS_C[1]:g} °C"
    return None


def _names(mask) -> str:
    return ", ".join(n for n, m in zip(BURST_NAMES, mask) if m)


# --- encoding (the emulator's side) ------------------------------------------------------

def encode_burst(*, supply_v, gyro, acc, mag, temp_c, aux_v, gyro_range: int = 300,
                 nd=True, ea=False) -> np.ndarray:
    """Physical values → device words (n, 12) uint16: rounded to the LSB, clipped to each
    register's data range (as the ADC saturates), ND/EA flags set (booleans broadcast over
    the words, or (n, 12))."""
    if gyro_range not in GYRO_DPS_PER_LSB:
        raise ValueError(f"gyro range must be 300, 150 or 75 °/s, got {gyro_range}")
    supply_v = np.asarray(supply_v, dtype=float)
    n = np.broadcast_shapes(supply_v.shape, np.shape(temp_c), np.shape(aux_v), np.shape(gyro)[:-1],
                            np.shape(acc)[:-1], np.shape(mag)[:-1])
    lsb = np.empty(n + (BURST_WORDS,))
    lsb[..., 0] = supply_v / SUPPLY_V_PER_LSB
    lsb[..., 1:4] = np.asarray(gyro, dtype=float) / GYRO_DPS_PER_LSB[gyro_range]
    lsb[..., 4:7] = np.asarray(acc, dtype=float) / ACC_MG_PER_LSB
    lsb[..., 7:10] = np.asarray(mag, dtype=float) / MAG_MG_PER_LSB
    lsb[..., 10] = (np.asarray(temp_c, dtype=float) - TEMP_C_AT_ZERO) / TEMP_C_PER_LSB
    lsb[..., 11] = np.asarray(aux_v, dtype=float) / AUX_V_PER_LSB
    codes = np.clip(np.rint(lsb), CODE_MIN, CODE_MAX).astype(np.int64)
    words = codes & MASKS
    words = words | np.where(np.broadcast_to(nd, words.shape), ND_BIT, 0)
    words = words | np.where(np.broadcast_to(ea, words.shape), EA_BIT, 0)
    return words.astype(np.uint16)
