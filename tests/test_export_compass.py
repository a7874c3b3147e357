"""`jaxcal export` of a compass calibration to ArduPilot and PX4: both sensors' parameters in
the compass JSON's body frame, applied here with independent transcriptions of the firmware
and compared with `jaxcal apply` itself (`jaxcal.apps.apply.apply_file`, on raw readings the
compass model inverts at random attitudes within 60° of level).

Transcribed (here, not from jaxcal's export code) from ArduPilot, besides the correction
formulas of test_export.py:

- libraries/AP_Compass/AP_Compass_Backend.cpp `rotate_field`: an external compass
  (`COMPASS_EXTERNAL`/`COMPASS_EXTERN2`/`3` non-zero) is turned by its `COMPASS_ORIENTn`, an
  internal one by `AHRS_ORIENTATION`, before `correct_field`; `AP_InertialSensor_Backend::
  _rotate_and_correct_accel` turns the corrected accelerometer by `AHRS_ORIENTATION` last.
- `Vector3::rotate` of ROTATION_CUSTOM_1 / _2 (101 / 102, AP_Math/rotations.h) is
  `AP_CustomRotations::rotate`: v = m · v, m = `Matrix3::from_euler(radians(CUST_ROTk_ROLL),
  radians(CUST_ROTk_PITCH), radians(CUST_ROTk_YAW))` (libraries/AP_CustomRotations/,
  AP_Math/matrix3.cpp).
"""

import math
import re

import numpy as np
import pytest
from test_export import (
    ACC,
    LOADABLE,
    MAG,
    NO_ANGLES,
    _heading,
    angles_deg,
    ardupilot_accel,
    ardupilot_correct_field,
    mission_planner,
    px4_acc_correct,
    px4_mag_correct,
    qgc,
    record,
)
from test_export_limits import CUBIC, _compass, _session, px4_after_reboot

from jaxcal.errors import InputError
from jaxcal.files import io
from jaxcal.files.export import export, load

G = 9.80665
ACC_NO_ANGLES = {**ACC, "alpha_yx_deg": 0.0, "alpha_zx_deg": 0.0, "alpha_zy_deg": 0.0}
# Far enough from identity for PX4's loader (test_export_limits.py) to take every vector.
ACC_LOADABLE = {**ACC_NO_ANGLES, "sf_x": 1.02, "sf_y": 0.985, "sf_z": 1.012}
PITCH_90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # Euler pitch 90°: roll and yaw coincide
SMALL = {"mount": np.eye(3)}  # the bundled session's mounting (+X+Y+Z); triad and body rotations of 2-4°
# The bundled session's size of rotations (docs/export.md), where PX4's loader is most of the loss.
BUNDLED = {"mount": np.eye(3), "w_deg": (-0.06, -0.18, 0.18), "beta_deg": (0.0, 0.03, -0.05)}


# --- independent transcriptions ---------------------------------------------------------------

def from_euler(roll, pitch, yaw):
    """Matrix3::from_euler of radians."""
    cp, sp, sr, cr, sy, cy = math.cos(pitch), math.sin(pitch), math.sin(roll), math.cos(roll), math.sin(yaw), math.cos(yaw)
    return np.array([[cp * cy, (sr * sp * cy) - (cr * sy), (cr * sp * cy) + (sr * sy)],
                     [cp * sy, (sr * sp * sy) + (cr * cy), (cr * sp * sy) - (sr * cy)],
                     [-sp, sr * cp, cr * cp]])


def ardupilot_rotate(p, rotation, v):
    """Vector3::rotate for the rotations a compass export writes (none, custom 1 and 2)."""
    if rotation == 0:
        return v
    k = {101: 1, 102: 2}[int(rotation)]
    m = from_euler(*(math.radians(p[f"CUST_ROT{k}_{a}"]) for a in ("ROLL", "PITCH", "YAW")))
    return v @ m.T


def ardupilot_compass(p, raw_mgauss, n=""):
    external = p.get("COMPASS_EXTERNAL" if n == "" else f"COMPASS_EXTERN{n}", 0)
    rotation = p.get(f"COMPASS_ORIENT{n}", 0) if external else p.get("AHRS_ORIENTATION", 0)
    return ardupilot_correct_field(p, ardupilot_rotate(p, rotation, raw_mgauss), n)


def ardupilot_imu(p, raw_ms2, n=""):
    return ardupilot_rotate(p, p.get("AHRS_ORIENTATION", 0), ardupilot_accel(p, raw_ms2, n))


def px4(p, acc_mg, mag_mg, i=0):
    """What PX4 applies after a reboot (its loader, then Correct with rotation none), in mg and mG."""
    acc = px4_acc_correct(px4_after_reboot(p, "acc", i), acc_mg * G / 1000.0, i) * 1000.0 / G
    return acc, px4_mag_correct(px4_after_reboot(p, "mag", i), mag_mg / 1000.0, i) * 1000.0


def ardupilot(p, acc_mg, mag_mg, n=""):
    return ardupilot_imu(p, acc_mg * G / 1000.0, n) * 1000.0 / G, ardupilot_compass(p, mag_mg, n)  # mG = mGauss


def _wrap(d):
    return (d + 180.0) % 360.0 - 180.0


def _bound(res):
    (combined,) = [l for l in res.losses if l.what == "heading"]
    assert res.losses[-1] is combined and combined.value > 0
    assert float(re.search(r"off jaxcal apply's by up to ([0-9.]+) deg", combined.text).group(1)) == pytest.approx(
        combined.value, abs=1e-4)
    return combined.value


# --- lossy: within the reported loss, every piece a number > 0 ------------------------------

@pytest.mark.parametrize("nonlinear,offset", [(None, None), (CUBIC, 3.0)])
def test_a_compass_to_ardupilot_stays_within_the_reported_loss(tmp_path, nonlinear, offset):
    path = _compass(tmp_path, nonlinear, offset, **SMALL)
    acc, mag, acc_b, mag_b, heading = _session(tmp_path, path)
    res = export(load(path), "ardupilot")
    by = {l.what: l for l in res.losses}
    expected = ["rotation", "body_rotation", "cross_axis"] + (["cubic", "heading_offset"] if nonlinear else [])
    assert [l.what for l in res.losses] == expected + ["heading"]
    assert all(l.value > 0 for l in res.losses)
    assert by["body_rotation"].value == pytest.approx(math.hypot(1.5, 2.0), rel=1e-3)  # |beta|
    fa, fm = ardupilot(mission_planner(res.text), acc, mag)
    err = _wrap(_heading(fa, fm) - heading)  # jaxcal apply's heading, its offset included
    bound = _bound(res)
    assert 0.5 * bound < np.abs(err).max() <= 1.02 * bound + 1e-4
    if nonlinear is None:  # the symmetric matrix turns the field by the dropped rotation, no more
        assert 0.5 * by["rotation"].value < angles_deg(fm, mag_b).max() <= by["rotation"].value + 1e-6
        tilt = float(re.search(r"worst-case tilt error ([0-9.]+) deg", by["cross_axis"].text).group(1))
        assert angles_deg(fa, acc_b).max() <= by["body_rotation"].value + 1.01 * tilt + 1e-4
    else:
        assert bound > by["heading_offset"].value - 0.01


@pytest.mark.parametrize("acc,mag,loader,rotations", [(ACC_LOADABLE, LOADABLE, False, SMALL), (ACC, MAG, True, BUNDLED)])
def test_a_compass_to_px4_stays_within_the_reported_loss(tmp_path, acc, mag, loader, rotations):
    path = _compass(tmp_path, acc=acc, mag=mag, **rotations)
    acc_raw, mag_raw, _, mag_b, heading = _session(tmp_path, path)
    res = export(load(path), "px4", instance=1)
    whats = [l.what for l in res.losses]
    assert whats[:2] == ["rotation", "body_rotation"] and whats[-1] == "heading"
    assert ("px4_load_threshold" in whats) is loader and all(l.value > 0 for l in res.losses)
    assert ("cross_axis" in whats) is (acc is ACC)
    if loader:
        assert any(l.text.startswith("magnetometer: PX4 takes") for l in res.losses)
    fa, fm = px4(qgc(res.text), acc_raw, mag_raw, 1)
    err = _wrap(_heading(fa, fm) - heading)
    bound = _bound(res)
    assert 0.5 * bound < np.abs(err).max() <= 1.02 * bound + 1e-4
    if not loader:
        assert angles_deg(fm, mag_b).max() <= res.losses[0].value + 1e-6


# --- exact: nothing dropped, to 1e-6 of jaxcal apply ----------------------------------------

def _exact_match(fa, fm, acc_b, mag_b, heading):
    np.testing.assert_allclose(fa, acc_b, rtol=1e-6, atol=1e-6 * 1000.0)
    np.testing.assert_allclose(fm, mag_b, rtol=1e-6, atol=1e-6 * 481.25)
    np.testing.assert_allclose(_wrap(_heading(fa, fm) - heading), 0.0, atol=1e-4)


@pytest.mark.parametrize("fmt", ["ardupilot", "px4"])
def test_a_compass_without_rotations_and_cross_axis_terms_is_exact(tmp_path, fmt, run_cli):
    path = _compass(tmp_path, w_deg=(0, 0, 0), beta_deg=(0, 0, 0), mount=np.eye(3), acc=ACC_LOADABLE, mag=LOADABLE)
    acc, mag, acc_b, mag_b, heading = _session(tmp_path, path)
    res = export(load(path), fmt)
    assert res.exact and "# exact:" in res.text
    _exact_match(*(ardupilot(mission_planner(res.text), acc, mag) if fmt == "ardupilot"
                   else px4(qgc(res.text), acc, mag)), acc_b, mag_b, heading)
    code, _, err = run_cli("export", path, "--format", fmt, "--strict")
    assert code == 0 and f"{fmt}: exact" in err


@pytest.mark.parametrize("mount", [np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), PITCH_90])
@pytest.mark.parametrize("angles", [True, False])
def test_ardupilot_custom_rotations_carry_the_magnetometer_exactly(tmp_path, mount, angles):
    """The triad rotation (here with a 90° mounting) and the body alignment as ArduPilot's
    custom orientations: the magnetometer exact, the accelerometer drops only T."""
    rot = {"w_deg": (1.0, -2.0, 3.0), "beta_deg": (0.0, 1.5, -2.0)} if angles else {"w_deg": (0, 0, 0), "beta_deg": (0, 0, 0)}
    path = _compass(tmp_path, mount=mount, mag=MAG if angles else NO_ANGLES, acc=ACC if angles else ACC_NO_ANGLES, **rot)
    acc, mag, acc_b, mag_b, heading = _session(tmp_path, path)
    res = export(load(path), "ardupilot", custom_rotation=True)
    p = mission_planner(res.text)
    assert (p["CUST_ROT_ENABLE"], p["AHRS_ORIENTATION"], p["COMPASS_ORIENT"], p["COMPASS_EXTERNAL"]) == (1, 101, 102, 2)
    fa, fm = ardupilot(p, acc, mag)
    np.testing.assert_allclose(fm, mag_b, rtol=1e-6, atol=1e-6 * 481.25)
    if not angles:
        assert res.exact
        _exact_match(fa, fm, acc_b, mag_b, heading)
    else:
        assert [l.what for l in res.losses] == ["cross_axis", "heading"]
        cross = res.losses[0]
        tilt = float(re.search(r"worst-case tilt error ([0-9.]+) deg", cross.text).group(1))
        assert angles_deg(fa, acc_b).max() <= 1.01 * tilt + 1e-4
        bound = _bound(res)
        assert 0.5 * bound < np.abs(_wrap(_heading(fa, fm) - heading)).max() <= 1.02 * bound + 1e-4


def test_without_custom_rotations_a_90_degree_mounting_is_reported_not_hidden(tmp_path):
    res = export(load(_compass(tmp_path)), "ardupilot")
    assert res.losses[0].what == "rotation" and res.losses[0].value > 85 and "--custom-rotation" in res.losses[0].text


# --- --strict, instances, refusals ------------------------------------------------------------

@pytest.mark.parametrize("fmt,extra", [("ardupilot", ()), ("px4", ()), ("ardupilot", ("--custom-rotation",))])
def test_strict_refuses_a_lossy_compass_export(tmp_path, run_cli, fmt, extra):
    path = _compass(tmp_path, **SMALL)
    code, out, err = run_cli("export", path, "--format", fmt, "--strict", *extra)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "--strict" in err and "all of it together" in err and "cross-axis" in err


@pytest.mark.parametrize("instance", [1, 2, 3])
def test_ardupilot_numbers_both_sensors_of_a_compass(tmp_path, instance):
    path = _compass(tmp_path, **SMALL)
    acc, mag, _, _, heading = _session(tmp_path, path)
    n = "" if instance == 1 else str(instance)
    for custom in (False, True):
        res = export(load(path), "ardupilot", instance=instance, custom_rotation=custom)
        p = mission_planner(res.text)
        sensors = {k for k in p if k.startswith(("COMPASS_", "INS_"))}
        want = {f"COMPASS_{w}{n}_{a}" for w in ("OFS", "DIA", "ODI") for a in "XYZ"} | {f"COMPASS_SCALE{n}"}
        want |= {f"INS_ACC{n}{w}_{a}" for w in ("OFFS", "SCAL") for a in "XYZ"}
        if custom:
            want |= {f"COMPASS_ORIENT{n}", "COMPASS_EXTERNAL" if instance == 1 else f"COMPASS_EXTERN{n}"}
        assert sensors == want
        bound = _bound(res)
        err = _wrap(_heading(*ardupilot(p, acc, mag, n)) - heading)
        assert np.abs(err).max() <= 1.02 * bound + 1e-4


@pytest.mark.parametrize("instance", [0, 1, 2, 3])
def test_px4_numbers_both_sensors_of_a_compass(tmp_path, instance):
    res = export(load(_compass(tmp_path, acc=ACC_LOADABLE, mag=LOADABLE, **SMALL)), "px4", instance=instance)
    names = set(qgc(res.text))
    want = {f"CAL_MAG{instance}_{a}{w}" for w in ("OFF", "SCALE", "ODIAG") for a in "XYZ"}
    assert names == want | {f"CAL_ACC{instance}_{a}{w}" for w in ("OFF", "SCALE") for a in "XYZ"}


def _one_line_exit_2(run_cli, *args):
    code, out, err = run_cli(*args)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (code, out, err)
    return err


@pytest.mark.parametrize("fmt", ["px4", "c", "fusion", "json"])
def test_custom_rotation_is_ardupilots_only(tmp_path, run_cli, fmt):
    err = _one_line_exit_2(run_cli, "export", _compass(tmp_path), "--format", fmt, "--custom-rotation")
    assert "--custom-rotation" in err and "ardupilot" in err


def test_custom_rotation_needs_a_compass(tmp_path, run_cli):
    p = tmp_path / "mag.json"
    io.save_json(p, record(MAG))
    assert "needs a compass calibration" in _one_line_exit_2(run_cli, "export", p, "--format", "ardupilot",
                                                             "--custom-rotation")


def test_units_and_sensor_are_refused_for_a_compass(tmp_path, run_cli):
    err = _one_line_exit_2(run_cli, "export", _compass(tmp_path), "--format", "px4", "--units", "mG")
    assert "not a compass" in err


@pytest.mark.parametrize("fmt,target", [("ardupilot", "ArduPilot"), ("px4", "PX4")])
def test_a_compass_without_units_is_refused_by_the_firmware_targets(tmp_path, fmt, target):
    import json

    path = _compass(tmp_path)
    obj = json.loads(path.read_text())
    obj["mag"]["units"] = None
    path.write_text(json.dumps(obj))
    with pytest.raises(InputError, match=f"magnetometer calibration is in None; {target} needs"):
        export(load(path), fmt)


def test_an_inclination_given_overrides_the_compass_dip(tmp_path):
    res = export(load(_compass(tmp_path, **SMALL)), "ardupilot", inclination=50.0)
    assert all("inclination 50 deg, given" in l.text for l in res.losses)
