"""A compass calibration (`jaxcal.compass`) as a target sees it: both triads in the body
frame, and the measures of what a target's model cannot hold of it.

`jaxcal apply` (`jaxcal.core.compass.body_vectors`) gives, per row,

    a_b = B · cub_a(M_a (a − b_a)),   m_b = B · R · cub_m(M_m (m − b_m)),

B = `body.matrix`, R = `mag_to_acc.matrix`, cub(y) = y + c·y³/ref² per axis (`jaxcal compass
--nonlinear`, else the identity), and adds `body.heading_offset_deg` to the heading. The
vector targets (C, Fusion, JSON) write B·M_a and B·R·M_m and drop the cubic terms and the
offset (`compass_losses`); ArduPilot and PX4 drop more (`body_rotation_loss`, and the
shared measures of `_common`), and `combined_loss` applies what a target was given, as that
target applies it, to raw readings of the attitude grid and compares the heading with
`jaxcal apply`'s.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ...errors import InputError
from ._common import (
    ACC_UNITS,
    EXACT_TOLERANCE,
    MAG_UNITS,
    Compass,
    Sensor,
    heading_error_deg,
    inclination_of,
    rotation_angle_deg,
    vector_error,
)
from ._result import Loss


def inclination(cal: Compass, given: float | None) -> tuple[float, str]:
    """The inclination of a compass's heading figures: `given`, else its fitted dip, else
    what `inclination_of` falls back to."""
    if given is None and cal.dip_deg is not None:
        return cal.dip_deg, "the compass's dip"
    return inclination_of(cal.acc, given)


def triad_in(cal: Compass, which: str, units: str, target: str, raw_readings: bool = False) -> Sensor:
    """The compass's `which` ("acc" or "mag") calibration with output in `units`; one
    line naming the target when the calibration's own units are not known. Unless the
    target takes `raw_readings` (a formula applied to the sensor's own numbers), a
    calibration of counts is refused (`Sensor.require_physical_readings`)."""
    s = cal.acc if which == "acc" else cal.mag
    table = ACC_UNITS if which == "acc" else MAG_UNITS
    if s.units not in table:
        raise InputError(f"the compass's {'accelerometer' if which == 'acc' else 'magnetometer'} calibration is in "
                         f"{s.units!r}; {target} needs {', '.join(table)}")
    if not raw_readings:
        s.require_physical_readings(target)
    return dataclasses.replace(s.in_units(units), sensor=which)


def _uncubic(p: np.ndarray, c: np.ndarray) -> np.ndarray:
    """y with y + c·y³ = p, per component (|y| ≈ 1: vectors in units of the reference)."""
    y = p.copy()
    for _ in range(30):  # a contraction for |3 c y²| < 1; |c| is 1e-2 at most
        y = p - c * y**3
    return y


def cubics(cal: Compass) -> tuple[np.ndarray, np.ndarray]:
    """(c_acc, c_mag), zeros without `nonlinear`."""
    nl = cal.record.get("nonlinear") or {}
    c_acc = np.asarray(nl.get("acc_cubic") or (0.0, 0.0, 0.0), dtype=float)
    c_mag = np.asarray(nl.get("mag_cubic") or (0.0, 0.0, 0.0), dtype=float)
    if c_acc.shape != (3,) or c_mag.shape != (3,) or not (np.all(np.isfinite(c_acc)) and np.all(np.isfinite(c_mag))):
        raise InputError("the compass's nonlinear.acc_cubic / mag_cubic must be 3 finite numbers each")
    return c_acc, c_mag


def heading_offset(cal: Compass) -> float:
    """`body.heading_offset_deg` (degrees, 0 when absent)."""
    off = cal.record.get("body", {}).get("heading_offset_deg") if isinstance(cal.record.get("body"), dict) else None
    return float(off) if isinstance(off, (int, float)) and not isinstance(off, bool) and math.isfinite(off) else 0.0


def compass_losses(cal: Compass, inclination_deg: float | None) -> list:
    """The parts of a compass calibration that body-frame matrices and biases cannot hold:
    the per-axis cubic terms after the SEMs (`nonlinear`: y + c·y³/ref², `jaxcal compass
    --nonlinear`) and the heading offset (added to the heading, `body.heading_offset_deg`).
    Each as a `Loss`; the cubic terms with the heading error they cost over the attitude
    grid at the compass's dip (else `inclination_deg`, else 65°)."""
    losses = []
    c_acc, c_mag = cubics(cal)
    largest = float(max(np.max(np.abs(c_acc)), np.max(np.abs(c_mag))))
    if largest > EXACT_TOLERANCE:
        inc, source = inclination(cal, inclination_deg)
        b, r = cal.body, cal.mag_to_acc

        # true body vectors -> the sensor frames -> the SEM outputs without the cubic -> body again
        def acc_fw(v):
            return _uncubic(v @ b, c_acc) @ b.T

        def mag_fw(v):
            return _uncubic(v @ b @ r, c_mag) @ (b @ r).T

        worst = heading_error_deg(mag_fw, inc, acc_error=acc_fw)
        tilt, _ = vector_error(acc_fw)
        which, k = ("acc", c_acc) if np.max(np.abs(c_acc)) >= np.max(np.abs(c_mag)) else ("mag", c_mag)
        i = int(np.argmax(np.abs(k)))
        losses.append(Loss("cubic", largest, "",
                           f"the cubic terms y + c*y^3/ref^2 are not written: largest {which} c_{'xyz'[i]} = "
                           f"{k[i]:.3g} ({abs(k[i]) * 100:.3g} % of the reference at full scale); worst-case tilt "
                           f"error {tilt:.4f} deg, heading up to {worst:.4f} deg (inclination {inc:g} deg, {source})"))
    off = heading_offset(cal)
    if abs(off) > 0:
        losses.append(Loss("heading_offset", abs(off), "deg",
                           f"the compass's heading offset {off:+.4f} deg is added to the heading, not held by "
                           f"the vectors: add it to the heading the firmware computes"))
    return losses


def body_rotation_loss(cal: Compass, inclination_deg, target: str, hint: str = "") -> list:
    """A target that applies the accelerometer's correction in the accelerometer's own frame
    drops B: its vector is Bᵀ times the body-frame one. The angle, the tilt error and the
    heading it costs, as a `Loss` (none when B is the identity)."""
    angle = rotation_angle_deg(cal.body)
    if angle <= math.degrees(EXACT_TOLERANCE):
        return []
    inc, source = inclination_of(cal.acc, inclination_deg)
    tilt, _ = vector_error(cal.body.T)
    worst = heading_error_deg(np.eye(3), inc, acc_error=cal.body.T)
    return [Loss("body_rotation", angle, "deg",
                 f"{target} corrects the accelerometer in its own frame: the rotation to the body frame "
                 f"(body.matrix), {angle:.4f} deg, is dropped; worst-case tilt error {tilt:.4f} deg, heading up to "
                 f"{worst:.4f} deg (inclination {inc:g} deg, {source}){hint}")]


def _raw(cal: Compass, v: np.ndarray, which: str) -> np.ndarray:
    """Raw readings (calibration units) whose body-frame vectors are `v` (n, 3; |v| = 1
    meaning the gravity / field magnitude): `jaxcal apply`'s model inverted."""
    c_acc, c_mag = cubics(cal)
    if which == "acc":
        s, frame, c = cal.acc, cal.body, c_acc
        size = float(cal.record.get("gravity") or s.reference)
    else:
        s, frame, c = cal.mag, cal.body @ cal.mag_to_acc, c_mag
        size = float(cal.record.get("field") or s.reference)
    y = size * _uncubic(v @ frame, c)  # the SEM's output
    return y @ np.linalg.inv(s.matrix).T + s.bias


def combined_loss(cal: Compass, fw_acc, fw_mag, inclination_deg, target: str) -> Loss:
    """Everything a target drops at once: `fw_acc`, `fw_mag` map raw readings (n, 3, in the
    calibration's units) to the body-frame vectors the target computes from the exported
    parameters (same units); the heading from those is compared with `jaxcal apply`'s (its
    vectors' heading plus the heading offset) over the attitude grid of `heading_error_deg`."""
    inc, source = inclination_of(cal.acc, inclination_deg)
    off = heading_offset(cal)
    g = float(cal.record.get("gravity") or cal.acc.reference)
    f = float(cal.record.get("field") or cal.mag.reference)

    def acc_err(v):
        return fw_acc(_raw(cal, v, "acc")) / g

    def mag_err(v):
        return fw_mag(_raw(cal, v, "mag")) / f

    worst = heading_error_deg(mag_err, inc, acc_error=acc_err, offset_deg=off)
    tilt, _ = vector_error(acc_err)
    with_offset = f", its heading offset {off:+.4f} deg included" if off else ""
    return Loss("heading", worst, "deg",
                f"all of it together: the heading {target} computes from these parameters is off jaxcal apply's "
                f"by up to {worst:.4f} deg{with_offset} (tilt up to {tilt:.4f} deg; attitudes within 60 deg of "
                f"level, inclination {inc:g} deg, {source})")
