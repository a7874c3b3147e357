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
"""

from __future__ import annotations

from ._common import STANDARD_G, Sensor, diagonal_part, resolve, symmetric_part
from ._result import Export

NAME = "px4"
DESCRIPTION = "PX4 parameters (QGroundControl .params file)"
INSTANCES = (0, 1, 2, 3)
COMPASS = False
MAV_PARAM_TYPE_REAL32 = 9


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
    lines = ["# Onboard parameters for Vehicle 1", "#",
             f"# jaxcal export: {cal.sensor} calibration, PX4 calibration slot {instance}"]
    lines += [f"# {n}" for n in notes]
    lines += [f"# DROPPED: {l.text}" for l in losses] or ["# exact: PX4 applies this calibration as fitted"]
    lines += ["#", "# Vehicle-Id Component-Id Name Value Type"]
    lines += [f"1\t1\t{k}\t{float(v):.9g}\t{MAV_PARAM_TYPE_REAL32}" for k, v in values.items()]
    return Export(NAME, "\n".join(lines) + "\n", {k: float(v) for k, v in values.items()}, tuple(losses), tuple(notes))
