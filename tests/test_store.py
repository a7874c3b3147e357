"""The calibration store: files per unit, lookup by date, drift against the CRB sd, and
`add_batch` on a real `calibrate_batch` result."""

import datetime as dt
import json
import os

import numpy as np
import pytest

from jaxcal.errors import InputError
from jaxcal.files import io, store

P = {"alpha_yx_deg": 0.2, "alpha_zx_deg": -0.6, "alpha_zy_deg": -0.1, "sf_x": 1.003, "sf_y": 1.004,
     "sf_z": 0.998, "b_x": -0.9, "b_y": -1.0, "b_z": 0.25}
SD = {"alpha_yx_deg": 0.05, "alpha_zx_deg": 0.05, "alpha_zy_deg": 0.05, "sf_x": 0.0004, "sf_y": 0.0004,
      "sf_z": 0.0004, "b_x": 0.16, "b_y": 0.16, "b_z": 0.16}


def rec(sensor="mag", **change):
    return io.calibration_record(sensor=sensor, units="mG", reference=481.25, method="lm", params={**P, **change},
                                 sigma_before=1, sigma_after=1, rmse_before=1, rmse_after=0.33, converged=True,
                                 iterations=2, n_positions=21, crb_sd=SD)


def test_add_writes_a_readable_file_with_unit_sensor_date_and_version(tmp_path):
    path = store.add(tmp_path, rec(), "SN 7/1", date="2026-03-01T10:00:00")
    assert os.path.dirname(path) == str(tmp_path / "SN_7_1")  # a serial is never a path
    obj = json.loads(open(path).read())
    assert obj["format"] == "jaxcal.store" and obj["unit"] == "SN 7/1" and obj["sensor"] == "mag"
    assert obj["date"] == "2026-03-01T10:00:00+00:00" and obj["jaxcal_version"]
    assert obj["calibration"] == rec()


def test_get_returns_the_calibration_in_force_at_a_date(tmp_path):
    store.add(tmp_path, rec(b_x=-0.9), "SN1", date="2026-01-10")
    store.add(tmp_path, rec(b_x=-0.5), "SN1", date="2026-03-10")
    assert store.get(tmp_path, "SN1").calibration["params"]["b_x"] == -0.5
    assert store.get(tmp_path, "SN1", at="2026-02-01").calibration["params"]["b_x"] == -0.9
    assert store.get(tmp_path, "SN1", at="2026-03-10").calibration["params"]["b_x"] == -0.5  # the whole day
    with pytest.raises(InputError, match="on or before"):
        store.get(tmp_path, "SN1", at="2025-12-31")
    with pytest.raises(InputError, match="no calibration of unit"):
        store.get(tmp_path, "SN2")


def test_a_unit_with_two_sensors_needs_the_sensor(tmp_path):
    store.add(tmp_path, rec("mag"), "SN1", date="2026-01-10")
    store.add(tmp_path, rec("acc"), "SN1", date="2026-01-11")
    with pytest.raises(InputError, match="--sensor"):
        store.get(tmp_path, "SN1")
    assert store.get(tmp_path, "SN1", sensor="mag").sensor == "mag"


def test_drift_is_the_change_over_the_combined_crb_sd(tmp_path):
    store.add(tmp_path, rec(), "SN1", date="2026-01-10")
    store.add(tmp_path, rec(b_x=-0.9 + 0.8), "SN1", date="2026-06-10")
    (first, none), (second, d) = store.history(tmp_path, "SN1")
    assert none is None
    assert d.change["b_x"] == pytest.approx(0.8)
    assert d.z["b_x"] == pytest.approx(0.8 / np.hypot(0.16, 0.16))
    assert d.worst == ("b_x", pytest.approx(0.8 / np.hypot(0.16, 0.16)))


def test_the_store_refuses_what_is_not_a_calibration(tmp_path, write_text):
    p = write_text("post.json", json.dumps({"format": "jaxcal.posterior"}))
    with pytest.raises(InputError, match="jaxcal.posterior"):
        store.add(tmp_path / "s", p, "SN1")
    with pytest.raises(InputError, match="unit serial"):
        store.add(tmp_path / "s", rec(), " ")


def test_the_default_directory_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXCAL_STORE", raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert store.default_dir() == str(tmp_path / "data" / "jaxcal" / "store")
    monkeypatch.delenv("XDG_DATA_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert store.default_dir() == str(tmp_path / "home" / ".local" / "share" / "jaxcal" / "store")
    monkeypatch.setenv("JAXCAL_STORE", str(tmp_path / "mine"))
    assert store.default_dir() == str(tmp_path / "mine")


def test_store_cli_add_get_list(run_cli, tmp_path, monkeypatch):
    cal = tmp_path / "mag.json"
    io.save_json(cal, rec())
    monkeypatch.setenv("JAXCAL_STORE", str(tmp_path / "st"))
    assert run_cli("store", "add", cal, "--unit", "SN9", "--date", "2026-01-01")[0] == 0
    io.save_json(cal, rec(sf_x=1.003 + 0.002))
    code, out, err = run_cli("store", "add", cal, "--unit", "SN9", "--date", "2026-02-01")
    assert code == 0 and "SN9" in out
    code, out, err = run_cli("store", "list")
    assert code == 0 and "SN9" in out and " 2 " in out
    code, out, err = run_cli("store", "list", "--unit", "SN9")
    assert code == 0 and "largest sf_x" in out and "+3.54 CRB sd" in out
    code, out, err = run_cli("store", "get", "--unit", "SN9", "--at", "2026-01-15")
    assert code == 0 and json.loads(out)["params"]["sf_x"] == 1.003
    code, out, err = run_cli("store", "get", "--unit", "SN0")
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_add_batch_stores_every_passing_unit_of_a_real_batch(tmp_path):
    from jaxcal.apps.batch import calibrate_batch
    from jaxcal.sim.simulator import simulate

    ys = [simulate(preset="adis16405-random", sensor="mag", seed=s).mag for s in (1, 2, 3)]
    ys[1] = ys[1][:5]  # too few positions: flagged, not stored
    r = calibrate_batch(ys, 481.25, unit=["A1", "A2", "A3"])
    assert list(r.ok) == [True, False, True]
    paths = store.add_batch(tmp_path, r, sensor="mag", units="mG", date=dt.datetime(2026, 5, 1, tzinfo=dt.UTC))
    assert [os.path.basename(os.path.dirname(p)) for p in paths] == ["A1", "A3"]
    got = store.get(tmp_path, "A3")
    assert got.calibration == json.loads(json.dumps(r.record(2, sensor="mag", units="mG")))
    assert got.calibration["crb_sd"]["b_x"] > 0 and got.date.year == 2026
    # the --json-dir records work too: the unit's own key, flagged ones skipped
    recs = [r.record(i, sensor="mag", units="mG") for i in (0, 2)] + [{**rec(), "unit": "X", "flags": ["weak_coverage"]}]
    assert len(store.add_batch(tmp_path / "b", recs)) == 2


def test_batch_cli_store_adds_every_passing_unit(tmp_path, run_cli):
    """`jaxcal batch --store DIR`: the units with no flag land in the store, the others not."""
    from jaxcal.sim.simulator import simulate

    rows = []
    for u, seed in (("S1", 1), ("S2", 2), ("S3", 3)):
        y = simulate(preset="adis16405-random", sensor="mag", seed=seed).mag
        if u == "S2":
            y = y[:5]  # too few positions: refused, not stored
        rows += [(u, *map(float, r)) for r in y]
    path = tmp_path / "line.csv"
    io.write_csv(path, {"unit": [r[0] for r in rows], "mag_x": [r[1] for r in rows],
                        "mag_y": [r[2] for r in rows], "mag_z": [r[3] for r in rows]})
    code, out, err = run_cli("batch", path, "--sensor", "mag", "--reference", "481.25", "--min-per-quadrant", "0",
                             "--out", tmp_path / "res.csv", "--store", tmp_path / "store")
    assert code == 1, err  # one unit refused
    assert "stored 2 passing unit(s)" in out
    assert sorted(e.unit for e in store.entries(tmp_path / "store")) == ["S1", "S3"]
    got = store.get(tmp_path / "store", "S3")
    assert got.sensor == "mag" and got.calibration["units"] == "mG" and got.calibration["converged"]
