"""ArduPilot: a Mission Planner parameter file (`NAME,VALUE` lines, `#` comments).

Magnetometer — `AP_Compass_Backend::correct_field` (libraries/AP_Compass/AP_Compass_Backend.cpp)
applies, to the field in milligauss after `rotate_field`,

    mag += offsets;  mag *= scale_factor (COMPASS_SCALE, when in range);  mag = W · mag,
    W = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]]

(parameters `OFS`, `DIA`, `ODI`, `SCALE` in `Compass::var_info`, libraries/AP_Compass/
AP_Compass.cpp; instance 2 and 3 are `OFS2`/`OFS3`, `DIA2`, `ODI2`, `SCALE2` ...; units
mGauss). The offset is **added**, so COMPASS_OFS = −b. W is symmetric: it gets P of the
polar factor M = R P; the rotation R is dropped (reported as its angle and the heading it
costs). COMPASS_SCALE is written 1 (the scale is in W).

Accelerometer — `AP_InertialSensor_Backend::_rotate_and_correct_accel`
(libraries/AP_InertialSensor/AP_InertialSensor_Backend.cpp) applies, in m/s² in the sensor
frame, `accel -= _accel_offset; accel.x *= _accel_scale.x` ... (`INS_ACCOFFS_*`,
`INS_ACCSCAL_*`; `INS_ACC2OFFS_*`, `INS_ACC3SCAL_*` for 2 and 3, AP_InertialSensor.cpp).
The offset is **subtracted** (INS_ACCOFFS = b) and there are no cross-axis terms: the
scales are SF and T is dropped (reported: largest cross-axis term, worst-case tilt error).
mg → m/s² with g = 9.80665 (ArduPilot's GRAVITY_MSS).

Both are applied in the frame the calibration data were taken in (ArduPilot's sensor frame
after its orientation rotation); the board orientation is ArduPilot's to set.
"""

from __future__ import annotations

from ._common import STANDARD_G, Sensor, diagonal_part, resolve, symmetric_part
from ._result import Export

NAME = "ardupilot"
DESCRIPTION = "ArduPilot parameters (Mission Planner NAME,VALUE file)"
INSTANCES = (1, 2, 3)
COMPASS = False


def _n(instance):
    return "" if instance == 1 else str(instance)


def compass_names(instance: int) -> dict:
    n = _n(instance)
    return {"ofs": [f"COMPASS_OFS{n}_{a}" for a in "XYZ"], "dia": [f"COMPASS_DIA{n}_{a}" for a in "XYZ"],
            "odi": [f"COMPASS_ODI{n}_{a}" for a in "XYZ"], "scale": f"COMPASS_SCALE{n}"}


def accel_names(instance: int) -> dict:
    n = _n(instance)
    return {"offs": [f"INS_ACC{n}OFFS_{a}" for a in "XYZ"], "scal": [f"INS_ACC{n}SCAL_{a}" for a in "XYZ"]}


def export(cal: Sensor, *, instance: int, inclination=None) -> Export:
    cal = resolve(cal, need_units=True)
    values, notes = {}, []
    if cal.sensor == "mag":
        cal = cal.in_units("mGauss")
        w, losses = symmetric_part(cal, inclination)
        names = compass_names(instance)
        for k in range(3):
            values[names["ofs"][k]] = -cal.bias[k]
        for k in range(3):
            values[names["dia"][k]] = w[k, k]
        for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
            values[names["odi"][k]] = w[i, j]
        values[names["scale"]] = 1.0
        notes.append("COMPASS_OFS in mGauss, added to the raw field (= -bias); W = [[DIA_X, ODI_X, ODI_Y], "
                     "[ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]] applied after it")
    else:
        cal = cal.in_units("m/s^2")
        d, losses = diagonal_part(cal, inclination)
        names = accel_names(instance)
        for k in range(3):
            values[names["offs"][k]] = cal.bias[k]
        for k in range(3):
            values[names["scal"][k]] = d[k]
        notes.append(f"INS_ACCOFFS in m/s^2 (g = {STANDARD_G}), subtracted from the raw reading (= bias), "
                     f"then INS_ACCSCAL multiplies each axis")
    lines = [f"# jaxcal export: {cal.sensor} calibration, ArduPilot instance {instance}"]
    lines += [f"# {n}" for n in notes]
    lines += [f"# DROPPED: {l.text}" for l in losses] or ["# exact: ArduPilot applies this calibration as fitted"]
    lines += [f"{k},{float(v):.9g}" for k, v in values.items()]
    return Export(NAME, "\n".join(lines) + "\n", {k: float(v) for k, v in values.items()}, tuple(losses), tuple(notes))
