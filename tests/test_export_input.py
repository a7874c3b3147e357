"""`jaxcal export` on bad input (one line, exit 2) and on compass calibrations (the
contract of issue 15, hand-made here). The firmware transcriptions are in test_export.py."""

import json

import numpy as np
import pytest
from test_export import (
    ACC,
    MAG,
    _compile_and_run,
    _rot,
    c_initialisers,
    fusion_inertial,
    fusion_magnetic,
    raw_readings,
    record,
    truth,
)

from jaxcal.errors import InputError
from jaxcal.files.export import FORMATS, export, load


@pytest.fixture
def cal_file(tmp_path):
    from jaxcal.files import io

    def make(params=MAG, name="cal.json", **kw):
        p = tmp_path / name
        io.save_json(p, record(params, **kw))
        return p

    return make


# --- bad input ---------------------------------------------------------------------------

def _one_line_exit_2(run_cli, *args):
    code, out, err = run_cli(*args)
    assert code == 2, (code, out, err)
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    return err


def test_a_posterior_json_is_refused(run_cli, write_text):
    p = write_text("post.json", json.dumps({"format": "jaxcal.posterior", "mean": {}}))
    assert "posterior" in _one_line_exit_2(run_cli, "export", p, "--format", "c")


def test_a_batch_csv_is_refused(run_cli, write_text):
    p = write_text("results.csv", "unit,method,converged\nSN1,lm,True\n")
    assert "batch results CSV" in _one_line_exit_2(run_cli, "export", p, "--format", "json")


def test_a_positions_csv_is_refused(run_cli, write_text):
    p = write_text("pos.csv", "x,y,z\n1,2,3\n")
    assert "not a calibration" in _one_line_exit_2(run_cli, "export", p, "--format", "px4")


def test_an_unknown_json_format_is_refused(run_cli, write_text):
    p = write_text("x.json", json.dumps({"format": "something.else"}))
    assert "something.else" in _one_line_exit_2(run_cli, "export", p, "--format", "c")


def test_an_unknown_target_is_refused(cal_file, run_cli):
    _one_line_exit_2(run_cli, "export", cal_file(), "--format", "betaflight")
    with pytest.raises(InputError, match="unknown export format"):
        export(load(cal_file()), "betaflight")


def test_a_missing_file_is_refused(run_cli, tmp_path):
    assert "no such file" in _one_line_exit_2(run_cli, "export", tmp_path / "none.json", "--format", "c")


def test_the_registry_names_the_cli_choices():
    assert set(FORMATS) == {"ardupilot", "px4", "c", "fusion", "json"}
    for m in FORMATS.values():
        assert m.__doc__ and m.DESCRIPTION and isinstance(m.INSTANCES, tuple)


# --- compass calibrations (contract of issue 15) -----------------------------------------

@pytest.fixture
def compass_file(tmp_path):
    r = _rot(2, 0.5) @ _rot(0, -0.3)
    b = _rot(1, 1.5)
    obj = {"format": "jaxcal.compass", "version": 1,
           "acc": record(ACC, sensor="acc", units="mg", reference=1000.0), "mag": record(MAG),
           "mag_to_acc": {"rotation_deg": [-0.3, 0.0, 0.5], "matrix": r.tolist()},
           "body": {"rotation_deg": [0.0, 1.5, 0.0], "matrix": b.tolist()},
           "dip_deg": 65.9, "field": 481.25, "nonlinear": None, "heading_sd_deg": {"rms": 0.1, "max": 0.2},
           "converged": True, "method": "lm", "n_positions": 36, "diagnostics": {}}
    p = tmp_path / "compass.json"
    p.write_text(json.dumps(obj))
    return p, r, b


@pytest.mark.parametrize("fmt,names", [("ardupilot", ("COMPASS_OFS_X", "INS_ACCOFFS_X")),
                                       ("px4", ("CAL_MAG0_XOFF", "CAL_ACC0_XOFF"))])
def test_a_compass_exports_both_sensors_to_ardupilot_and_px4(compass_file, run_cli, fmt, names):
    """(It was refused, exit 2: ArduPilot and PX4 were sensor-only targets; every target now
    takes a compass. Its loss against `jaxcal apply`: test_export_compass.py.)"""
    code, out, err = run_cli("export", compass_file[0], "--format", fmt)
    assert code == 0 and all(n in out for n in names)
    assert f"{fmt}: DROPPED all of it together" in err


def test_a_compass_exports_to_fusion_in_the_body_frame(compass_file):
    path, r, b = compass_file
    v = c_initialisers(export(load(path), "fusion").text)
    mag_raw, acc_raw = raw_readings(MAG, 481.25), raw_readings(ACC, 1000.0, seed=1)
    np.testing.assert_allclose(fusion_magnetic(v, mag_raw), truth(MAG, mag_raw) @ (b @ r).T, rtol=1e-6, atol=1e-6 * 481.25)
    np.testing.assert_allclose(fusion_inertial(v, acc_raw / 1000.0) * 1000.0, truth(ACC, acc_raw) @ b.T, rtol=1e-6,
                               atol=1e-6 * 1000)


def test_a_compass_c_header_compiles_and_gives_body_frame_vectors(compass_file, tmp_path):
    path, r, b = compass_file
    res = export(load(path), "c")
    raw = raw_readings(MAG, 481.25)
    out = _compile_and_run(tmp_path, res.text, "jaxcal_mag_apply", raw)
    np.testing.assert_allclose(out, truth(MAG, raw) @ (b @ r).T, rtol=1e-6, atol=1e-6 * 481.25)
    assert "jaxcal_acc_apply" in res.text


def test_a_compass_with_a_bad_rotation_is_refused(compass_file, tmp_path):
    obj = json.loads(compass_file[0].read_text())
    obj["body"]["matrix"] = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(obj))
    with pytest.raises(InputError, match="not a rotation"):
        load(p)


def test_a_compass_missing_a_contract_key_is_refused(compass_file, tmp_path):
    obj = json.loads(compass_file[0].read_text())
    del obj["mag_to_acc"]
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(obj))
    with pytest.raises(InputError, match="mag_to_acc"):
        load(p)




def test_a_compass_whose_accelerometer_has_no_units_is_refused_by_fusion(compass_file, tmp_path):
    obj = json.loads(compass_file[0].read_text())
    obj["acc"]["units"] = None
    p = tmp_path / "c.json"
    p.write_text(json.dumps(obj))
    with pytest.raises(InputError, match="Fusion needs"):
        export(load(p), "fusion")
    assert export(load(p), "c").exact  # C keeps the calibration's units


# --- calibrations of raw counts (`--input-units counts`) ------------------------------------

COUNTS = {**ACC, "sf_x": 0.00241, "sf_y": 0.00243, "sf_z": 0.00242, "b_x": 33123.0, "b_y": 33275.0, "b_z": 32364.0}


def test_a_calibration_of_counts_converts_its_output_not_its_readings(cal_file):
    cal = load(cal_file(COUNTS, sensor="acc", units="m/s^2", reference=9.81744, input_units="counts"))
    raw = raw_readings(COUNTS, 9.81744, n=50)  # counts
    mg = cal.in_units("mg")
    np.testing.assert_allclose(mg.bias, cal.bias)  # the readings are still counts
    np.testing.assert_allclose((raw - mg.bias) @ mg.matrix.T, truth(COUNTS, raw) * 1000 / 9.80665, rtol=1e-12)
    # a calibration of readings in m/s^2 scales its bias instead
    phys = load(cal_file(ACC, sensor="acc", units="m/s^2", reference=9.81744, name="p.json")).in_units("mg")
    np.testing.assert_allclose(phys.bias, np.array([ACC[f"b_{a}"] for a in "xyz"]) * 1000 / 9.80665)


@pytest.mark.parametrize("fmt", ["ardupilot", "px4"])
def test_ardupilot_and_px4_refuse_a_calibration_of_counts(cal_file, run_cli, fmt):
    path = cal_file(COUNTS, sensor="acc", units="m/s^2", reference=9.81744, input_units="counts")
    err = _one_line_exit_2(run_cli, "export", str(path), "--format", fmt)
    assert "maps raw counts to m/s^2" in err and "--format c, fusion or json" in err


def test_the_c_header_of_a_calibration_of_counts_takes_counts(cal_file, run_cli, tmp_path):
    path = cal_file(COUNTS, sensor="acc", units="m/s^2", reference=9.81744, input_units="counts")
    code, out, err = run_cli("export", str(path), "--format", "c")
    assert code == 0, err
    raw = raw_readings(COUNTS, 9.81744, n=20)
    got = _compile_and_run(tmp_path, out, "jaxcal_acc_apply", raw)
    # float32: a reading of 33 000 counts is held to 0.002 counts (5e-6 m/s^2 after the scale)
    np.testing.assert_allclose(got, truth(COUNTS, raw), rtol=1e-6, atol=2e-5)
