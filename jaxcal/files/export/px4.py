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
"""

from __future__ import annotations

import numpy as np

from ._common import (
    STANDARD_G,
    Sensor,
    diagonal_part,
    heading_error_deg,
    inclination_of,
    resolve,
    symmetric_part,
    vector_error,
)
from ._result import Export, Loss

NAME = "px4"
DESCRIPTION = "PX4 parameters (QGroundControl .params file)"
INSTANCES = (0, 1, 2, 3)
COMPASS = False
MAV_PARAM_TYPE_REAL32 = 9
#: PX4 takes a calibration parameter vector only when it moves by more than this (norm).
LOAD_THRESHOLD = 0.01


def names(sensor: str, instance: int) -> dict:
    s = "MAG" if sensor == "mag" else "ACC"
    out = {"off": [f"CAL_{s}{instance}_{a}OFF" for a in "XYZ"], "scale": [f"CAL_{s}{instance}_{a}SCALE" for a in "XYZ"]}
    if sensor == "mag":
        out["odiag"] = [f"CAL_{s}{instance}_{a}ODIAG" for a in "XYZ"]
    return out


def export(cal: Sensor, *, instance: int, inclination=None) -> Export:
    cal = resolve(cal, need_units=True)
    values, notes = {}, []
    nm = names(cal.sensor, instance)
    if cal.sensor == "mag":
        cal = cal.in_units("gauss")
        s, losses = symmetric_part(cal, inclination)
        diag = [s[k, k] for k in range(3)]
        notes.append("CAL_MAG_*OFF in gauss, subtracted (= bias); scale matrix [[XSCALE, XODIAG, YODIAG], "
                     "[XODIAG, YSCALE, ZODIAG], [YODIAG, ZODIAG, ZSCALE]]")
    else:
        cal = cal.in_units("m/s^2")
        diag, losses = diagonal_part(cal, inclination)
        notes.append(f"CAL_ACC_*OFF in m/s^2 (g = {STANDARD_G}), subtracted (= bias); then *SCALE per axis")
    for k in range(3):
        values[nm["off"][k]] = cal.bias[k]
    for k in range(3):
        values[nm["scale"][k]] = diag[k]
    if cal.sensor == "mag":
        for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
            values[nm["odiag"][k]] = s[i, j]
    losses = list(losses) + load_losses(cal, values, nm, inclination)
    lines = ["# Onboard parameters for Vehicle 1", "#",
             f"# jaxcal export: {cal.sensor} calibration, PX4 calibration slot {instance}"]
    lines += [f"# {n}" for n in notes]
    lines += [f"# DROPPED: {l.text}" for l in losses] or ["# exact: PX4 applies this calibration as fitted"]
    lines += ["#", "# Vehicle-Id Component-Id Name Value Type"]
    lines += [f"1\t1\t{k}\t{float(v):.9g}\t{MAV_PARAM_TYPE_REAL32}" for k, v in values.items()]
    return Export(NAME, "\n".join(lines) + "\n", {k: float(v) for k, v in values.items()}, tuple(losses), tuple(notes))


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
    off = np.array([fw[n] for n in nm["off"]])
    if cal.sensor == "mag":
        d = [fw[n] for n in nm["scale"]]
        xy, xz, yz = (fw[n] for n in nm["odiag"])
        s = np.array([[d[0], xy, xz], [xy, d[1], yz], [xz, yz, d[2]]])
    else:
        s = np.diag([fw[n] for n in nm["scale"]])
    m_inv, ref = np.linalg.inv(cal.matrix), cal.reference

    def firmware(v):  # true calibrated vectors (|v| = 1: the reference) -> what PX4 gives
        raw = (ref * v) @ m_inv.T + cal.bias
        return (raw - off) @ s.T / ref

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
