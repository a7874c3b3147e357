"""The host-side checks of the public entry points: data that cannot give a calibration
are refused here, once, with an `InputError` that says what is wrong and what to do. The
traced core behind them assumes checked data."""

from __future__ import annotations

import math

import numpy as np

from ..core.conventions import MIN_POSITIONS, reference_units
from ..core.diagnostics import MIN_PER_QUADRANT, PLANARITY_LIMIT, REFERENCE_TOLERANCE
from ..errors import InputError

#: How a message names the unit a magnitude is in (`conventions.REFERENCE_RANGES`); the
#: ADIS16405's accelerometer codes (3.33 mg/LSB: |g| ≈ 300) are tried first, as their 300
#: overlaps a weak field in mG.
_ADIS_CODES = (285.0, 316.0, "raw ADIS16405 accelerometer codes (3.33 mg/LSB)")
_UNIT_LABELS = {"g": "g (gravity in g)", "m/s^2": "m/s² (gravity)", "mg": "mg (gravity)",
                "G": "gauss (Earth field 0.25–0.65 G)", "mG": "mG (Earth field 250–650 mG)",
                "uT": "µT (Earth field 25–65 µT)", "nT": "nT (Earth field 25 000–65 000 nT)"}


def guess_units(magnitude: float) -> str:
    """What units a magnitude looks like (a fitted sphere radius, or a reference); a size
    that is |g| or the Earth's field in no unit is said to be so (raw counts, most likely)."""
    lo, hi, label = _ADIS_CODES
    if lo <= magnitude <= hi:
        return label
    unit = reference_units(magnitude)
    return _UNIT_LABELS[unit] if unit else "raw counts (|g| or the Earth's field in no unit)"


#: `input_units` values that mean "the readings are not in the reference's units": the
#: scale factors then carry the conversion (issue 14).
COUNTS = "counts"


def sphere_fits(y, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Centre (..., 3) and radius (...) of the sphere through the positions y (..., m, 3)
    (valid rows `mask` (..., m); linear least squares on |y|² = 2 c·y + k, centred and
    scaled), vectorised over leading unit axes in numpy: the host checks must not compile
    anything. The radius is the scale of the data whatever the hard iron (the centre);
    NaN where the rows do not define a sphere (fewer than four, or on one plane)."""
    y = np.asarray(y, dtype=float)
    ok = np.all(np.isfinite(y), axis=-1) if mask is None else np.asarray(mask, bool) & np.all(np.isfinite(y), axis=-1)
    w = ok.astype(float)
    n = np.maximum(w.sum(-1), 1.0)
    ys = np.where(ok[..., None], y, 0.0)
    c0 = ys.sum(-2) / n[..., None]
    x = np.where(ok[..., None], ys - c0[..., None, :], 0.0)
    s = np.sqrt((x * x).sum((-2, -1)) / n)
    s = np.where(s > 0, s, 1.0)
    x = x / s[..., None, None]
    A = np.concatenate([2 * x, w[..., None]], axis=-1)
    b = (x * x).sum(-1) * w
    G = np.einsum("...mi,...mj->...ij", A, A)
    rhs = np.einsum("...mi,...m->...i", A, b)
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(G)
        sol = np.linalg.solve(G + np.where(np.isfinite(cond), 0.0, 1.0)[..., None, None] * np.eye(4), rhs[..., None])[..., 0]
        c = sol[..., :3]
        r = s * np.sqrt(sol[..., 3] + (c * c).sum(-1))
    bad = ~(cond < 1e12) | (ok.sum(-1) < 4)
    return np.where(bad[..., None], np.nan, c0 + s[..., None] * c), np.where(bad, np.nan, r)


def reference_message(radius: float, reference: float, *, fitted: bool = True) -> str:
    """Why a reference does not match data of this fitted radius, naming the units each
    looks like (once, consistently)."""
    what = "the radius of the sphere fitted to the data" if fitted else "the data's magnitude"
    data_u, ref_u = guess_units(radius), guess_units(reference)
    head = (f"{what} is {radius:.6g} but the reference is {reference:.6g} (more than {REFERENCE_TOLERANCE:.0%} "
            f"apart; the fit allows any hard iron)")
    if data_u == ref_u:
        return (f"{head}: both look like {data_u}, so the reference value is wrong for these data (another "
                "place's field? another sensor's data?); check the reference")
    return (f"{head}: the data look like {data_u}, the reference like {ref_u}; give the reference in the "
            f"data's units, or, for readings in counts or another unit than the reference's, pass "
            f"input_units='{COUNTS}' (--input-units {COUNTS})")


def check_input_units(input_units) -> str | None:
    """None (the readings are in the reference's units) or 'counts'."""
    if input_units is None or input_units == COUNTS:
        return input_units
    raise InputError(f"input_units must be None (the reference's units) or {COUNTS!r} (raw counts or any other "
                     f"unit: the scale factors carry the conversion), got {input_units!r}")


def check_reference(reference) -> float:
    """The reference magnitude as a float; refuses anything but a positive number."""
    try:
        reference = float(reference)
    except (TypeError, ValueError):
        raise InputError(f"the reference must be a number, got {reference!r}") from None
    if not math.isfinite(reference) or reference <= 0:
        raise InputError(f"the reference magnitude must be a positive number, got {reference}")
    return reference


def check_noise_sd(noise_sd, name: str = "noise_sd") -> float | None:
    """A given noise sd (`name`: the argument's) as a float (None stays None: estimated
    from the residuals)."""
    if noise_sd is None:
        return None
    try:
        v = float(noise_sd)
    except (TypeError, ValueError):
        v = math.nan
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"{name} must be a positive number (the per-axis sd of one position), got {noise_sd!r}")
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


def host_only(name: str, use: str, *values) -> None:
    """Refuse traced input (under `jax.jit`, `jax.grad`, `jax.vmap`) to a checked host call
    with a message naming the traced function to use, instead of JAX's
    TracerArrayConversionError from deep inside the checks (which read the data on the host)."""
    if not any(type(v).__module__.startswith("jax") for v in _leaves(values)):
        return  # numpy, lists, numbers: nothing traced (and no JAX import for the check)
    import jax

    if any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(values)):
        raise TypeError(f"{name} is a checked host call and cannot be traced (jax.jit, jax.grad, jax.vmap): its "
                        f"checks read the data on the host. In traced code use {use} (data assumed checked)")


def _leaves(x):
    if isinstance(x, (list, tuple)):
        for v in x:
            yield from _leaves(v)
    elif isinstance(x, dict):
        for v in x.values():
            yield from _leaves(v)
    else:
        yield x


def check_inputs(y, reference, *, min_positions: int = MIN_POSITIONS, input_units: str | None = None) -> np.ndarray:
    """Refuse data that cannot determine the nine parameters; returns y as float (m, 3).

    The reference is compared with the radius of a sphere fitted to the data (so a centre,
    the hard iron, of any size is accepted), unless `input_units` says the readings are in
    other units than the reference ('counts')."""
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape[1] != 3:
        raise InputError(f"positions must be an (m, 3) array, got shape {y.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(y), axis=1))
    if bad.size:
        raise InputError(f"position {bad[0]} is NaN or infinite ({bad.size} such); remove those rows")
    reference = check_reference(reference)
    check_count(len(y), min_positions)
    input_units = check_input_units(input_units)
    c = y - y.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)  # numpy: the host check must not compile anything
    pl = float(sv[-1] / sv[0])
    if pl < PLANARITY_LIMIT:
        raise InputError(
            f"all positions lie on one plane or one cone (singular value ratio {pl:.2g}): the nine "
            "parameters are not determined; add positions rotated about the other axes"
        )
    if input_units is None:
        _, radius = sphere_fits(y)
        radius = float(radius)
        if not radius > 0:
            raise InputError("the positions do not define a sphere (all on one plane?): add positions rotated "
                             "about the other axes")
        if abs(radius - reference) > REFERENCE_TOLERANCE * reference:
            raise InputError(reference_message(radius, reference))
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


def _gravity_field_angles(acc, mag):
    """The inclination seen at each row of calibrated paired readings (degrees; the
    compass's `compass_setup.dip_angles_deg`), NaN where a row is not finite."""
    from .compass_setup import dip_angles_deg

    with np.errstate(invalid="ignore", divide="ignore"):
        return dip_angles_deg(np.asarray(acc, dtype=float), np.asarray(mag, dtype=float))


def dip_spread_deg(acc, mag) -> float:
    """The sd (degrees) over rows of the angle between gravity (−acc) and the field, of
    calibrated readings (NaN with fewer than 5 finite rows)."""
    a = _gravity_field_angles(acc, mag)
    a = a[np.isfinite(a)]
    return float(np.std(a, ddof=1)) if len(a) >= 5 else float("nan")


#: A position of a paired file whose field–gravity angle is off the session's median by
#: more than this many robust sds (1.4826 × the median absolute deviation) is an outlier: a
#: field bent by iron near that one position, which its norm need not show ...
ANGLE_OUTLIER_K = 4.0
#: ... the robust sd floored at this (degrees), so that the near-perfect positions of a
#: simulation do not flag a few hundredths of a degree (a sound session's sd: 0.1–0.6°).
ANGLE_SD_FLOOR_DEG = 0.05


def angle_outliers(acc, mag, k: float = ANGLE_OUTLIER_K) -> list[dict]:
    """The rows of calibrated paired readings whose field–gravity angle is off the median
    by more than `k` robust sds, as `{"position": row, "reason": ...}` (the calibration
    JSON's `diagnostics.outliers` entries); none with fewer than 5 finite rows."""
    a = _gravity_field_angles(acc, mag)
    ok = np.isfinite(a)
    if ok.sum() < 5:
        return []
    med = float(np.median(a[ok]))
    sd = max(1.4826 * float(np.median(np.abs(a[ok] - med))), ANGLE_SD_FLOOR_DEG)
    out = []
    for i in np.flatnonzero(ok & (np.abs(a - med) > k * sd)):
        out.append({"position": int(i), "reason": f"field–gravity angle {a[i]:.2f}° against the session's "
                    f"{med:.2f}°: off by {abs(a[i] - med) / sd:.1f} robust sd (iron near this position?)"})
    return out


def paired_warning(acc, mag) -> str | None:
    """A warning when the field–gravity angle of calibrated paired readings varies far
    beyond noise (None when it does not)."""
    sd = dip_spread_deg(acc, mag)
    if not sd > DIP_SPREAD_LIMIT_DEG:
        return None
    return (f"the angle between gravity and the field varies by {sd:.1f} deg (sd) over the positions, where it "
            f"should be constant (the local inclination; well under {DIP_SPREAD_LIMIT_DEG:g} deg for sound data): "
            "a swapped or mislabelled acc_*/mag_* column, the wrong calibration, or positions next to iron?")


# --- identifiability and plausibility (issue 14) ------------------------------------------------

from ..core.diagnostics import MAX_ANGLE_DEG, MAX_SF_RATIO, SF_RANGE  # noqa: E402  (see diagnostics.plausible)

_AXES_OF = {"alpha_yx_deg": "xy", "alpha_zx_deg": "xz", "alpha_zy_deg": "yz", "sf_x": "x", "sf_y": "y",
            "sf_z": "z", "b_x": "x", "b_y": "y", "b_z": "z"}


def implausible(vector, centre, radius) -> list[str]:
    """What makes a fitted vector (model units, the reference's units) physically
    implausible, in words ([] when nothing does): `diagnostics.plausible`, explained."""
    v = np.asarray(vector, dtype=float)
    if not np.all(np.isfinite(v)):
        return ["the fit is not finite"]
    out = []
    ang = np.degrees(np.abs(v[:3]))
    if ang.max() > MAX_ANGLE_DEG:
        out.append(f"a non-orthogonality angle of {ang.max():.3g}° (more than {MAX_ANGLE_DEG:g}°)")
    sf = v[3:6]
    if sf.min() < SF_RANGE[0] or sf.max() > SF_RANGE[1] or sf.max() > MAX_SF_RATIO * sf.min():
        out.append(f"scale factors {', '.join(f'{x:.3g}' for x in sf)} (outside [{SF_RANGE[0]:g}, {SF_RANGE[1]:g}] "
                   f"or more than {MAX_SF_RATIO:g}× apart)")
    if np.all(np.isfinite(centre)) and np.isfinite(radius):
        d = float(np.linalg.norm(v[6:] - centre))
        if d > radius:
            out.append(f"a bias {d:.4g} from the centre of the data's sphere (radius {radius:.4g})")
    return out


def _motion_hint(keys) -> str:
    axes = sorted({a for k in keys for a in _AXES_OF[k]})
    which = " and ".join(axes)
    return (f"add positions with the {which} ax{'is' if len(axes) == 1 else 'es'} pointing along and against the "
            "reference direction (gravity or the field): turn the sensor on its sides and upside down, about "
            "more than one axis, not only about one")


def identifiability_report(rel_before, rel_after) -> dict:
    """The `diagnostics["identifiability"]` object: CRB sd / plausible range per parameter
    at the start and at the fit (`diagnostics.identifiability`), the limits, and the
    parameters above them (at the fit)."""
    from ..core.conventions import PARAM_KEYS
    from ..core.diagnostics import IDENTIFY_LIMIT, WEAK_LIMIT

    def d(rel):
        return {k: (float(x) if math.isfinite(x) else None) for k, x in zip(PARAM_KEYS, np.asarray(rel, float))}

    after = np.asarray(rel_after, float)
    bad = ~(after <= IDENTIFY_LIMIT)
    return {
        "crb_over_range_before": d(rel_before), "crb_over_range_after": d(after),
        "weak_limit": WEAK_LIMIT, "limit": IDENTIFY_LIMIT,
        "not_determined": [k for k, b in zip(PARAM_KEYS, bad) if b],
        "weak": [k for k, x, b in zip(PARAM_KEYS, after, bad) if not b and x > WEAK_LIMIT],
    }


def check_identifiable(report: dict, vector, centre, radius, *, hint_prior: bool = True) -> None:
    """Refuse (`InputError`) a fit whose parameters the data do not determine
    (`identifiability_report`) or that is physically implausible: the message names the
    parameters and the motion to add. The posterior calls this through `fit_checked`."""
    keys = report["not_determined"]
    wrong = implausible(vector, centre, radius)
    if not keys and not wrong:
        return
    parts = []
    if keys:
        rel = report["crb_over_range_after"]
        worst = ", ".join(f"{k} ({'∞' if rel[k] is None else f'{rel[k]:.3g}'})" for k in keys)
        parts.append(f"the positions do not determine {worst} (Cramér–Rao sd over its plausible range, limit "
                     f"{report['limit']:g})")
    if wrong:
        parts.append("the fit ends at " + "; ".join(wrong))
    keys = keys or ["sf_x", "sf_y", "sf_z"]
    prior = "; or fit with the data sheet's prior (prior='datasheet', --prior datasheet)" if hint_prior else ""
    raise InputError(f"{'; '.join(parts)}: no calibration from these data. {_motion_hint(keys).capitalize()}{prior}")
