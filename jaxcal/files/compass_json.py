"""The compass JSON: writer and loader (issue 15). Keys are a contract and never renamed:

    {"format": "jaxcal.compass", "version": 1,
     "acc": {<calibration contract>}, "mag": {<calibration contract>},
     "mag_to_acc": {"rotation_deg": [rx, ry, rz], "matrix": [[...], [...], [...]]},
     "body": {"rotation_deg": [rx, ry, rz], "matrix": [[...], [...], [...]]},
     "dip_deg": 0.0, "field": 0.0, "nonlinear": null,
     "heading_sd_deg": {"rms": 0.0, "max": 0.0},
     "converged": true, "method": "lm", "n_positions": 0, "diagnostics": {}}

`acc` and `mag` are the calibration JSON objects of `jaxcal.files.io` (the joint fit's
SEMs), so each loads with `load_calibration` too. `mag_to_acc.matrix` is R(ω)·P, the
magnetometer's calibrated frame to the accelerometer's, including the 90° mounting P;
`mag_to_acc.rotation_deg` is the small rotation vector ω. `body.matrix` is R(β)·A, the
accelerometer's calibrated frame to the body frame (A the `--axes` mapping);
`body.rotation_deg` is β (its x component, about the forward axis, is not observable and 0).
Extra keys: `gravity`, `covariance` (the parameters' covariance, for the heading sd),
`body.heading_offset_deg`.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from ..core import compass as cm
from ..core import compass_problem as cp
from ..core import model
from ..errors import InputError
from .io import CALIBRATION_FORMAT, _finite_or_none, check_calibration, read_json

COMPASS_FORMAT = "jaxcal.compass"
COMPASS_VERSION = 1
COMPASS_KEYS = ("format", "version", "acc", "mag", "mag_to_acc", "body", "dip_deg", "field", "nonlinear",
                "heading_sd_deg", "converged", "method", "n_positions", "diagnostics")


def _clean(x):
    """JSON-safe: numpy scalars and arrays to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _finite_or_none(x)
    return x


def compass_record(*, acc, mag, mag_to_acc, body, dip_deg, field, nonlinear, heading_sd_deg, converged, method,
                   n_positions, diagnostics, **extra) -> dict:
    """The compass JSON object: the contract keys in order, then `extra`."""
    rec = {"format": COMPASS_FORMAT, "version": COMPASS_VERSION, "acc": acc, "mag": mag, "mag_to_acc": mag_to_acc,
           "body": body, "dip_deg": float(dip_deg), "field": float(field), "nonlinear": nonlinear,
           "heading_sd_deg": heading_sd_deg, "converged": bool(converged), "method": str(method),
           "n_positions": int(n_positions), "diagnostics": diagnostics}
    rec.update(extra)
    return _clean(rec)


def save_compass(path, rec) -> None:
    with open(path, "w") as f:
        json.dump(rec, f, indent=2, allow_nan=False)
        f.write("\n")


def _matrix(path, rec, key):
    try:
        M = np.asarray(rec[key]["matrix"], dtype=float)
        v = np.asarray(rec[key]["rotation_deg"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{path}: {key!r} must hold 'rotation_deg' [3 numbers] and 'matrix' [3 x 3 numbers]") from None
    if M.shape != (3, 3) or v.shape != (3,) or not (np.all(np.isfinite(M)) and np.all(np.isfinite(v))):
        raise InputError(f"{path}: {key!r} must hold 'rotation_deg' [3 finite numbers] and a 3 x 3 finite 'matrix'")
    if np.max(np.abs(M @ M.T - np.eye(3))) > 1e-6 or np.linalg.det(M) < 0:
        raise InputError(f"{path}: {key}.matrix is not a rotation")
    return M, np.radians(v)


def load_compass(path) -> dict:
    """Load a compass JSON and check its format, version and every contract key."""
    path = os.fspath(path)
    rec = read_json(path)
    if not isinstance(rec, dict):
        raise InputError(f"{path}: expected a JSON object")
    if rec.get("format") != COMPASS_FORMAT:
        hint = " (a single-sensor calibration: use heading --acc-cal/--mag-cal)" if rec.get("format") == CALIBRATION_FORMAT else ""
        raise InputError(f"{path}: format is {rec.get('format')!r}, expected {COMPASS_FORMAT!r}{hint}")
    if isinstance(rec.get("version"), bool) or rec.get("version") != COMPASS_VERSION:
        raise InputError(f"{path}: version {rec.get('version')!r} is not supported (this jaxcal reads version {COMPASS_VERSION})")
    missing = [k for k in COMPASS_KEYS if k not in rec]
    if missing:
        raise InputError(f"{path}: missing key(s) {', '.join(missing)}")
    for s in ("acc", "mag"):
        check_calibration(rec[s], f"{path}: {s}")
    _matrix(path, rec, "mag_to_acc")
    _matrix(path, rec, "body")
    for k in ("dip_deg", "field"):
        if isinstance(rec[k], bool) or not isinstance(rec[k], (int, float)) or not math.isfinite(rec[k]):
            raise InputError(f"{path}: {k} must be a finite number")
    return rec


def compass_from_record(rec, path="compass JSON"):
    """(Compass, θ, covariance or None, Layout) of a loaded compass record: the model to
    compute attitudes with, and what `compass_problem.heading_sd` needs."""
    acc, mag = model.from_dict(rec["acc"]["params"]), model.from_dict(rec["mag"]["params"])
    R_ma, w = _matrix(path, rec, "mag_to_acc")
    B, beta = _matrix(path, rec, "body")
    R_w = np.asarray(cm.rotation_matrix(w))
    R_b = np.asarray(cm.rotation_matrix(beta))
    P, A = np.round(R_w.T @ R_ma), np.round(R_b.T @ B)  # the 90° mappings, exact
    nl = rec.get("nonlinear") or {}
    body = rec["body"]
    offset = body.get("heading_offset_deg")
    c = cm.Compass(acc, mag, mag_rotation=w, body_rotation=beta, dip=math.radians(rec["dip_deg"]), field=rec["field"],
                   gravity=rec.get("gravity", rec["acc"]["reference"]),
                   heading_offset=math.radians(offset) if offset is not None else 0.0,
                   acc_cubic=nl.get("acc_cubic", (0.0, 0.0, 0.0)), mag_cubic=nl.get("mag_cubic", (0.0, 0.0, 0.0)),
                   acc_axes=A, mag_mount=P)
    cov = rec.get("covariance")
    if not cov:
        return c, None, None, None
    names = list(cov["names"])
    lay = cp.Layout(fit_sems="acc.alpha_yx" in names, fit_rotation="mag_to_acc.rx" in names,
                    fit_body="body.ry" in names,
                    fit_offset="heading_offset" in names, nonlinear="acc.c_x" in names)
    if lay.names() != names:
        raise InputError(f"{path}: covariance names do not match a compass layout")
    C = np.asarray(cov["matrix"], dtype=float)
    if C.shape != (len(names), len(names)) or not np.all(np.isfinite(C)):
        raise InputError(f"{path}: covariance.matrix must be {len(names)} x {len(names)} finite numbers")
    theta = np.asarray(cp.pack(c, np.zeros((0, 2)), lay))
    return c, theta, C, lay
