"""`jaxcal export` beyond each target's correction formula: what a firmware's versions and
loaders do to the numbers, and what a vector export of a compass cannot hold. Transcribed
independently (here, not from jaxcal's export code) from:

- x-io Fusion v1.0.0–v1.1.2 Fusion/FusionCalibration.h `FusionCalibrationMagnetic`:
  `FusionVectorSubtract(FusionMatrixMultiplyVector(softIronMatrix, uncalibrated),
  hardIronOffset)`, i.e. S·m − h (v1.2.0 changed it to S·(m − h)).

- PX4 src/lib/sensor/calibration/Magnetometer.cpp and Accelerometer.cpp (src/lib/
  sensor_calibration/ before): after a reboot `Reset()` (offset 0, scale 1, off-diagonal 0)
  then `ParametersLoad()`, whose `set_offset`, `set_scale`, `set_offdiagonal` take a vector
  only if `Vector3f(current - new).longerThan(0.01f)`; the newest magnetometer loader is
  `set_offset(...) && set_scale(...) && set_offdiagonal(...)`.

A compass's body-frame exports (C, Fusion, JSON) are compared with `jaxcal apply` itself
(`jaxcal.apps.apply.apply_file`) on raw readings the compass model inverts.
"""

import json
import re

import numpy as np
import pytest
from test_export import (
    ACC,
    LOADABLE,
    MAG,
    _compile_and_run,
    _heading,
    angles_deg,
    c_initialisers,
    fusion_inertial,
    fusion_magnetic,
    px4_acc_correct,
    px4_mag_correct,
    qgc,
    raw_readings,
    record,
    truth,
)

from jaxcal.files import io
from jaxcal.files.export import export, load


def fusion_v1_1_magnetic(soft_iron, hard_iron, raw):
    s = np.array(soft_iron).reshape(3, 3)  # row-major FusionMatrix
    return raw @ s.T - np.array(hard_iron)


def test_fusion_names_the_offset_of_its_older_magnetic_model(tmp_path):
    p = tmp_path / "mag.json"
    io.save_json(p, record(MAG))
    res = export(load(p), "fusion")
    v = c_initialisers(res.text)
    m = re.search(r"v1\.0\.0-v1\.1\.2 computed softIronMatrix \* uncalibrated - hardIronOffset: there the offset\n"
                  r" \* is softIronMatrix \* the above, \{([^}]*)\}", res.text)
    old = [float(x.rstrip("f")) for x in m.group(1).split(",")]
    raw = raw_readings(MAG, 481.25)
    np.testing.assert_allclose(fusion_v1_1_magnetic(v["softIronMatrix"], old, raw), truth(MAG, raw), rtol=1e-6,
                               atol=1e-6 * 481.25)
    # the current model's offset in the older formula would be off by (S - I) b: the two differ
    assert not np.allclose(old, v["hardIronOffset"], rtol=0, atol=1e-4)
    assert "v1.2.0" in " ".join(res.notes)


# --- a compass: body-frame vectors against `jaxcal apply`, and what they cannot hold ------

MOUNT_90 = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # acc = P · mag, a yaw of 90°


def _compass(tmp_path, nonlinear=None, heading_offset=None, *, w_deg=(1.0, -2.0, 3.0), beta_deg=(0.0, 1.5, -2.0),
             mount=MOUNT_90, acc=ACC, mag=MAG, name="compass.json"):
    """A compass JSON whose rotations are what `jaxcal.core.compass` builds (a 90° mounting
    of the magnetometer times a small rotation, a small body alignment, unless given): the
    record `jaxcal apply` and the exports both read."""
    import jax.numpy as jnp

    from jaxcal.core import compass as cm

    w, beta = np.radians(w_deg), np.radians(beta_deg)
    r = np.asarray(cm.rotation_matrix(jnp.asarray(w))) @ np.asarray(mount, dtype=float)
    b = np.asarray(cm.rotation_matrix(jnp.asarray(beta)))
    rec = {"format": "jaxcal.compass", "version": 1,
           "acc": record(acc, sensor="acc", units="mg", reference=1000.0), "mag": record(mag),
           "mag_to_acc": {"rotation_deg": np.degrees(w).tolist(), "matrix": r.tolist()},
           "body": {"rotation_deg": np.degrees(beta).tolist(), "matrix": b.tolist(), "heading_offset_deg": heading_offset},
           "dip_deg": 66.0, "field": 481.25, "gravity": 1000.0, "nonlinear": nonlinear,
           "heading_sd_deg": {"rms": None, "max": None}, "converged": True, "method": "lm", "n_positions": 52,
           "diagnostics": {}}
    p = tmp_path / name
    io.save_json(p, rec)
    return p


def _session(tmp_path, path, n=300, seed=4):
    """Raw paired readings at random attitudes within 60° of level (the compass model's
    inverse), and what `jaxcal apply` makes of them."""
    from jaxcal.apps.apply import apply_file
    from jaxcal.core import compass as cm
    from jaxcal.files.compass_json import compass_from_record, load_compass

    c = compass_from_record(load_compass(path))[0]
    rng = np.random.default_rng(seed)
    rot = cm.euler_rotation(rng.uniform(0, 360, n), rng.uniform(-60, 60, n), rng.uniform(-60, 60, n))
    acc, mag = (np.asarray(x) for x in cm.readings(c, rot))
    csv = tmp_path / "paired.csv"
    io.write_csv(csv, {**{f"acc_{a}": acc[:, i] for i, a in enumerate("xyz")},
                       **{f"mag_{a}": mag[:, i] for i, a in enumerate("xyz")}})
    out = apply_file(path, csv)
    acc_b, mag_b = (np.column_stack([out[f"{s}_{a}"] for a in "xyz"]) for s in ("acc", "mag"))
    return acc, mag, acc_b, mag_b, out["heading_deg"]


def _firmware(fmt, res, acc, mag, tmp_path):
    """Body-frame vectors from the exported numbers, each target's own way."""
    if fmt == "c":
        return (_compile_and_run(tmp_path, res.text, "jaxcal_acc_apply", acc),
                _compile_and_run(tmp_path, res.text, "jaxcal_mag_apply", mag))
    if fmt == "fusion":
        v = c_initialisers(res.text)
        return fusion_inertial(v, acc / 1000.0) * 1000.0, fusion_magnetic(v, mag)  # Fusion's accelerometer in g
    t = {x["sensor"]: x for x in json.loads(res.text)["triads"]}
    return tuple((raw - np.array(t[s]["bias"])) @ np.array(t[s]["matrix"]).T for s, raw in (("acc", acc), ("mag", mag)))


@pytest.mark.parametrize("fmt", ["c", "fusion", "json"])
def test_a_compass_export_matches_jaxcal_apply(tmp_path, fmt):
    path = _compass(tmp_path)
    acc, mag, acc_b, mag_b, _ = _session(tmp_path, path)
    res = export(load(path), fmt)
    assert res.exact
    fa, fm = _firmware(fmt, res, acc, mag, tmp_path)
    np.testing.assert_allclose(fa, acc_b, rtol=1e-6, atol=1e-6 * 1000.0)
    np.testing.assert_allclose(fm, mag_b, rtol=1e-6, atol=1e-6 * 481.25)


CUBIC = {"acc_cubic": [-0.0065, -0.0007, 0.0021], "mag_cubic": [-0.0009, -0.0030, -0.0013],
         "form": "y + c * y**3 / reference**2, per axis, after the SEM"}


@pytest.mark.parametrize("fmt", ["c", "fusion", "json"])
def test_a_compass_with_cubic_terms_and_a_heading_offset_is_not_called_exact(tmp_path, fmt, run_cli):
    """(It was: the cubic terms of `jaxcal compass --nonlinear` and the heading offset were
    left out silently.) The reported heading and tilt errors bound what the exported
    vectors give against `jaxcal apply`'s."""
    path = _compass(tmp_path, nonlinear=CUBIC, heading_offset=0.8)
    acc, mag, acc_b, mag_b, heading = _session(tmp_path, path)
    res = export(load(path), fmt)
    cubic, offset = res.losses
    assert cubic.what == "cubic" and cubic.value == pytest.approx(0.0065)
    assert offset.what == "heading_offset" and offset.value == pytest.approx(0.8) and "add it" in offset.text
    bound = float(re.search(r"heading up to ([0-9.]+) deg \(inclination 66 deg, the compass's dip\)", cubic.text).group(1))
    tilt = float(re.search(r"worst-case tilt error ([0-9.]+) deg", cubic.text).group(1))
    fa, fm = _firmware(fmt, res, acc, mag, tmp_path)
    err = (_heading(fa, fm) - _heading(acc_b, mag_b) + 180) % 360 - 180
    assert 0.5 * bound < np.abs(err).max() <= 1.02 * bound + 1e-4
    assert angles_deg(fa, acc_b).max() <= 1.01 * tilt + 1e-4
    # apply's heading has the offset in it; the vectors do not
    np.testing.assert_allclose((heading - _heading(acc_b, mag_b) + 180) % 360 - 180, 0.8, atol=1e-6)
    code, _, err_text = run_cli("export", path, "--format", fmt, "--strict")
    assert code == 2 and "cubic" in err_text and len(err_text.strip().splitlines()) == 1


# --- PX4's loader: what it takes of the parameter file after a reboot ---------------------

def px4_after_reboot(p, sensor, i=0):
    """The parameters PX4 applies after a reboot (the worst case of the loaders above)."""
    s = "MAG" if sensor == "mag" else "ACC"

    def vec(what):
        return np.array([p[f"CAL_{s}{i}_{a}{what}"] for a in "XYZ"])

    def longer_than(v, x):  # matrix::Vector::longerThan
        return float(np.dot(v, v)) > x * x

    off, scale, odiag = np.zeros(3), np.ones(3), np.zeros(3)
    if longer_than(off - vec("OFF"), 0.01):
        off = vec("OFF")
    took_scale = longer_than(scale - vec("SCALE"), 0.01)
    if took_scale:
        scale = vec("SCALE")
    if sensor == "mag" and took_scale and longer_than(odiag - vec("ODIAG"), 0.01):
        odiag = vec("ODIAG")
    out = {f"CAL_{s}{i}_{a}OFF": off[k] for k, a in enumerate("XYZ")}
    out.update({f"CAL_{s}{i}_{a}SCALE": scale[k] for k, a in enumerate("XYZ")})
    if sensor == "mag":
        out.update({f"CAL_{s}{i}_{a}ODIAG": odiag[k] for k, a in enumerate("XYZ")})
    return out


def _attitudes(n=400, seed=5, inc=66.0):
    from jaxcal.sim.simulator import rotation

    rng = np.random.default_rng(seed)
    c = rotation(rng.uniform(0, 360, n), rng.uniform(-60, 60, n), rng.uniform(-60, 60, n))  # body to NED
    m_n = np.array([np.cos(np.radians(inc)), 0, np.sin(np.radians(inc))])
    return np.einsum("kji,j->ki", c, m_n), np.einsum("kji,j->ki", c, np.array([0, 0, -1.0]))


def test_px4_reports_the_calibration_its_loader_would_not_take(tmp_path):
    """The bundled session's magnetometer (scales within 0.005 of 1, off-diagonals within
    0.006 of 0, offsets 1.4 mG): PX4 would keep the identity after a reboot; the loss says
    so and bounds the heading that costs."""
    from jaxcal.core import model

    p = tmp_path / "mag.json"
    io.save_json(p, record(MAG))
    res = export(load(p), "px4", instance=2, inclination=66)
    rotation, threshold = res.losses
    assert rotation.what == "rotation" and threshold.what == "px4_load_threshold"
    assert "*OFF" in threshold.text and "*SCALE" in threshold.text and "*ODIAG" in threshold.text
    bound = float(re.search(r"heading up to ([0-9.]+) deg", threshold.text).group(1))
    m, f = _attitudes()
    y = 481.25 * m
    raw = np.asarray(model.invert(model.from_dict(MAG), y))
    loaded = px4_after_reboot(qgc(res.text), "mag", 2)
    assert loaded["CAL_MAG2_XSCALE"] == 1.0 and loaded["CAL_MAG2_XODIAG"] == 0.0
    fw = px4_mag_correct(loaded, raw / 1000.0, 2)
    err = (_heading(f, fw) - _heading(f, y) + 180) % 360 - 180
    assert 0.5 * bound < np.abs(err).max() <= 1.02 * bound + 1e-4
    assert np.abs(err).max() > 3 * rotation.value  # more than the rotation the symmetric matrix drops


def test_px4_takes_a_calibration_far_from_identity(tmp_path):
    p = tmp_path / "mag.json"
    io.save_json(p, record(LOADABLE))
    res = export(load(p), "px4")
    assert res.exact and px4_after_reboot(qgc(res.text), "mag") == pytest.approx(qgc(res.text))


def test_px4_accelerometer_scale_within_the_threshold_is_reported(tmp_path):
    from jaxcal.core import model

    p = tmp_path / "acc.json"
    io.save_json(p, record(ACC, sensor="acc", units="mg", reference=1000.0))
    res = export(load(p), "px4", inclination=66)
    cross, threshold = res.losses
    assert cross.what == "cross_axis" and threshold.what == "px4_load_threshold" and "*SCALE" in threshold.text and "*OFF" not in threshold.text
    tilt = float(re.search(r"off by up to ([0-9.]+) deg", threshold.text).group(1))
    bound = float(re.search(r"heading up to ([0-9.]+) deg", threshold.text).group(1))
    m, f = _attitudes()
    raw = np.asarray(model.invert(model.from_dict(ACC), 1000.0 * f)) * 9.80665 / 1000.0  # m/s^2
    fw = px4_acc_correct(px4_after_reboot(qgc(res.text), "acc"), raw)
    err = (_heading(fw, m) - _heading(f, m) + 180) % 360 - 180
    assert 0.5 * bound < np.abs(err).max() <= 1.02 * bound + 1e-4
    assert angles_deg(fw, f).max() <= 1.01 * tilt + 1e-4
