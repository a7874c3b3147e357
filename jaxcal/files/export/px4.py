"""PX4: a QGroundControl parameter file (tab-separated `vehicle component NAME VALUE TYPE`).

Magnetometer — `calibration::Magnetometer::Correct` (src/lib/sensor_calibration/
Magnetometer.hpp) returns `_rotation * (_scale * ((data + _power * _power_compensation) -
_offset))`; `ParametersUpdate` (Magnetometer.cpp) fills `_offset` from `CAL_MAGn_{X,Y,Z}OFF`
and the symmetric `_scale` from `CAL_MAGn_{X,Y,Z}SCALE` (diagonal) and
`CAL_MAGn_{X,Y,Z}ODIAG` (xy, xz, yz) — names built by `GetCalibrationParamsVector3f`
(Utilities.cpp) as `CAL_%s%u_%c%s`. Units: gauss. The offset is **subtracted**
(XOFF = b). The matrix is symmetric: it gets P of M = R P, and the rotation R is dropped
(reported as its angle and the heading it costs).

Accelerometer — `calibration::Accelerometer::Correct` (Accelerometer.hpp) returns
`_rotation * (data - _thermal_offset - _offset).emult(_scale)` with `CAL_ACCn_{X,Y,Z}OFF`
and `CAL_ACCn_{X,Y,Z}SCALE`, in m/s²: offset subtracted (= b), per-axis scale only (SF; T is
dropped, reported). mg → m/s² with g = 9.80665 (PX4's CONSTANTS_ONE_G).

Instances are PX4's calibration slots 0–3; a slot applies to the sensor whose device id is
in `CAL_MAGn_ID` / `CAL_ACCn_ID`, which this file leaves to the vehicle.

Loading — `set_offset`, `set_scale`, `set_offdiagonal` (src/lib/sensor/calibration/
Magnetometer.cpp, Accelerometer.cpp; src/lib/sensor_calibration/ before) take a parameter
vector (the X, Y, Z of one name) only when it differs from the one in use by more than 0.01
(`longerThan(0.01f)`, PX4 pull request 16920; 0.005 for newer magnetometer offsets), and the
newest `Magnetometer::ParametersLoad` stops at the first vector not taken (`set_offset(...) &&
set_scale(...) && set_offdiagonal(...)`). After a reboot the values in use are offset 0,
scale 1, off-diagonal 0: a calibration within 0.01 of those is not applied. The export
reports what that can cost (worst case over those versions) as a loss.

A compass calibration gives both sensors (CAL_MAGn_* and CAL_ACCn_*, one slot number) in the
compass JSON's body frame, written for `_rotation` = identity (CAL_MAGn_ROT 0 for an external
magnetometer, SENS_BOARD_ROT 0 and SENS_BOARD_{X,Y,Z}_OFF 0): the magnetometer's symmetric
matrix gets P of N = B · R · T·SF = U P and drops U; the accelerometer drops B and T. PX4's
custom Euler rotation of an external magnetometer (CAL_MAGn_ROT = 100 with CAL_MAGn_ROLL/
PITCH/YAW in v1.14-v1.15, SENS_MAGn_* in src/lib/sensor/configuration/ after; `_rotation =
Dcmf(GetSensorLevelAdjustment()) * Dcmf(euler)`, applied after the scale) could carry U
exactly, and the level adjustment SENS_BOARD_{X,Y,Z}_OFF (an Euler rotation of every sensor)
B; neither is written (docs/export.md says why).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._common import (
    STANDARD_G,
    Compass,
    Sensor,
    diagonal_part,
    factor,
    heading_error_deg,
    inclination_of,
    resolve,
    symmetric_part,
    vector_error,
)
from ._compass import (
    body_rotation_loss,
    combined_loss,
    compass_losses,
    inclination,
    triad_in,
)
from ._result import Export, Loss

NAME = "px4"
DESCRIPTION = "PX4 parameters (QGroundControl .params file)"
INSTANCES = (0, 1, 2, 3)
MAV_PARAM_TYPE_REAL32 = 9
#: PX4 takes a calibration parameter vector only when it moves by more than this (norm).
LOAD_THRESHOLD = 0.01


def names(sensor: str, instance: int) -> dict:
    s = "MAG" if sensor == "mag" else "ACC"
    out = {"off": [f"CAL_{s}{instance}_{a}OFF" for a in "XYZ"], "scale": [f"CAL_{s}{instance}_{a}SCALE" for a in "XYZ"]}
    if sensor == "mag":
        out["odiag"] = [f"CAL_{s}{instance}_{a}ODIAG" for a in "XYZ"]
    return out


MAG_NOTE = ("CAL_MAG_*OFF in gauss, subtracted (= bias); scale matrix [[XSCALE, XODIAG, YODIAG], "
            "[XODIAG, YSCALE, ZODIAG], [YODIAG, ZODIAG, ZSCALE]]")
ACC_NOTE = f"CAL_ACC_*OFF in m/s^2 (g = {STANDARD_G}), subtracted (= bias); then *SCALE per axis"


def _put(values: dict, nm: dict, off, s) -> None:
    """Offsets and the symmetric matrix `s` (magnetometer) or per-axis scales `s` (accelerometer)."""
    values.update(zip(nm["off"], off))
    if "odiag" in nm:
        values.update(zip(nm["scale"], np.diag(s)))
        values.update(zip(nm["odiag"], (s[0, 1], s[0, 2], s[1, 2])))
    else:
        values.update(zip(nm["scale"], s))


def export(cal, *, instance: int, inclination=None) -> Export:
    if isinstance(cal, Compass):
        return _export_compass(cal, instance, inclination)
    cal = resolve(cal, need_units=True)
    cal.require_physical_readings("PX4")
    values = {}
    nm = names(cal.sensor, instance)
    if cal.sensor == "mag":
        cal = cal.in_units("gauss")
        s, losses = symmetric_part(cal, inclination)
        notes = [MAG_NOTE]
    else:
        cal = cal.in_units("m/s^2")
        s, losses = diagonal_part(cal, inclination)
        notes = [ACC_NOTE]
    _put(values, nm, cal.bias, s)
    losses = list(losses) + load_losses(cal, values, nm, inclination)
    return _result(f"{cal.sensor} calibration, PX4 calibration slot {instance}", notes, losses, values)


def _export_compass(cal: Compass, instance: int, given) -> Export:
    acc, mag = triad_in(cal, "acc", "m/s^2", "PX4"), triad_in(cal, "mag", "gauss", "PX4")
    inc = inclination(cal, given)
    mn, an = names("mag", instance), names("acc", instance)
    values = {}
    s, losses = symmetric_part(mag, inc, to_body=cal.body @ cal.mag_to_acc, name="body·mag_to_acc·T·SF")
    _put(values, mn, mag.bias, s)
    d, lost = diagonal_part(acc, inc, to_body=cal.body)
    _put(values, an, acc.bias, d)
    losses += body_rotation_loss(cal, inc, "PX4") + lost
    losses += [dataclasses.replace(l, text=f"{which}: {l.text}") for which, s_, nm in
               (("magnetometer", mag, mn), ("accelerometer", acc, an)) for l in load_losses(s_, values, nm, inc)]
    losses += compass_losses(cal, given)
    if losses:
        fw, _ = loaded(values, mn)
        fw, _ = loaded(fw, an)
        k_m, k_a = factor(cal.mag.units, "gauss"), factor(cal.acc.units, "m/s^2")
        losses.append(combined_loss(cal, lambda raw: correct(fw, an, raw * k_a) / k_a,
                                    lambda raw: correct(fw, mn, raw * k_m) / k_m, inc, "PX4"))
    notes = [MAG_NOTE, ACC_NOTE, ("both sensors in the compass's body frame, written for PX4's rotation none: "
             "CAL_MAGn_ROT 0 (an external magnetometer), SENS_BOARD_ROT 0, SENS_BOARD_X/Y/Z_OFF 0")]
    return _result(f"compass calibration (both sensors, body frame), PX4 calibration slot {instance}", notes, losses,
                   values)


def _result(what, notes, losses, values) -> Export:
    lines = ["# Onboard parameters for Vehicle 1", "#", f"# jaxcal export: {what}"]
    lines += [f"# {n}" for n in notes]
    lines += [f"# DROPPED: {l.text}" for l in losses] or ["# exact: PX4 applies this calibration as fitted"]
    lines += ["#", "# Vehicle-Id Component-Id Name Value Type"]
    lines += [f"1\t1\t{k}\t{float(v):.9g}\t{MAV_PARAM_TYPE_REAL32}" for k, v in values.items()]
    return Export(NAME, "\n".join(lines) + "\n", {k: float(v) for k, v in values.items()}, tuple(losses), tuple(notes))


def correct(values: dict, nm: dict, raw):
    """`Correct` with these values and `_rotation` = identity: S (raw − off), S the
    symmetric matrix (magnetometer) or diag(scales) (accelerometer)."""
    off = np.array([values[n] for n in nm["off"]])
    d = [values[n] for n in nm["scale"]]
    if "odiag" in nm:
        xy, xz, yz = (values[n] for n in nm["odiag"])
        s = np.array([[d[0], xy, xz], [xy, d[1], yz], [xz, yz, d[2]]])
    else:
        s = np.diag(d)
    return (np.asarray(raw, dtype=float) - off) @ s.T


def loaded(values: dict, nm: dict, threshold: float = LOAD_THRESHOLD) -> tuple[dict, list[str]]:
    """The values PX4 applies after a reboot in the worst case of the loaders above: a
    vector within `threshold` of its boot value (offset 0, scale 1, off-diagonal 0) keeps the
    boot value, and once the scale is not taken the off-diagonals are not either. Returns
    those values and the names of the vectors not taken (OFF, SCALE, ODIAG)."""
    boot = {"off": 0.0, "scale": 1.0, "odiag": 0.0}
    out, skipped = dict(values), []
    for key in ("off", "scale", "odiag"):
        if key not in nm:
            continue
        v = np.array([values[n] for n in nm[key]])
        dev = float(np.linalg.norm(v - boot[key]))
        if 0.0 < dev <= threshold or (key == "odiag" and "SCALE" in skipped and dev > 0.0):
            skipped.append(key.upper())
            out.update({n: boot[key] for n in nm[key]})
    return out, skipped


def load_losses(cal: Sensor, values: dict, nm: dict, inclination) -> list:
    """What PX4's load threshold can drop from this export, as a `Loss` (empty when every
    vector moves far enough from its boot value to be taken)."""
    fw, skipped = loaded(values, nm)
    if not skipped:
        return []
    m_inv, ref = np.linalg.inv(cal.matrix), cal.reference

    def firmware(v):  # true calibrated vectors (|v| = 1: the reference) -> what PX4 gives
        return correct(fw, nm, (ref * v) @ m_inv.T + cal.bias) / ref

    devs = {"OFF": (nm["off"], 0.0), "SCALE": (nm["scale"], 1.0), "ODIAG": (nm.get("odiag"), 0.0)}
    unit = "gauss" if cal.sensor == "mag" else "m/s^2"
    parts, largest = [], 0.0
    for k in skipped:
        names, boot = devs[k]
        dev = float(np.linalg.norm(np.array([values[n] for n in names]) - boot))
        parts.append(f"*{k} {dev:.2g}{' ' + unit if k == 'OFF' else ''} from {boot:g}")
        largest = max(largest, dev)
    inc, source = inclination_of(cal, inclination)
    if cal.sensor == "mag":
        worst = heading_error_deg(firmware, inc)
    else:
        worst = heading_error_deg(np.eye(3), inc, acc_error=firmware)
    tilt, norm = vector_error(firmware)
    text = (f"PX4 takes a parameter vector only when it moves by more than {LOAD_THRESHOLD:g} from the one in use "
            f"(after a reboot offset 0, scale 1, off-diagonal 0): {', '.join(parts)} may not be applied; then the "
            f"vectors are off by up to {tilt:.4f} deg and {norm:.2e} in magnitude, heading up to {worst:.4f} deg "
            f"(inclination {inc:g} deg, {source})")
    return [Loss("px4_load_threshold", largest, "", text)]
