"""What a compass session says about its own set-up, before the joint fit: how the
magnetometer is mounted against the accelerometer (one of 24 proper 90° mappings), and which
rows are pointer runs when the file does not say. Host-side numpy on per-sensor calibrated
vectors (nothing here is compiled).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from ..errors import InputError
from ..files.io import run_labels as run_labels  # the run column's labels (a file convention)

#: A mapping fits when the dip seen at each position spreads by less than this (degrees)
#: before the small rotation is fitted (a 1° triad rotation spreads it by ≲ 1.5°).
MOUNT_LIMIT_DEG = 3.0
#: The best mapping must beat the second best by this factor in dip spread.
MOUNT_MARGIN = 3.0
#: Consecutive rows are one pointer run while their forward directions agree within this.
RUN_THRESHOLD_DEG = 5.0
#: A run needs at least this many rows and this span of roll (degrees) to say anything
#: about the body alignment.
MIN_RUN_ROWS = 3
MIN_RUN_ROLL_SPAN_DEG = 30.0


def axes_text(P) -> str:
    """The `--axes` text of a signed permutation: for rows X, Y, Z, the signed column axis."""
    P = np.asarray(P)
    out = []
    for row in P:
        j = int(np.argmax(np.abs(row)))
        out.append(("+" if row[j] > 0 else "-") + "XYZ"[j])
    return "".join(out)


def proper_mappings() -> list[np.ndarray]:
    """The 24 signed permutation matrices with determinant +1 (rotations by multiples of 90°)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            for i, (j, s) in enumerate(zip(perm, signs)):
                P[i, j] = s
            if np.linalg.det(P) > 0:
                out.append(P)
    return out


def dip_angles_deg(acc_p, mag_p, P=np.eye(3)):
    """Inclination seen at each row (degrees) with mapping acc = P · mag."""
    down = -acc_p / np.linalg.norm(acc_p, axis=1, keepdims=True)
    m = mag_p @ np.asarray(P).T
    m = m / np.linalg.norm(m, axis=1, keepdims=True)
    return np.degrees(np.arctan2(np.sum(down * m, axis=1), np.linalg.norm(np.cross(down, m), axis=1)))


def _spread(d):
    return float(np.std(d))


def detect_mounting(acc_p, mag_p) -> dict:
    """Try the 24 proper mappings of the magnetometer's axes onto the accelerometer's;
    return {"matrix", "axes", "spread_deg", "second_deg", "spreads"} of the one that makes
    the dip most constant. Raises `InputError` when none fits or two fit alike."""
    Ps = proper_mappings()
    spreads = np.array([_spread(dip_angles_deg(acc_p, mag_p, P)) for P in Ps])
    order = np.argsort(spreads)
    best, second = spreads[order[0]], spreads[order[1]]
    P = Ps[order[0]]
    if best > MOUNT_LIMIT_DEG:
        raise InputError(
            f"no axis mapping of the magnetometer makes the dip constant (best {axes_text(P)}: the dip spreads by "
            f"{best:.2g} deg, limit {MOUNT_LIMIT_DEG} deg): the field is disturbed, or the acc and mag columns "
            "were not read at the same attitudes")
    if second < MOUNT_MARGIN * best:
        raise InputError(
            f"the magnetometer mounting is ambiguous: {axes_text(P)} and {axes_text(Ps[order[1]])} fit alike "
            f"(dip spread {best:.2g} and {second:.2g} deg): add positions rotated about other axes, or give --mag-axes")
    return {"matrix": P, "axes": axes_text(P), "spread_deg": float(best), "second_deg": float(second),
            "spreads": {axes_text(Q): float(s) for Q, s in zip(Ps, spreads)}}


def check_mounting(acc_p, mag_p, P) -> dict:
    """The mounting check behind a given mapping: refuses when it does not make the dip
    constant and another mapping does (a silent mis-mounting), naming that one."""
    spread = _spread(dip_angles_deg(acc_p, mag_p, P))
    if spread <= MOUNT_LIMIT_DEG:
        return {"matrix": np.asarray(P), "axes": axes_text(P), "spread_deg": spread}
    try:
        found = detect_mounting(acc_p, mag_p)
    except InputError:
        raise InputError(
            f"the dip is not constant (it spreads by {spread:.2g} deg with the given mounting {axes_text(P)}) and "
            "no other mounting fits: the field is disturbed, or the acc and mag columns were not read at the "
            "same attitudes") from None
    raise InputError(
        f"the given mounting {axes_text(P)} does not make the dip constant (spread {spread:.2g} deg) but "
        f"{found['axes']} does ({found['spread_deg']:.2g} deg): the magnetometer is mounted differently; pass "
        "--mag-axes auto, or --mag-axes with that mapping applied")


def _direction(pitch_deg, heading_deg):
    p, h = np.radians(pitch_deg), np.radians(heading_deg)
    return np.stack([np.cos(p) * np.cos(h), np.cos(p) * np.sin(h), -np.sin(p)], axis=-1)


def detect_runs(pitch_deg, roll_deg, heading_deg, *, threshold_deg: float = RUN_THRESHOLD_DEG) -> np.ndarray:
    """Pointer runs among consecutive rows: a row joins the current run while its forward
    direction is within `threshold_deg` of the run's mean direction; groups of at least
    `MIN_RUN_ROWS` rows spanning `MIN_RUN_ROLL_SPAN_DEG` of roll are runs. Returns run
    indices (−1: not in a run)."""
    d = _direction(np.asarray(pitch_deg), np.asarray(heading_deg))
    roll = np.asarray(roll_deg)
    labels = np.full(len(d), -1, dtype=int)
    groups, cur = [], [0]
    cos_t = math.cos(math.radians(threshold_deg))
    for i in range(1, len(d)):
        mean = d[cur].sum(axis=0)
        mean /= np.linalg.norm(mean)
        if np.isfinite(d[i]).all() and d[i] @ mean >= cos_t:
            cur.append(i)
        else:
            groups.append(cur)
            cur = [i]
    groups.append(cur)
    k = 0
    for g in groups:
        if len(g) >= MIN_RUN_ROWS and _roll_span(roll[g]) >= MIN_RUN_ROLL_SPAN_DEG:
            labels[g] = k
            k += 1
    return labels


def run_misfit(pitch_deg, roll_deg, heading_deg, labels, sd_pitch, sd_heading) -> list[float]:
    """Per run, how far its forward direction strays from a pointer held fixed, in units of
    the noise (≈ 1 for a true run): the rms of the pitch and heading·cos(pitch) residuals
    (radians, over the per-row sds) after fitting each with a constant plus a sinusoid of
    the roll — the cone a misaligned body axis traces as the body rolls. Runs of fewer
    than 4 rows cannot be checked (0)."""
    p, r, h = np.radians(pitch_deg), np.radians(roll_deg), np.radians(heading_deg)
    out = []
    for k in range(int(np.max(labels)) + 1):
        i = np.flatnonzero(labels == k)
        if i.size < 4:
            out.append(0.0)
            continue
        X = np.column_stack([np.ones(i.size), np.cos(r[i]), np.sin(r[i])])
        h0 = circular_mean(h[i])
        y = np.column_stack([p[i] / sd_pitch[i],
                             np.angle(np.exp(1j * (h[i] - h0))) * math.cos(float(np.mean(p[i]))) / sd_heading[i]])
        chi2 = 0.0
        for col, sd in ((0, sd_pitch[i]), (1, sd_heading[i])):
            Xw = X / sd[:, None]
            coef, *_ = np.linalg.lstsq(Xw, y[:, col], rcond=None)
            chi2 += float(np.sum((y[:, col] - Xw @ coef) ** 2))
        out.append(math.sqrt(chi2 / max(2 * i.size - 6, 1)))
    return out


def _roll_span(roll_deg):
    """The span (degrees) of the smallest arc that holds all the roll angles."""
    r = np.sort(np.mod(roll_deg, 360.0))
    gaps = np.diff(np.concatenate([r, r[:1] + 360.0]))
    return 360.0 - float(gaps.max())


def circular_mean(rad, weights=None):
    """The mean direction of angles (radians)."""
    w = np.ones_like(rad) if weights is None else weights
    return float(np.arctan2(np.sum(w * np.sin(rad)), np.sum(w * np.cos(rad))))
