"""`jaxcal export`: every target checked against an independent transcription of its
firmware's formula (written here from the firmware's source, not from jaxcal's export
code), applied to raw readings and compared with `jaxcal.core.model.apply`.

Transcribed from:
- ArduPilot libraries/AP_Compass/AP_Compass_Backend.cpp `correct_field` (offsets added,
  scale_factor, then the symmetric DIA/ODI matrix) and libraries/AP_InertialSensor/
  AP_InertialSensor_Backend.cpp `_rotate_and_correct_accel` (offset subtracted, per-axis scale);
- PX4 src/lib/sensor_calibration/Magnetometer.hpp `Correct` (scale · (data − offset)) and
  Accelerometer.hpp `Correct` ((data − offset) ⊙ scale);
- x-io Fusion Fusion/FusionModel.h `FusionModelMagnetic` (S · (m − h)) and
  `FusionModelInertial` (misalignment · ((u − offset) ⊙ sensitivity)), row-major FusionMatrix.
"""

import json
import math
import re
import shutil
import subprocess

import numpy as np
import pytest

from jaxcal.core import model
from jaxcal.errors import InputError
from jaxcal.files import io
from jaxcal.files.export import _common, export, load

G = 9.80665
# The bundled magnetometer session's LM calibration (README), rounded; angles of a size
# that a symmetric matrix cannot hold.
MAG = {"alpha_yx_deg": 0.2323, "alpha_zx_deg": -0.6728, "alpha_zy_deg": -0.0817, "sf_x": 1.0033,
       "sf_y": 1.0036, "sf_z": 0.9981, "b_x": -0.87, "b_y": -1.04, "b_z": 0.25}
ACC = {"alpha_yx_deg": -0.1899, "alpha_zx_deg": 0.0249, "alpha_zy_deg": -0.2157, "sf_x": 0.9966,
       "sf_y": 0.9997, "sf_z": 0.9967, "b_x": -14.05, "b_y": -5.01, "b_z": -4.22}
NO_ANGLES = {**MAG, "alpha_yx_deg": 0.0, "alpha_zx_deg": 0.0, "alpha_zy_deg": 0.0}
# Far enough from identity for PX4's loader to take every vector (its 0.01 threshold:
# test_export_limits.py), mG.
LOADABLE = {**NO_ANGLES, "sf_x": 1.03, "sf_y": 0.98, "sf_z": 1.015, "b_x": -25.0, "b_y": 14.0, "b_z": 30.0}


def record(params, sensor="mag", units="mG", reference=481.25, **extra):
    return io.calibration_record(sensor=sensor, units=units, reference=reference, method="lm", params=params,
                                 sigma_before=1.0, sigma_after=0.5, rmse_before=1.0, rmse_after=0.5,
                                 converged=True, iterations=2, n_positions=21, **extra)


@pytest.fixture
def cal_file(tmp_path):
    def make(params=MAG, name="cal.json", **kw):
        p = tmp_path / name
        io.save_json(p, record(params, **kw))
        return p

    return make


def raw_readings(params, reference, n=200, seed=0):
    """Raw readings whose calibrated vectors have |y| = reference, in all directions."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    y = reference * v / np.linalg.norm(v, axis=1, keepdims=True)
    return np.asarray(model.invert(model.from_dict(params), y))


def truth(params, raw):
    return np.asarray(model.apply(model.from_dict(params), raw))


# --- parsers of the target files (what the ground station / compiler reads) ---------------

def mission_planner(text):
    out = {}
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            name, value = line.split(",")
            out[name] = float(value)
    return out


def qgc(text):
    out = {}
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            vehicle, component, name, value, kind = line.split("\t")
            assert (vehicle, component, kind) == ("1", "1", "9")  # MAV_PARAM_TYPE_REAL32
            out[name] = float(value)
    return out


def c_initialisers(text):
    """{name: [floats]} of `const Fusion... name = {...};` lines."""
    return {m.group(1): [float(x.rstrip("f")) for x in m.group(2).split(",")]
            for m in re.finditer(r"const Fusion\w+ (\w+) = \{([^}]*)\};", text)}


# --- independent transcriptions of the firmware formulas ---------------------------------

def ardupilot_correct_field(p, raw_mgauss, n=""):
    mag = raw_mgauss + np.array([p[f"COMPASS_OFS{n}_X"], p[f"COMPASS_OFS{n}_Y"], p[f"COMPASS_OFS{n}_Z"]])
    scale = p[f"COMPASS_SCALE{n}"]
    if 1 / 1.5 <= scale <= 1.5:  # have_scale_factor: COMPASS_MIN_SCALE_FACTOR .. COMPASS_MAX_SCALE_FACTOR
        mag = mag * scale
    dx, dy, dz = (p[f"COMPASS_DIA{n}_{a}"] for a in "XYZ")
    if dx == dy == dz == 0:  # an unset DIA is taken as 1, 1, 1
        dx = dy = dz = 1.0
    ox, oy, oz = (p[f"COMPASS_ODI{n}_{a}"] for a in "XYZ")
    mat = np.array([[dx, ox, oy], [ox, dy, oz], [oy, oz, dz]])
    return mag @ mat.T


def ardupilot_accel(p, raw_ms2, n=""):
    offs = np.array([p[f"INS_ACC{n}OFFS_{a}"] for a in "XYZ"])
    scal = np.array([p[f"INS_ACC{n}SCAL_{a}"] for a in "XYZ"])
    accel = raw_ms2 - offs
    return accel * scal


def px4_mag_correct(p, raw_gauss, i=0):
    off = np.array([p[f"CAL_MAG{i}_{a}OFF"] for a in "XYZ"])
    sx, sy, sz = (p[f"CAL_MAG{i}_{a}SCALE"] for a in "XYZ")
    xy, xz, yz = (p[f"CAL_MAG{i}_{a}ODIAG"] for a in "XYZ")
    scale = np.array([[sx, xy, xz], [xy, sy, yz], [xz, yz, sz]])
    return (raw_gauss - off) @ scale.T  # _rotation = identity


def px4_acc_correct(p, raw_ms2, i=0):
    off = np.array([p[f"CAL_ACC{i}_{a}OFF"] for a in "XYZ"])
    scale = np.array([p[f"CAL_ACC{i}_{a}SCALE"] for a in "XYZ"])
    return (raw_ms2 - off) * scale


def fusion_magnetic(v, raw):
    s = np.array(v["softIronMatrix"]).reshape(3, 3)  # row-major
    return (raw - np.array(v["hardIronOffset"])) @ s.T


def fusion_inertial(v, raw):
    mis = np.array(v["accelerometerMisalignment"]).reshape(3, 3)
    return ((raw - np.array(v["accelerometerOffset"])) * np.array(v["accelerometerSensitivity"])) @ mis.T


def angles_deg(a, b):
    c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


# --- exact where the target can hold T·SF -------------------------------------------------

def test_ardupilot_compass_is_exact_without_angles(cal_file):
    raw = raw_readings(NO_ANGLES, 481.25)
    res = export(load(cal_file(NO_ANGLES)), "ardupilot")
    assert res.exact
    out = ardupilot_correct_field(mission_planner(res.text), raw)  # mG = mGauss
    np.testing.assert_allclose(out, truth(NO_ANGLES, raw), rtol=1e-6, atol=1e-6 * 481.25)


def test_px4_mag_is_exact_without_angles(cal_file):
    raw = raw_readings(LOADABLE, 481.25)
    res = export(load(cal_file(LOADABLE)), "px4")
    out = px4_mag_correct(qgc(res.text), raw / 1000.0)  # mG -> gauss
    assert res.exact
    np.testing.assert_allclose(out * 1000.0, truth(LOADABLE, raw), rtol=1e-6, atol=1e-6 * 481.25)
    # nearer identity, Correct is as exact, but PX4's loader may not take the numbers
    res = export(load(cal_file(NO_ANGLES)), "px4")
    out = px4_mag_correct(qgc(res.text), raw_readings(NO_ANGLES, 481.25) / 1000.0)
    np.testing.assert_allclose(out * 1000.0, truth(NO_ANGLES, raw_readings(NO_ANGLES, 481.25)), rtol=1e-6,
                               atol=1e-6 * 481.25)
    assert [l.what for l in res.losses] == ["px4_load_threshold"]


def test_fusion_magnetic_is_exact(cal_file):
    raw = raw_readings(MAG, 481.25)
    res = export(load(cal_file(MAG)), "fusion")
    assert res.exact
    np.testing.assert_allclose(fusion_magnetic(c_initialisers(res.text), raw), truth(MAG, raw), rtol=1e-6,
                               atol=1e-6 * 481.25)


def test_fusion_inertial_is_exact_in_g(cal_file):
    raw = raw_readings(ACC, 1000.0)
    res = export(load(cal_file(ACC, sensor="acc", units="mg", reference=1000.0)), "fusion")
    v = c_initialisers(res.text)
    assert res.exact and np.allclose(np.array(v["accelerometerMisalignment"]).reshape(3, 3).diagonal(), 1.0)
    out = fusion_inertial(v, raw / 1000.0)  # mg -> g
    np.testing.assert_allclose(out * 1000.0, truth(ACC, raw), rtol=1e-6, atol=1e-6 * 1000)


def test_json_target_is_exact(cal_file):
    raw = raw_readings(MAG, 481.25)
    obj = json.loads(export(load(cal_file(MAG)), "json").text)
    t = obj["triads"][0]
    out = (raw - np.array(t["bias"])) @ np.array(t["matrix"]).T
    np.testing.assert_allclose(out, truth(MAG, raw), rtol=1e-12, atol=1e-12 * 481.25)
    assert obj["source"]["params"] == record(MAG)["params"] and t["units"] == "mG"


C_MAIN = r"""
#include <stdio.h>
#include "cal.h"
int main(void) {
    float raw[3], out[3];
    while (scanf("%f %f %f", &raw[0], &raw[1], &raw[2]) == 3) {
        %APPLY%(raw, out);
        printf("%.9e %.9e %.9e\n", out[0], out[1], out[2]);
    }
    return 0;
}
"""


def _compile_and_run(tmp_path, header, apply_name, raw):
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang) on this machine: the C header is not compiled")
    (tmp_path / "cal.h").write_text(header)
    (tmp_path / "main.c").write_text(C_MAIN.replace("%APPLY%", apply_name))
    exe = tmp_path / "apply"
    subprocess.run([cc, "-std=c99", "-Wall", "-Werror", "-O2", "-o", str(exe), str(tmp_path / "main.c")],
                   check=True, capture_output=True, text=True)
    stdin = "\n".join(" ".join(f"{x:.9e}" for x in row) for row in raw)
    out = subprocess.run([str(exe)], input=stdin, capture_output=True, text=True, check=True).stdout
    return np.array([[float(x) for x in line.split()] for line in out.splitlines()])


def test_c_header_compiles_and_matches_apply(cal_file, tmp_path):
    raw = raw_readings(MAG, 481.25)
    res = export(load(cal_file(MAG)), "c")
    assert "static const float jaxcal_mag_bias[3]" in res.text and "static inline void jaxcal_mag_apply" in res.text
    assert "y = T * SF * (raw - b)" in res.text
    out = _compile_and_run(tmp_path, res.text, "jaxcal_mag_apply", raw)
    np.testing.assert_allclose(out, truth(MAG, raw), rtol=1e-6, atol=1e-6 * 481.25)


# --- where the target cannot: the loss is reported and bounds the difference ---------------

def test_ardupilot_compass_drops_the_polar_rotation_and_says_how_much(cal_file):
    cal = load(cal_file(MAG))
    res = export(cal, "ardupilot")
    (loss,) = res.losses
    r, _ = _common.polar(cal.matrix)
    assert loss.what == "rotation" and loss.value == pytest.approx(_common.rotation_angle_deg(r))
    assert 0.3 < loss.value < 0.4  # ≈ |α_zx|/2 + ...: what the symmetric part cannot hold
    raw = raw_readings(MAG, 481.25)
    out, y = ardupilot_correct_field(mission_planner(res.text), raw), truth(MAG, raw)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(y, axis=1), rtol=1e-6)  # a rotation
    ang = angles_deg(out, y)
    assert ang.max() <= loss.value + 1e-6 and ang.max() > 0.5 * loss.value


def test_px4_mag_loss_equals_ardupilots(cal_file):
    cal = load(cal_file(MAG))
    a, p = export(cal, "ardupilot"), export(cal, "px4")
    assert a.losses == p.losses[:1] and p.losses[1].what == "px4_load_threshold"
    raw = raw_readings(MAG, 481.25)
    out = px4_mag_correct(qgc(p.text), raw / 1000.0) * 1000.0
    assert angles_deg(out, truth(MAG, raw)).max() <= p.losses[0].value + 1e-6


def _heading(f_b, m_b):
    """Heading of body x, written out with roll and pitch (Euler form)."""
    roll = np.arctan2(-f_b[:, 1], -f_b[:, 2])
    pitch = np.arctan2(f_b[:, 0], np.hypot(f_b[:, 1], f_b[:, 2]))
    mx, my, mz = m_b.T
    xh = mx * np.cos(pitch) + (my * np.sin(roll) + mz * np.cos(roll)) * np.sin(pitch)
    yh = my * np.cos(roll) - mz * np.sin(roll)
    return np.degrees(np.arctan2(-yh, xh))


def test_the_reported_heading_error_bounds_the_firmware_heading(cal_file):
    inc = 65.0
    res = export(load(cal_file(MAG)), "ardupilot", inclination=inc)
    reported = float(re.search(r"worth up to ([0-9.]+) deg of heading", res.losses[0].text).group(1))
    rng = np.random.default_rng(3)
    n = 400
    yaw, pitch, roll = (np.radians(rng.uniform(*r, n)) for r in ((0, 360), (-60, 60), (-60, 60)))
    from jaxcal.sim.simulator import rotation

    c = rotation(np.degrees(yaw), np.degrees(pitch), np.degrees(roll))  # body to NED
    m_n = 481.25 * np.array([math.cos(math.radians(inc)), 0, math.sin(math.radians(inc))])
    y = np.einsum("kji,j->ki", c, m_n)
    f = np.einsum("kji,j->ki", c, np.array([0, 0, -1000.0]))
    raw = np.asarray(model.invert(model.from_dict(MAG), y))
    fw = ardupilot_correct_field(mission_planner(res.text), raw)
    err = (_heading(f, fw) - _heading(f, y) + 180) % 360 - 180
    assert np.abs(err).max() <= reported * 1.02 + 1e-4
    assert np.abs(err).max() > 0.5 * reported


def _random_attitude_vectors(inc, n=400, seed=3):
    """Raw readings and true calibrated vectors (field, specific force) at random attitudes
    within ±60° of level."""
    from jaxcal.sim.simulator import rotation

    rng = np.random.default_rng(seed)
    c = rotation(rng.uniform(0, 360, n), rng.uniform(-60, 60, n), rng.uniform(-60, 60, n))  # body to NED
    m_n = 481.25 * np.array([math.cos(math.radians(inc)), 0, math.sin(math.radians(inc))])
    m = np.einsum("kji,j->ki", c, m_n)
    f = np.einsum("kji,j->ki", c, np.array([0, 0, -1000.0]))
    return m, f


def test_the_reported_heading_error_of_an_accelerometer_bounds_the_firmware_heading(cal_file):
    res = export(load(cal_file(ACC, sensor="acc", units="mg", reference=1000.0)), "ardupilot", inclination=65)
    reported = float(re.search(r"heading up to ([0-9.]+) deg", res.losses[0].text).group(1))
    m, f = _random_attitude_vectors(65.0)
    raw = np.asarray(model.invert(model.from_dict(ACC), f))
    fw = ardupilot_accel(mission_planner(res.text), raw * G / 1000.0)
    err = (_heading(fw, m) - _heading(f, m) + 180) % 360 - 180
    assert 0.5 * reported < np.abs(err).max() <= reported * 1.02 + 1e-4


@pytest.mark.parametrize("fmt,apply", [("ardupilot", ardupilot_accel), ("px4", px4_acc_correct)])
def test_accelerometers_without_cross_axis_terms_stay_within_the_reported_loss(cal_file, fmt, apply):
    res = export(load(cal_file(ACC, sensor="acc", units="mg", reference=1000.0)), fmt)
    loss = res.losses[0]  # (PX4 adds its load threshold: test_export_limits.py)
    assert loss.what == "cross_axis" and len(res.losses) == (2 if fmt == "px4" else 1)
    assert loss.value == pytest.approx(max(abs(math.radians(a)) for a in (-0.1899, 0.0249, -0.2157)), rel=0.01)
    tilt = float(re.search(r"worst-case tilt error ([0-9.]+) deg", loss.text).group(1))
    heading = float(re.search(r"heading up to ([0-9.]+) deg \(inclination 65", loss.text).group(1))
    assert heading > tilt  # a tilt error is amplified in the heading (≈ tan(I) when level)
    norm = float(re.search(r"off by up to ([0-9.e+-]+)", loss.text).group(1))
    parse = mission_planner if fmt == "ardupilot" else qgc
    raw = raw_readings(ACC, 1000.0)
    out, y = apply(parse(res.text), raw * G / 1000.0), truth(ACC, raw) * G / 1000.0
    assert angles_deg(out, y).max() <= tilt * 1.01 + 1e-4
    assert np.max(np.abs(np.linalg.norm(out, axis=1) / np.linalg.norm(y, axis=1) - 1)) <= norm * 1.01
    np.testing.assert_allclose(out[:, 0], y[:, 0], rtol=1e-6)  # x has no cross-axis term: exact


@pytest.mark.parametrize("fmt", ["ardupilot", "px4"])
def test_strict_refuses_a_lossy_export(cal_file, run_cli, fmt):
    code, out, err = run_cli("export", cal_file(MAG), "--format", fmt, "--strict")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "--strict" in err and "deg" in err


@pytest.mark.parametrize("fmt", ["c", "fusion", "json"])
def test_strict_passes_an_exact_export(cal_file, run_cli, fmt):
    code, out, err = run_cli("export", cal_file(MAG), "--format", fmt, "--strict")
    assert code == 0 and "exact" in err and out


# --- instance numbering ------------------------------------------------------------------

@pytest.mark.parametrize("instance,n", [(1, ""), (2, "2"), (3, "3")])
def test_ardupilot_instance_names(cal_file, instance, n):
    mag = mission_planner(export(load(cal_file(MAG)), "ardupilot", instance=instance).text)
    assert set(mag) == {f"COMPASS_{p}{n}_{a}" for p in ("OFS", "DIA", "ODI") for a in "XYZ"} | {f"COMPASS_SCALE{n}"}
    acc = mission_planner(export(load(cal_file(ACC, sensor="acc", units="mg", reference=1000.0)), "ardupilot",
                                 instance=instance).text)
    assert set(acc) == {f"INS_ACC{n}{p}_{a}" for p in ("OFFS", "SCAL") for a in "XYZ"}


@pytest.mark.parametrize("instance", [0, 1, 2, 3])
def test_px4_instance_names(cal_file, instance):
    mag = qgc(export(load(cal_file(MAG)), "px4", instance=instance).text)
    assert set(mag) == {f"CAL_MAG{instance}_{a}{p}" for p in ("OFF", "SCALE", "ODIAG") for a in "XYZ"}
    acc = qgc(export(load(cal_file(ACC, sensor="acc", units="mg", reference=1000.0)), "px4", instance=instance).text)
    assert set(acc) == {f"CAL_ACC{instance}_{a}{p}" for p in ("OFF", "SCALE") for a in "XYZ"}


def test_default_instances_are_the_targets_first(cal_file):
    assert "COMPASS_OFS_X" in export(load(cal_file(MAG)), "ardupilot").values
    assert "CAL_MAG0_XOFF" in export(load(cal_file(MAG)), "px4").values


@pytest.mark.parametrize("fmt,instance", [("ardupilot", 0), ("ardupilot", 4), ("px4", 4), ("px4", -1), ("c", 1)])
def test_an_instance_the_target_does_not_have_is_refused(cal_file, run_cli, fmt, instance):
    code, out, err = run_cli("export", cal_file(MAG), "--format", fmt, "--instance", instance)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--instance" in err


# --- units and signs ---------------------------------------------------------------------

def test_milligauss_is_ardupilots_mgauss_and_the_offset_is_added(cal_file):
    v = export(load(cal_file(NO_ANGLES)), "ardupilot").values
    assert [v[f"COMPASS_OFS_{a}"] for a in "XYZ"] == pytest.approx([0.87, 1.04, -0.25])  # −b, same numbers


def test_px4_mag_offsets_are_gauss_and_subtracted(cal_file):
    v = export(load(cal_file(NO_ANGLES)), "px4").values
    assert [v[f"CAL_MAG0_{a}OFF"] for a in "XYZ"] == pytest.approx([-0.00087, -0.00104, 0.00025])  # +b/1000


def test_microtesla_converts_to_mgauss_and_gauss(cal_file):
    p = {**NO_ANGLES, "b_x": -0.087, "b_y": -0.104, "b_z": 0.025}  # uT: 1 uT = 10 mG
    cal = load(cal_file(p, units="uT", reference=48.125))
    assert export(cal, "ardupilot").values["COMPASS_OFS_X"] == pytest.approx(0.87)
    assert export(cal, "px4").values["CAL_MAG0_XOFF"] == pytest.approx(-0.00087)


def test_mg_to_metres_per_second_squared_with_the_stated_g(cal_file):
    res = export(load(cal_file(ACC, sensor="acc", units="mg", reference=1000.0)), "ardupilot")
    assert res.values["INS_ACCOFFS_X"] == pytest.approx(-14.05 * G / 1000)  # +b: subtracted
    assert "g = 9.80665" in res.text
    px = export(load(cal_file(ACC, sensor="acc", units="mg", reference=1000.0)), "px4")
    assert px.values["CAL_ACC0_XOFF"] == pytest.approx(-14.05 * G / 1000) and "g = 9.80665" in px.text


def test_fusion_offsets_are_subtracted_before_the_matrix(cal_file):
    v = c_initialisers(export(load(cal_file(MAG)), "fusion").text)
    assert v["hardIronOffset"] == pytest.approx([-0.87, -1.04, 0.25])  # S·(m − h), h = b


def test_unit_factors():
    assert _common.factor("mG", "mGauss") == 1.0
    assert _common.factor("mG", "gauss") == pytest.approx(1e-3)
    assert _common.factor("gauss", "mG") == pytest.approx(1e3)
    assert _common.factor("nT", "mG") == pytest.approx(1e-2)
    assert _common.factor("mg", "m/s^2") == pytest.approx(G / 1000)
    assert _common.factor("m/s^2", "mg") == pytest.approx(1000 / G)
    with pytest.raises(InputError):
        _common.factor("mg", "gauss")


@pytest.mark.parametrize("fmt", ["ardupilot", "px4"])
def test_unknown_units_are_refused_with_a_hint_to_pass_units(cal_file, run_cli, fmt):
    path = cal_file(MAG, sensor=None, units=None)
    code, out, err = run_cli("export", path, "--format", fmt)
    assert code == 2 and "--units" in err and len(err.strip().splitlines()) == 1
    code, out, err = run_cli("export", path, "--format", fmt, "--units", "mG")
    assert code == 0 and ("COMPASS_OFS_X" in out or "CAL_MAG0_XOFF" in out)


def test_units_that_contradict_the_sensor_are_refused(cal_file):
    with pytest.raises(InputError, match="mag"):
        export(load(cal_file(MAG, sensor="mag", units=None)), "ardupilot", units="mg")


def test_units_cannot_relabel_a_calibration_that_has_units(cal_file, run_cli):
    code, out, err = run_cli("export", cal_file(MAG), "--format", "c", "--units", "uT")
    assert code == 2 and "the calibration is in mG" in err and out == ""


def test_c_keeps_unknown_units(cal_file):
    res = export(load(cal_file(MAG, sensor=None, units=None)), "c")
    assert "jaxcal_cal_apply" in res.text


def test_the_export_package_loads_no_jax():
    import sys

    code = "import sys, jaxcal.files.export, jaxcal._cli.export; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr


def _rot(axis, deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def test_the_rotation_angle_is_precise_for_small_angles():
    for deg in (1e-7, 1e-3, 0.36, 30.0):
        assert _common.rotation_angle_deg(_rot(1, deg) @ np.eye(3)) == pytest.approx(deg, rel=1e-6)
    r, p = _common.polar(np.diag([1.01, 0.99, 1.0]))
    assert _common.rotation_angle_deg(r) < 1e-12 and np.allclose(p, np.diag([1.01, 0.99, 1.0]))


def test_an_unconverged_or_flagged_calibration_is_exported_with_a_warning(cal_file, run_cli, tmp_path):
    rec = record(MAG, unit="SN3", flags=["weak_coverage"])
    rec["converged"], rec["reason"] = False, "not converged: the step limit was reached"
    p = tmp_path / "bad.json"
    io.save_json(p, rec)
    code, out, err = run_cli("export", p, "--format", "c")
    assert code == 0 and "did not converge (not converged: the step limit" in err and "weak_coverage" in err
    assert not any("WARNING" in n for n in export(load(cal_file()), "c").notes)
