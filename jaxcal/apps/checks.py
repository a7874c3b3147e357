"""The host-side checks of the public entry points: data that cannot give a calibration
are refused here, once, with an `InputError` that says what is wrong and what to do. The
traced core behind them assumes checked data."""

from __future__ import annotations

import math

import numpy as np

from ..core.conventions import MIN_POSITIONS
from ..core.diagnostics import MIN_PER_QUADRANT, PLANARITY_LIMIT, REFERENCE_TOLERANCE
from ..errors import InputError

_KNOWN_MAGNITUDES = [
    (1.0, "g (gravity in g)"), (9.80665, "m/s² (gravity)"), (1000.0, "mg (gravity)"),
    (0.5, "gauss (Earth field 0.25–0.65 G)"), (500.0, "mG (Earth field 250–650 mG)"),
    (50.0, "µT (Earth field 25–65 µT)"), (50000.0, "nT (Earth field 25 000–65 000 nT)"),
    (1000.0 / 3.33, "raw ADIS16405 accelerometer codes (3.33 mg/LSB)"),
]


def guess_units(median_norm: float) -> str:
    """What units a set of readings with this median magnitude looks like."""
    best = min(_KNOWN_MAGNITUDES, key=lambda kv: abs(math.log(median_norm / kv[0])))
    return best[1]


def check_reference(reference) -> float:
    """The reference magnitude as a float; refuses anything but a positive number."""
    try:
        reference = float(reference)
    except (TypeError, ValueError):
        raise InputError(f"the reference must be a number, got {reference!r}") from None
    if not math.isfinite(reference) or reference <= 0:
        raise InputError(f"the reference magnitude must be a positive number, got {reference}")
    return reference


def check_noise_sd(noise_sd) -> float | None:
    """A given noise sd as a float (None stays None: estimated from the residuals)."""
    if noise_sd is None:
        return None
    try:
        v = float(noise_sd)
    except (TypeError, ValueError):
        v = math.nan
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"noise_sd must be a positive number (the per-axis sd of one position), got {noise_sd!r}")
    return v


def check_count(m: int, min_positions: int = MIN_POSITIONS) -> None:
    if m < min_positions:
        raise InputError(f"{m} positions: the nine-parameter model needs at least {min_positions} (the paper uses 21 to 36)")


def check_dof(m: int, noise_fixed: bool) -> None:
    """Estimating the noise sd (the posterior's, the Laplace approximation's) needs m − 9 ≥ 3."""
    if not noise_fixed and m - MIN_POSITIONS < 3:
        raise InputError(
            f"{m} positions leave {m - MIN_POSITIONS} degree(s) of freedom: estimating the noise sd needs at least "
            f"{MIN_POSITIONS + 3} positions (m − 9 ≥ 3); add positions or give noise_sd (--noise-sd)"
        )


def check_inputs(y, reference, *, min_positions: int = MIN_POSITIONS) -> np.ndarray:
    """Refuse data that cannot determine the nine parameters; returns y as float (m, 3)."""
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape[1] != 3:
        raise InputError(f"positions must be an (m, 3) array, got shape {y.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(y), axis=1))
    if bad.size:
        raise InputError(f"position {bad[0]} is NaN or infinite ({bad.size} such); remove those rows")
    reference = check_reference(reference)
    check_count(len(y), min_positions)
    med = float(np.median(np.linalg.norm(y, axis=1)))
    if med == 0 or abs(med - reference) > REFERENCE_TOLERANCE * reference:
        hint = f"; the data look like {guess_units(med)}" if med > 0 else ""
        raise InputError(
            f"median |y| of the data is {med:.6g} but the reference is {reference:.6g} "
            f"(more than {REFERENCE_TOLERANCE:.0%} apart){hint}: give the reference in the data's units"
        )
    c = y - y.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)  # numpy: the host check must not compile anything
    pl = float(sv[-1] / sv[0])
    if pl < PLANARITY_LIMIT:
        raise InputError(
            f"all positions lie on one plane or one cone (singular value ratio {pl:.2g}): the nine "
            "parameters are not determined; add positions rotated about the other axes"
        )
    return y


def coverage_report(counts) -> tuple[bool, str]:
    """(meets the paper's rule, a one-line summary) for (3, 4) quadrant counts."""
    counts = np.asarray(counts)
    ok = bool((counts >= MIN_PER_QUADRANT).all())
    txt = "; ".join(f"{a}: {'/'.join(str(int(c)) for c in row)}" for a, row in zip("xyz", counts))
    return ok, txt


#: The field–gravity angle of a paired file is the same at every static position (the local
#: inclination). Calibrated, its sd over the positions of a sound session is a fraction of a
#: degree (0.1–0.6° on the simulated paper sessions); far beyond this it is not noise but a
#: swapped or mislabelled column, the wrong calibration, or positions taken next to iron.
DIP_SPREAD_LIMIT_DEG = 3.0


def dip_spread_deg(acc, mag) -> float:
    """The sd (degrees) over rows of the angle between gravity (−acc) and the field, of
    calibrated readings (NaN with fewer than 5 finite rows)."""
    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    ok = np.all(np.isfinite(acc), axis=1) & np.all(np.isfinite(mag), axis=1)
    acc, mag = acc[ok], mag[ok]
    if len(mag) < 5:
        return float("nan")
    down = -acc / np.linalg.norm(acc, axis=1, keepdims=True)
    s = np.sum(down * mag, axis=1) / np.linalg.norm(mag, axis=1)
    return float(np.std(np.degrees(np.arcsin(np.clip(s, -1.0, 1.0))), ddof=1))


def paired_warning(acc, mag) -> str | None:
    """A warning when the field–gravity angle of calibrated paired readings varies far
    beyond noise (None when it does not)."""
    sd = dip_spread_deg(acc, mag)
    if not sd > DIP_SPREAD_LIMIT_DEG:
        return None
    return (f"the angle between gravity and the field varies by {sd:.1f} deg (sd) over the positions, where it "
            f"should be constant (the local inclination; well under {DIP_SPREAD_LIMIT_DEG:g} deg for sound data): "
            "a swapped or mislabelled acc_*/mag_* column, the wrong calibration, or positions next to iron?")
