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

A calibration is applied in the frame its data were taken in (ArduPilot's sensor frame after
its orientation rotation); the board orientation is ArduPilot's to set.

A compass calibration gives both sensors in the compass JSON's body frame. The magnetometer's
correction there is N = B · R · T·SF (B `body`, R `mag_to_acc`): W gets P of N = U P (the
same P as T·SF's), and U is dropped; the accelerometer's INS_ACC* act in its own frame and drop
B as well as T. With `custom_rotation` (`--custom-rotation`) the rotations are written too:
`rotate_field` (AP_Compass_Backend.cpp) turns the field by `COMPASS_ORIENTn` before
`correct_field` — for an external compass (`COMPASS_EXTERNn` ≥ 1; an internal one takes
AHRS_ORIENTATION) — and `Vector3::rotate` sends `ROTATION_CUSTOM_1`/`_2` (101, 102;
AP_Math/rotations.h) to `AP_CustomRotations::rotate`, v = m · v with m =
`Matrix3::from_euler(CUST_ROTk_ROLL, _PITCH, _YAW)` (degrees, 321 order;
libraries/AP_CustomRotations/, ArduPilot 4.2 on; 100 is the 4.1 form that
`Compass::init` converts to CUSTOM_2, as `AP_AHRS` converts the board's to CUSTOM_1). So
W · (U raw + OFS) = N (raw − b) exactly with COMPASS_ORIENTn = 102, CUST_ROT2 = U,
COMPASS_EXTERNn = 2 (forced external), W = U P Uᵀ, OFS = −U b. The accelerometer gets
AHRS_ORIENTATION = 101, CUST_ROT1 = B (`_rotate_and_correct_accel` turns the corrected
vector by the board orientation last): only its T is dropped.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._common import (
    STANDARD_G,
    Compass,
    diagonal_part,
    factor,
    polar,
    resolve,
    symmetric_part,
)
from ._compass import (
    body_rotation_loss,
    combined_loss,
    compass_losses,
    inclination,
    triad_in,
)
from ._result import Export

NAME = "ardupilot"
DESCRIPTION = "ArduPilot parameters (Mission Planner NAME,VALUE file)"
INSTANCES = (1, 2, 3)
CUSTOM_ROTATION = True  # --custom-rotation: CUST_ROT1/2 for a compass
#: `enum Rotation` values (AP_Math/rotations.h) and COMPASS_EXTERN's "ForcedExternal".
ROTATION_NONE, ROTATION_CUSTOM_1, ROTATION_CUSTOM_2, FORCED_EXTERNAL = 0, 101, 102, 2
BOARD, COMPASS_ROT = 1, 2  # which custom rotation carries which: as ArduPilot's own 4.1 -> 4.2 conversion


def _n(instance):
    return "" if instance == 1 else str(instance)


def compass_names(instance: int) -> dict:
    n = _n(instance)
    return {"ofs": [f"COMPASS_OFS{n}_{a}" for a in "XYZ"], "dia": [f"COMPASS_DIA{n}_{a}" for a in "XYZ"],
            "odi": [f"COMPASS_ODI{n}_{a}" for a in "XYZ"], "scale": f"COMPASS_SCALE{n}",
            "orient": f"COMPASS_ORIENT{n}", "external": "COMPASS_EXTERNAL" if instance == 1 else f"COMPASS_EXTERN{n}"}


def accel_names(instance: int) -> dict:
    n = _n(instance)
    return {"offs": [f"INS_ACC{n}OFFS_{a}" for a in "XYZ"], "scal": [f"INS_ACC{n}SCAL_{a}" for a in "XYZ"]}


def custom_names(k: int) -> list[str]:
    return [f"CUST_ROT{k}_{a}" for a in ("ROLL", "PITCH", "YAW")]


def from_euler(roll_deg, pitch_deg, yaw_deg) -> np.ndarray:
    """`Matrix3::from_euler` (AP_Math/matrix3.cpp) of angles in degrees: Rz(yaw)·Ry(pitch)·Rx(roll)."""
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


def euler_deg(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees with `from_euler` of them = `r`; roll 0 where pitch is ±90°."""
    cp = math.hypot(r[0, 0], r[1, 0])
    pitch = math.atan2(-r[2, 0], cp)
    if cp > 1e-9:
        roll, yaw = math.atan2(r[2, 1], r[2, 2]), math.atan2(r[1, 0], r[0, 0])
    else:  # roll and yaw turn about the same axis: all of it in yaw
        roll, yaw = 0.0, math.atan2(-r[0, 1], r[1, 1])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def _put_mag(values, names, w, ofs):
    values.update(zip(names["ofs"], ofs))
    values.update(zip(names["dia"], np.diag(w)))
    values.update(zip(names["odi"], (w[0, 1], w[0, 2], w[1, 2])))
    values[names["scale"]] = 1.0


def _put_acc(values, names, d, offs):
    values.update(zip(names["offs"], offs))
    values.update(zip(names["scal"], d))


def _put_rotation(values, k, r):
    values.update(zip(custom_names(k), euler_deg(r)))


MAG_NOTE = ("COMPASS_OFS in mGauss, added to the raw field (= -bias); W = [[DIA_X, ODI_X, ODI_Y], "
            "[ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]] applied after it")
ACC_NOTE = (f"INS_ACCOFFS in m/s^2 (g = {STANDARD_G}), subtracted from the raw reading (= bias), "
            f"then INS_ACCSCAL multiplies each axis")


def export(cal, *, instance: int, inclination=None, custom_rotation: bool = False) -> Export:
    if isinstance(cal, Compass):
        return _export_compass(cal, instance, inclination, custom_rotation)
    cal = resolve(cal, need_units=True)
    cal.require_physical_readings("ArduPilot")
    values = {}
    if cal.sensor == "mag":
        cal = cal.in_units("mGauss")
        w, losses = symmetric_part(cal, inclination)
        _put_mag(values, compass_names(instance), w, -cal.bias)
        notes = [MAG_NOTE]
    else:
        cal = cal.in_units("m/s^2")
        d, losses = diagonal_part(cal, inclination)
        _put_acc(values, accel_names(instance), d, cal.bias)
        notes = [ACC_NOTE]
    return _result(f"{cal.sensor} calibration, ArduPilot instance {instance}", notes, losses, values)


def _export_compass(cal: Compass, instance: int, given, custom_rotation: bool) -> Export:
    acc, mag = triad_in(cal, "acc", "m/s^2", "ArduPilot"), triad_in(cal, "mag", "mGauss", "ArduPilot")
    inc = inclination(cal, given)
    mn, an = compass_names(instance), accel_names(instance)
    to_mag_body = cal.body @ cal.mag_to_acc
    values, losses = {}, []
    notes = [MAG_NOTE, ACC_NOTE]
    if custom_rotation:
        u, p = polar(to_mag_body @ mag.matrix)
        values["CUST_ROT_ENABLE"] = 1
        _put_rotation(values, BOARD, cal.body)
        _put_rotation(values, COMPASS_ROT, u)
        values.update({"AHRS_ORIENTATION": ROTATION_CUSTOM_1, mn["external"]: FORCED_EXTERNAL,
                       mn["orient"]: ROTATION_CUSTOM_2})
        _put_mag(values, mn, u @ p @ u.T, -u @ mag.bias)
        notes += [(f"both sensors in the compass's body frame: {mn['orient']} = {ROTATION_CUSTOM_2} turns the field by "
                  f"CUST_ROT{COMPASS_ROT} (the magnetometer's rotation to the body frame, W = U P U^T, OFS = -U b) before "
                  f"the offsets; {mn['external']} = {FORCED_EXTERNAL} (forced external) because ArduPilot reads "
                  f"{mn['orient']} only for an external compass; AHRS_ORIENTATION = {ROTATION_CUSTOM_1} turns every IMU "
                  f"(and an internal compass) by CUST_ROT{BOARD} = body.matrix"),
                  ("set CUST_ROT_ENABLE = 1 and reboot before loading the CUST_ROT* values (ArduPilot 4.2 on lists them "
                  "only when enabled); custom rotations take effect after a reboot")]
    else:
        w, lost = symmetric_part(mag, inc, to_body=to_mag_body, name="body·mag_to_acc·T·SF")
        losses += [_hint(l) for l in lost]
        _put_mag(values, mn, w, -mag.bias)
        losses += body_rotation_loss(cal, inc, "ArduPilot", hint=HINT)
        notes.append(f"written for AHRS_ORIENTATION = 0 and {mn['orient']} = 0, the frames the session's readings were "
                     f"taken in; --custom-rotation writes the rotations to the body frame as well")
    d, lost = diagonal_part(acc, inc, to_body=cal.body)
    losses += lost
    _put_acc(values, an, d, acc.bias)
    losses += compass_losses(cal, given)
    if losses:
        k_m, k_a = factor(cal.mag.units, "mGauss"), factor(cal.acc.units, "m/s^2")
        losses.append(combined_loss(cal, lambda raw: correct_accel(values, raw * k_a, instance) / k_a,
                                    lambda raw: correct_field(values, raw * k_m, instance) / k_m, inc, "ArduPilot"))
    return _result(f"compass calibration (both sensors, body frame), ArduPilot instance {instance}", notes, losses,
                   values)


HINT = "; --custom-rotation carries it"


def _hint(loss):
    return dataclasses.replace(loss, text=loss.text + HINT)


def _result(what, notes, losses, values) -> Export:
    lines = [f"# jaxcal export: {what}"]
    lines += [f"# {n}" for n in notes]
    lines += [f"# DROPPED: {l.text}" for l in losses] or ["# exact: ArduPilot applies this calibration as fitted"]
    lines += [f"{k},{float(v):.9g}" for k, v in values.items()]
    return Export(NAME, "\n".join(lines) + "\n", {k: float(v) for k, v in values.items()}, tuple(losses), tuple(notes))


# --- what ArduPilot computes from these parameters (for the combined loss) --------------------

def _rotate(values, orientation, v):
    if orientation == ROTATION_NONE:
        return v
    k = {ROTATION_CUSTOM_1: 1, ROTATION_CUSTOM_2: 2}[int(orientation)]
    return v @ from_euler(*(values[n] for n in custom_names(k))).T


def correct_field(values: dict, raw_mgauss, instance: int):
    """`rotate_field` then `correct_field` (the orientations jaxcal writes: none, custom 1, 2)."""
    nm = compass_names(instance)
    orient = values.get(nm["orient"], 0) if values.get(nm["external"], 0) else values.get("AHRS_ORIENTATION", 0)
    mag = _rotate(values, orient, np.asarray(raw_mgauss, dtype=float)) + np.array([values[n] for n in nm["ofs"]])
    dx, dy, dz = (values[n] for n in nm["dia"])
    ox, oy, oz = (values[n] for n in nm["odi"])
    return mag * values[nm["scale"]] @ np.array([[dx, ox, oy], [ox, dy, oz], [oy, oz, dz]]).T


def correct_accel(values: dict, raw_ms2, instance: int):
    """`_rotate_and_correct_accel`: offsets, scales, then the board orientation."""
    an = accel_names(instance)
    accel = (np.asarray(raw_ms2, dtype=float) - np.array([values[n] for n in an["offs"]])) * np.array(
        [values[n] for n in an["scal"]])
    return _rotate(values, values.get("AHRS_ORIENTATION", 0), accel)
