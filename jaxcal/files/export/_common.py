"""What every export target shares: loading a calibration (sensor or compass) as numbers,
units and their conversions, and the measures of what a target cannot represent.

A sensor calibration is y_p = M (y_m − b) with M = T · SF lower-triangular
(`jaxcal.core.model.matrix`); the numbers here come from `jaxcal.core.model` so that an
export and `jaxcal apply` use one model (imported when a calibration is loaded, so that
importing this package — the CLI's `--format` choices — loads no JAX).
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from ...errors import InputError
from .. import io

COMPASS_FORMAT = "jaxcal.compass"
COMPASS_VERSION = 1
#: The keys of the compass contract (issue 15) that an export reads.
COMPASS_KEYS = ("format", "version", "acc", "mag", "mag_to_acc", "body")

#: Standard gravity (m/s²), the g of ArduPilot's GRAVITY_MSS (AP_Math/definitions.h) and of
#: PX4's CONSTANTS_ONE_G (lib/geo): a calibration to |y| = 1000 mg is 9.80665 m/s² there.
STANDARD_G = 9.80665

#: Units of each sensor: the factor to the target's base unit (m/s² or gauss) per unit.
ACC_UNITS = {"mg": STANDARD_G / 1000.0, "g": STANDARD_G, "m/s^2": 1.0, "m/s2": 1.0}
MAG_UNITS = {"mG": 1e-3, "mGauss": 1e-3, "G": 1.0, "gauss": 1.0, "uT": 1e-2, "nT": 1e-5, "T": 1e4}
UNITS = {**{u: "acc" for u in ACC_UNITS}, **{u: "mag" for u in MAG_UNITS}}
#: The inclination at which a dropped rotation's heading error is reported when neither the
#: calibration nor the caller gives one (about that of central Europe, the bundled data's).
DEFAULT_INCLINATION_DEG = 65.0


@dataclasses.dataclass(frozen=True)
class Sensor:
    """One triad's calibration: y_p = `matrix` · (y_m − `bias`), in `units`."""

    sensor: str | None
    units: str | None
    matrix: np.ndarray
    bias: np.ndarray
    reference: float
    record: dict

    @property
    def params(self):
        """The record's `jaxcal.core.model.Params`."""
        from ...core import model

        return model.from_dict(self.record["params"])

    @property
    def input_units(self) -> str | None:
        """'counts' when the calibration maps raw counts to `units` (`--input-units counts`)."""
        return self.record.get("input_units")

    def in_units(self, units: str) -> Sensor:
        """The same calibration with output (and readings) in `units`: M is dimensionless, so
        the bias and the reference scale; for a calibration of counts the readings stay in
        counts (so does the bias) and M, which converts them, scales instead."""
        k = factor(self.units, units)
        if self.input_units:
            return dataclasses.replace(self, units=units, matrix=self.matrix * k, reference=self.reference * k)
        return dataclasses.replace(self, units=units, bias=self.bias * k, reference=self.reference * k)

    def require_physical_readings(self, target: str) -> None:
        """Refuse a calibration of counts for a target whose driver corrects readings that are
        already in physical units (its offsets would be counts written as m/s^2 or gauss)."""
        if self.input_units:
            raise InputError(f"this {self.sensor or ''} calibration maps raw {self.input_units} to {self.units} "
                             f"(input_units: {self.input_units}); {target} corrects readings its driver has already "
                             f"scaled to physical units, so its offsets would be {self.input_units} taken as "
                             f"{self.units}. Export --format c, fusion or json (they take raw readings), or calibrate "
                             "readings in physical units for it")


@dataclasses.dataclass(frozen=True)
class Compass:
    """A compass calibration (issue 15): v_acc = `mag_to_acc` · v_mag (calibrated frames),
    v_body = `body` · v_acc."""

    acc: Sensor
    mag: Sensor
    mag_to_acc: np.ndarray
    body: np.ndarray
    dip_deg: float | None
    record: dict


def factor(from_units: str | None, to_units: str) -> float:
    """Multiply a value in `from_units` by this to get `to_units` (same sensor)."""
    if from_units == to_units:
        return 1.0
    for table in (ACC_UNITS, MAG_UNITS):
        if from_units in table and to_units in table:
            return table[from_units] / table[to_units]
    raise InputError(f"cannot convert {from_units!r} to {to_units!r}")


def _sensor(rec: dict, where: str) -> Sensor:
    from ...core import (
        model,  # JAX: loaded when a calibration is, not when the CLI starts
    )

    params = model.from_dict(rec["params"])
    return Sensor(sensor=rec.get("sensor"), units=rec.get("units"), matrix=np.asarray(model.matrix(params)),
                  bias=np.asarray(params.bias), reference=float(rec["reference"]), record=rec)


def _rotation(obj, where: str) -> np.ndarray:
    try:
        r = np.asarray(obj["matrix"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: expected an object with a 3 x 3 'matrix'") from None
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise InputError(f"{where}: 'matrix' must be 3 x 3 finite numbers")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise InputError(f"{where}: 'matrix' is not a rotation (RᵀR ≠ I or det < 0)")
    return r


def load(path) -> Sensor | Compass:
    """Load a sensor calibration (`jaxcal.calibration`) or a compass calibration
    (`jaxcal.compass`). Anything else — a posterior summary, a batch results CSV, a
    positions file — is an `InputError` saying what was given and what is expected."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(2048).lstrip()
    if not head.startswith(b"{"):
        first = head.split(b"\n", 1)[0].decode("utf-8", "replace")
        what = "a batch results CSV" if first.startswith("unit,") else "a CSV or other non-JSON file"
        raise InputError(f"{path}: {what}, not a calibration; pass a calibration JSON "
                         f"(jaxcal calibrate --json, or one file of jaxcal batch --json-dir)")
    rec = io.read_json(path)
    fmt = rec.get("format") if isinstance(rec, dict) else None
    if fmt == io.CALIBRATION_FORMAT:
        return _sensor(io.check_calibration(rec, path), path)
    if fmt == COMPASS_FORMAT:
        return _compass(rec, path)
    if fmt == "jaxcal.posterior":
        raise InputError(f"{path}: a posterior summary (jaxcal.posterior), not a calibration; export the "
                         f"calibration JSON of jaxcal calibrate --json")
    raise InputError(f"{path}: format is {fmt!r}; expected {io.CALIBRATION_FORMAT!r} or {COMPASS_FORMAT!r}")


def _compass(rec: dict, path: str) -> Compass:
    if isinstance(rec.get("version"), bool) or rec.get("version") != COMPASS_VERSION:
        raise InputError(f"{path}: compass version {rec.get('version')!r} is not supported (this jaxcal reads {COMPASS_VERSION})")
    missing = [k for k in COMPASS_KEYS if k not in rec]
    if missing:
        raise InputError(f"{path}: missing key(s) {', '.join(missing)}")
    for s in ("acc", "mag"):
        io.check_calibration(rec[s], f"{path}: {s}")
    acc, mag = _sensor(rec["acc"], path), _sensor(rec["mag"], path)
    acc = dataclasses.replace(acc, sensor=acc.sensor or "acc")
    mag = dataclasses.replace(mag, sensor=mag.sensor or "mag")
    dip = rec.get("dip_deg")
    return Compass(acc=acc, mag=mag, mag_to_acc=_rotation(rec["mag_to_acc"], f"{path}: mag_to_acc"),
                   body=_rotation(rec["body"], f"{path}: body"),
                   dip_deg=float(dip) if isinstance(dip, (int, float)) and not isinstance(dip, bool) else None,
                   record=rec)


def resolve(cal: Sensor, units: str | None = None, sensor: str | None = None, *, need_units: bool) -> Sensor:
    """The calibration with its sensor and units known: `units`/`sensor` override the JSON
    (a calibration of an x,y,z file has neither). A target that needs physical units refuses
    unknown ones with a message naming `--units`."""
    if units is not None and units not in UNITS:
        raise InputError(f"unknown units {units!r}; choose one of {', '.join(UNITS)}")
    if units is not None and cal.units is not None and units != cal.units:
        # --units names the units of a calibration that has none; relabelling would be wrong
        raise InputError(f"the calibration is in {cal.units}; --units declares the units of a calibration "
                         f"whose JSON has none (an x,y,z file) and cannot change them")
    u = units or cal.units
    s = sensor or cal.sensor or UNITS.get(u)
    if u is not None and u in UNITS and s is not None and UNITS[u] != s:
        raise InputError(f"units {u!r} are {UNITS[u]} units but the calibration is of the {s}")
    if need_units and (u not in UNITS or s is None):
        raise InputError(f"the calibration's units are {u!r} (unknown); pass --units "
                         f"(mg, g or m/s^2 for an accelerometer; mG, gauss, uT or nT for a magnetometer)")
    return dataclasses.replace(cal, units=u, sensor=s)


# --- what a target drops -------------------------------------------------------------------

def polar(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M = R · P with R a rotation and P symmetric positive definite (the polar
    decomposition, from the SVD M = U S Vᵀ: R = U Vᵀ, P = V S Vᵀ)."""
    u, s, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0:  # M with a negative determinant is no SEM; keep R proper anyway
        raise InputError("the calibration matrix has a negative determinant; it is not a sensor error model")
    p = vt.T @ np.diag(s) @ vt
    return r, (p + p.T) / 2


def rotation_angle_deg(r: np.ndarray) -> float:
    """The angle of rotation R, from |R − I|_F = 2√2 sin(θ/2): unlike acos((tr R − 1)/2) it
    keeps its precision for the small angles that matter here."""
    return math.degrees(2.0 * math.asin(min(1.0, float(np.linalg.norm(r - np.eye(3))) / (2.0 * math.sqrt(2.0)))))


def _attitudes(step_deg=15.0, max_tilt_deg=60.0):
    """Body-to-NED direction cosine matrices (ZYX yaw, pitch, roll) on a grid."""
    yaw = np.radians(np.arange(0.0, 360.0, step_deg))
    tilt = np.radians(np.arange(-max_tilt_deg, max_tilt_deg + 1e-9, step_deg))
    y, p, r = np.meshgrid(yaw, tilt, tilt, indexing="ij")
    y, p, r = y.ravel(), p.ravel(), r.ravel()
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    c = np.empty((y.size, 3, 3))
    c[:, 0] = np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    c[:, 1] = np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    c[:, 2] = np.stack([-sp, cp * sr, cp * cr], -1)
    return c


def _heading(f_b, m_b):
    """Heading of the body x axis from specific force and field (the convention-free form of
    `jaxcal.apps.heading`: down = −f/|f|, east = down × m, north = east × down)."""
    down = -f_b / np.linalg.norm(f_b, axis=-1, keepdims=True)
    east = np.cross(down, m_b)
    east /= np.linalg.norm(east, axis=-1, keepdims=True)
    north = np.cross(east, down)
    return np.degrees(np.arctan2(east[..., 0], north[..., 0]))


def _wrap180(d):
    return (d + 180.0) % 360.0 - 180.0


def _map(err, v):
    """`err` · v for a matrix, `err(v)` for a function (an error that is not linear)."""
    return err(v) if callable(err) else v @ np.asarray(err).T


def heading_error_deg(mag_error, inclination_deg: float, acc_error=None, offset_deg: float = 0.0) -> float:
    """Worst-case heading error over a grid of attitudes (yaw every 15°, pitch and roll
    −60…60° every 15°) at the given inclination, when the firmware's magnetometer vector is
    `mag_error` · the true one (and its accelerometer's `acc_error` · the true one). Either
    may instead be a function of the true body vectors (n, 3), given with unit length (|y|
    = the reference), that returns the firmware's. `offset_deg` is added to the true
    heading (a compass's heading offset, which `jaxcal apply` adds and a firmware does not)."""
    c = _attitudes()
    inc = math.radians(inclination_deg)
    m_n = np.array([math.cos(inc), 0.0, math.sin(inc)])
    m_b = np.einsum("kji,j->ki", c, m_n)  # Cᵀ m_n
    f_b = np.einsum("kji,j->ki", c, np.array([0.0, 0.0, -1.0]))
    f_fw = f_b if acc_error is None else _map(acc_error, f_b)
    err = _wrap180(_heading(f_fw, _map(mag_error, m_b)) - _heading(f_b, m_b) - offset_deg)
    return float(np.max(np.abs(err)))


def vector_error(err, n: int = 2000) -> tuple[float, float]:
    """Worst-case angle (degrees) between `err` · v and v, and worst relative change of
    |v|, over `n` directions spread evenly on the sphere (a Fibonacci lattice): the tilt
    error of an accelerometer whose firmware applies `err` · (true calibrated vector).
    `err` may be a function of the unit vectors (|v| = the reference), as in
    `heading_error_deg`."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * k
    v = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], -1)
    w = _map(err, v)
    nw = np.linalg.norm(w, axis=-1)
    ang = np.degrees(np.arccos(np.clip(np.sum(v * w, -1) / nw, -1.0, 1.0)))
    return float(ang.max()), float(np.max(np.abs(nw - 1.0)))


def inclination_of(cal: Sensor, given) -> tuple[float, str]:
    """The inclination for the heading-error figure and where it came from. `given` is
    degrees, None, or an already resolved (degrees, source) pair (a compass's dip)."""
    if isinstance(given, tuple):
        return given
    if given is not None:
        return float(given), "given"
    v = cal.record.get("inclination_deg")
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return float(v), "calibration"
    return DEFAULT_INCLINATION_DEG, "assumed; pass --inclination"


# The two ways a firmware's model falls short of T · SF, measured once for every target.
#: Below this a dropped rotation or cross-axis term is rounding, not a loss (float32 targets).
EXACT_TOLERANCE = 1e-9


def symmetric_part(cal: Sensor, inclination, to_body=None, name="T·SF"):
    """A firmware that applies a symmetric matrix S (ArduPilot's DIA/ODI, PX4's
    SCALE/ODIAG) gets S = P of the polar factorisation M = R P: S (y_m − b) = Rᵀ y_p, the
    calibrated vector turned by R's angle. With `to_body` (G, a rotation: a compass's
    body · mag_to_acc) the correction wanted is G M = (G R) P, the same S, and the rotation
    dropped is G R (`name` says which matrix). Returns (S, losses)."""
    from ._result import Loss

    r, p = polar(cal.matrix)
    if to_body is not None:
        r = to_body @ r
    angle = rotation_angle_deg(r)
    losses = []
    if angle > math.degrees(EXACT_TOLERANCE):
        if cal.sensor == "mag":
            inc, source = inclination_of(cal, inclination)
            worst = heading_error_deg(r.T, inc)
            losses.append(Loss("rotation", angle, "deg",
                               f"a symmetric matrix drops the rotation of {name}'s polar factor, {angle:.4f} deg, "
                               f"worth up to {worst:.4f} deg of heading (attitudes within 60 deg of level, "
                               f"inclination {inc:g} deg, {source})"))
        else:
            tilt, _ = vector_error(r.T)
            losses.append(Loss("rotation", angle, "deg",
                               f"a symmetric matrix drops the rotation of {name}'s polar factor, {angle:.4f} deg "
                               f"(worst-case tilt error {tilt:.4f} deg)"))
    return p, losses


def diagonal_part(cal: Sensor, inclination, to_body=None):
    """A firmware with per-axis scale factors only (ArduPilot's and PX4's accelerometer)
    gets D = diag(M) = SF: exact on x, and D (y_m − b) = D M⁻¹ y_p. Returns (D, losses)
    with the largest cross-axis term, the worst-case tilt (vector angle) error and the
    heading error it costs at the inclination — in the body frame of rotation `to_body`
    (G: the error G D M⁻¹ Gᵀ) when the sensor's frame is not the body's."""
    from ._result import Loss

    m = cal.matrix
    d = np.diag(m).copy()
    cross = np.abs(m / d[:, None])
    np.fill_diagonal(cross, 0.0)
    largest = float(cross.max())
    losses = []
    if largest > EXACT_TOLERANCE:
        err = np.diag(d) @ np.linalg.inv(m)
        if to_body is not None:
            err = to_body @ err @ to_body.T
        tilt, norm = vector_error(err)
        i, j = np.unravel_index(np.argmax(cross), cross.shape)
        text = (f"no cross-axis terms: drops {'xyz'[i]}<-{'xyz'[j]} = {largest:.3g} ({math.degrees(largest):.4f} deg) "
                f"and smaller; worst-case tilt error {tilt:.4f} deg, |vector| off by up to {norm:.2e}")
        inc, source = inclination_of(cal, inclination)
        if cal.sensor == "mag":
            worst = heading_error_deg(err, inc)
        else:  # a tilt error moves a tilt-compensated heading too, by up to ≈ tilt · tan(inclination)
            worst = heading_error_deg(np.eye(3), inc, acc_error=err)
        text += f", heading up to {worst:.4f} deg (inclination {inc:g} deg, {source})"
        losses.append(Loss("cross_axis", largest, "", text))
    return d, losses
