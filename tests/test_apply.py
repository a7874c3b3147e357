"""`jaxcal apply`: `jaxcal.core.model.apply` on every row of a file, rows kept in order."""

import csv
import json

import numpy as np
import pytest

from jaxcal.core import model
from jaxcal.files import io

MAG = {"alpha_yx_deg": 0.2323, "alpha_zx_deg": -0.6728, "alpha_zy_deg": -0.0817, "sf_x": 1.0033,
       "sf_y": 1.0036, "sf_z": 0.9981, "b_x": -0.87, "b_y": -1.04, "b_z": 0.25}


@pytest.fixture
def cal(tmp_path):
    p = tmp_path / "mag.json"
    io.save_json(p, io.calibration_record(sensor="mag", units="mG", reference=481.25, method="lm", params=MAG,
                                          sigma_before=1, sigma_after=1, rmse_before=1, rmse_after=1,
                                          converged=True, iterations=1, n_positions=21))
    return p


def _read(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def test_apply_writes_model_apply_of_every_row(cal, run_cli, write_columns, tmp_path):
    rng = np.random.default_rng(0)
    raw = rng.normal(0, 300, (7, 3))
    src = write_columns("rec.csv", {"t": np.arange(7) * 0.01, "position": [0, 0, 1, 1, 2, 2, 2],
                                    "acc_x": np.zeros(7), "acc_y": np.zeros(7), "acc_z": np.zeros(7),
                                    "mag_x": raw[:, 0], "mag_y": raw[:, 1], "mag_z": raw[:, 2]})
    out = tmp_path / "out.csv"
    code, stdout, err = run_cli("apply", cal, src, "--out", out)
    assert code == 0 and "7 rows" in stdout
    header, rows = _read(out)
    assert header == ["t", "position", "mag_x", "mag_y", "mag_z"]
    got = np.array([[float(x) for x in r[2:]] for r in rows])
    np.testing.assert_array_equal(got, np.asarray(model.apply(model.from_dict(MAG), raw)))
    assert [r[1] for r in rows] == ["0", "0", "1", "1", "2", "2", "2"]  # not averaged


def test_apply_uses_x_y_z_columns_and_keeps_a_nan_row(cal, run_cli, write_text, tmp_path):
    src = write_text("p.csv", "x,y,z\n1,2,3\nnan,0,0\n")
    out = tmp_path / "out.csv"
    assert run_cli("apply", cal, src, "--out", out)[0] == 0
    header, rows = _read(out)
    assert header == ["x", "y", "z"] and rows[1][0] == "nan"


def test_apply_refuses_a_file_without_the_sensor_columns(cal, run_cli, write_text, tmp_path):
    src = write_text("p.csv", "acc_x,acc_y,acc_z\n1,2,3\n")
    code, out, err = run_cli("apply", cal, src, "--out", tmp_path / "o.csv")
    assert code == 2 and "mag" in err and len(err.strip().splitlines()) == 1


def test_apply_refuses_a_posterior(run_cli, write_text, tmp_path):
    post = write_text("post.json", json.dumps({"format": "jaxcal.posterior"}))
    src = write_text("p.csv", "x,y,z\n1,2,3\n")
    code, out, err = run_cli("apply", post, src, "--out", tmp_path / "o.csv")
    assert code == 2 and "posterior" in err


def test_a_compass_on_a_file_without_both_sensors_is_refused(run_cli, write_text, tmp_path, cal):
    """(The compass itself is applied in tests/test_compass.py, on a fitted compass.)"""
    rec = json.loads(cal.read_text())
    acc = {**rec, "sensor": "acc", "units": "mg", "reference": 1000.0}
    comp = {"format": "jaxcal.compass", "version": 1, "acc": acc, "mag": rec,
            "mag_to_acc": {"rotation_deg": [0, 0, 0], "matrix": np.eye(3).tolist()},
            "body": {"rotation_deg": [0, 0, 0], "matrix": np.eye(3).tolist()},
            "dip_deg": 60.0, "field": 481.25, "nonlinear": None, "heading_sd_deg": {"rms": None, "max": None},
            "converged": True, "method": "lm", "n_positions": 36, "diagnostics": {}}
    p = write_text("c.json", json.dumps(comp))
    src = write_text("p.csv", "mag_x,mag_y,mag_z\n4,5,6\n")
    code, out, err = run_cli("apply", p, src, "--out", tmp_path / "o.csv")
    assert code == 2 and "needs columns acc_x, acc_y, acc_z" in err
