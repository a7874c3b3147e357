"""Segmentation whose noise multiplier is chosen by the calibration cost (IMU-TK's rule).

`jaxcal.device.segmentation` finds still intervals with thresholds of k × each axis's own
noise sd. Which k is right depends on the recording: a small k cuts the still intervals
short or splits them (and on a noisy rig finds too few), a large k lets settling and slow
motion into the averages. As in IMU-TK (Tedaldi, Pretto, Menegatti, ICRA 2014), each k
of a small set (`MULTIPLIERS`) is tried: segment, calibrate every sensor with a reference,
and keep the k whose calibration fits best. How much of an interval's unsettled ends to
trim depends on the recording the same way, so each k is tried with each trim bound of
`TRIMS` (None: untrimmed), and — when the recording has sensors that are not calibrated
(the gyro; the magnetometer without its reference) — each weight of those against the
calibrated ones (`AUX_FACTORS`: their thresholds at 1×, 3×, or those sensors unused: a
rocking that leaves the accelerometer's norm alone shows far above the gyro's noise); the
setting with the best fit is kept.

**Cost** of a calibration: the RMS of |ŷ| − reference over its m positions, taken per
degree of freedom (× √(m / (m − 9))) so that a k which finds fewer positions is not favoured
for having fewer residuals than parameters to fit, and divided by the reference (a
fraction). With both sensors, each sensor's cost is divided by its best over the settings
tried and the two are averaged. A setting qualifies when it gives at least `min_positions`
positions (default `MIN_POSITIONS` + 3: residuals with 3 degrees of freedom), at least
`KEEP` (80 %) of the most positions any setting found (a setting that loses positions loses
data, and the fewer residuals the more a small one is luck), and every calibration
converges and is not refused; ties go to the smaller k, the tighter trim, the stricter other sensors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import _config  # noqa: F401  (float64)
from ..core.conventions import MIN_POSITIONS, N_PARAMS
from ..device import segmentation as seg
from ..errors import InputError

#: The multipliers tried (IMU-TK tries 1..10 × the variance; these are sd multiples).
MULTIPLIERS = (1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0)
#: The trim bounds tried with each (`stillness.trim_settling`; None: untrimmed).
TRIMS = (4.5, 6.0, 9.0, None)
#: The thresholds of the sensors not calibrated against the others' (math.inf: unused).
AUX_FACTORS = (1.0, 3.0, math.inf)
#: A setting must find at least this fraction of the most positions any setting found.
KEEP = 0.8
#: Positions a multiplier must give to be compared.
MIN_CHOICE_POSITIONS = MIN_POSITIONS + 3
#: Every calibration of the search runs one compiled program of this many rows (or the
#: bucket above, for more positions), whatever each multiplier finds.
_ROWS = 64


@dataclasses.dataclass
class Candidate:
    multiplier: float
    trim: float | None
    aux_factor: float | None  # None: every sensor is calibrated
    positions: int
    cost: dict  # sensor → relative residual per degree of freedom (NaN where refused)
    refused: str | None  # why this multiplier does not qualify, else None
    score: float = math.nan


@dataclasses.dataclass
class Choice:
    """`segment`: the chosen pair's segmentation; `candidates` every pair tried."""

    segment: seg.SegmentResult
    multiplier: float
    trim: float | None
    aux_factor: float | None  # the sensors not calibrated: their factor (None: there are none)
    aux: tuple  # those sensors
    candidates: list


def residual_cost(cal) -> float:
    """|ŷ| − reference RMS per degree of freedom, as a fraction of the reference."""
    m = cal.n_positions
    return float(cal.rmse_after) * math.sqrt(m / (m - N_PARAMS)) / float(cal.reference)


def _cost(res: seg.SegmentResult, sensor: str, reference: float, input_units):
    from .calibration import calibrate

    xyz = np.array([[r[f"{sensor}_{a}"] for a in "xyz"] for r in res.rows])
    cal = calibrate(xyz, reference, warn=False, input_units=input_units, rows=max(_ROWS, len(xyz)))
    if not cal.converged:
        raise InputError(f"the {sensor} calibration did not converge ({cal.reason})")
    return residual_cost(cal)


def check_references(rec: seg.Recording, references: dict) -> dict:
    """{sensor: float > 0} for the sensors given; refuses one the recording lacks."""
    out = {}
    for s, ref in references.items():
        if ref is None:
            continue
        if s not in ("acc", "mag"):
            raise InputError(f"a reference is for acc or mag, not {s!r}")
        if s not in rec.sensors:
            raise InputError(f"{rec.path}: a {s} reference was given but the recording has no {s}_x,{s}_y,{s}_z "
                             f"columns (it has {', '.join(rec.sensors)})")
        try:
            ref = float(ref)
        except (TypeError, ValueError):
            raise InputError(f"the {s} reference must be a number, got {ref!r}") from None
        if not (math.isfinite(ref) and ref > 0):
            raise InputError(f"the {s} reference must be positive, got {ref}")
        out[s] = ref
    if not out:
        raise InputError("choosing the multiplier needs the reference magnitude of acc or mag "
                         "(--acc-reference 1000 for mg, --mag-reference the local field)")
    return out


def choose_multiplier(rec: seg.Recording, references: dict, *, window: int = 64, min_samples: int = 100,
                      multipliers=MULTIPLIERS, trims=TRIMS, min_positions: int = MIN_CHOICE_POSITIONS,
                      input_units: str | None = None) -> Choice:
    """Segment `rec` with every multiplier of `multipliers` and trim bound of `trims` and
    keep the pair whose calibration against `references` ({'acc': 1000.0, 'mag': field})
    fits best (see the module docstring). Refuses when no pair finds a still interval, or
    none gives `min_positions` positions that calibrate."""
    seg.check_window(window, min_samples)
    refs = check_references(rec, references)
    ks = sorted({float(k) for k in multipliers})
    if not ks or not all(math.isfinite(k) and k > 0 for k in ks):
        raise InputError(f"--multipliers must be positive numbers, got {', '.join(map(str, multipliers)) or 'none'}")
    tr = sorted({None if t is None else float(t) for t in trims}, key=lambda t: math.inf if t is None else t)
    if not tr or not all(t is None or (math.isfinite(t) and t > 0) for t in tr):
        raise InputError(f"trim bounds must be positive numbers or None, got {trims}")
    if min_positions < MIN_POSITIONS:
        raise InputError(f"min_positions must be at least {MIN_POSITIONS} (the nine-parameter model's)")
    prep = seg.prepare(rec, window)
    results, cands = {}, []
    aux = tuple(s for s in rec.sensors if s not in refs)
    gs = AUX_FACTORS if aux else (None,)
    for k, t, g in ((k, t, g) for k in ks for t in tr for g in gs):
        res = seg.segment_recording(prep, window=window, min_samples=min_samples, multiplier=k, trim=t,
                                    factors=None if g is None else {s: g for s in aux})
        results[k, t, g] = res
        cands.append(Candidate(k, t, g, len(res.rows), {s: math.nan for s in refs}, None))
    if not any(r.rows for r in results.values()):
        longest = max((max(r.rejected, default=0) for r in results.values()), default=0)
        raise InputError(f"{rec.path}: no still interval of at least --min-samples ({min_samples}) samples at any "
                         f"multiplier ({_list(ks)} × the noise sd; the longest: {longest} samples) in {len(rec)} "
                         f"samples; hold each position still longer, or lower --min-samples")
    most = max(c.positions for c in cands)
    seen = {}
    for c in cands:
        res = results[c.multiplier, c.trim, c.aux_factor]
        if len(res.rows) < min_positions:
            c.refused = f"{len(res.rows)} positions, fewer than {min_positions}"
            continue
        if len(res.rows) < KEEP * most:
            c.refused = f"{len(res.rows)} positions, fewer than {KEEP:.0%} of the {most} found"
            continue
        key = tuple(res.intervals)  # settings that find the same intervals share their calibrations
        if key not in seen:
            seen[key] = ({}, None)
            for s, ref in refs.items():
                try:
                    seen[key][0][s] = _cost(res, s, ref, input_units)
                except InputError as e:
                    seen[key] = (seen[key][0], f"{s}: {str(e).splitlines()[0]}")
                    break
        cost, c.refused = seen[key]
        c.cost.update(cost)
    ok = [c for c in cands if c.refused is None]
    if not ok:
        found = ", ".join(f"×{k:g}: {max(c.positions for c in cands if c.multiplier == k)}" for k in ks)
        reasons = sorted({c.refused.split(":")[0] if c.refused[0] in "am" else "too few positions" for c in cands})
        raise InputError(f"{rec.path}: no multiplier gives {min_positions} positions that calibrate (positions "
                         f"found, {found}; {', '.join(reasons)}); record more positions, each still for at "
                         f"least --min-samples ({min_samples}) samples")
    best = {s: min(c.cost[s] for c in ok) for s in refs}
    for c in ok:
        c.score = float(np.mean([c.cost[s] / best[s] for s in refs]))
    pick = min(ok, key=lambda c: (c.score, c.multiplier, math.inf if c.trim is None else c.trim,
                                  c.aux_factor or 0.0))
    return Choice(results[pick.multiplier, pick.trim, pick.aux_factor], pick.multiplier, pick.trim,
                  pick.aux_factor, aux, cands)


def _list(ks) -> str:
    return ", ".join(f"{k:g}" for k in ks)
