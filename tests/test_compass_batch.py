"""`jaxcal batch INPUT --compass` (issue 15): the compass fit of many units from the batch
inputs, one row per unit (`BATCH_COLUMNS`), flags, QA thresholds, per-unit compass JSON,
and every refusal.

Compiling the vmapped fit is most of this file's time: every run that fits shares one
shape (3 fitted units of the simulator's compass protocol, the same options), so one
compiled program serves them all; the refusals are found before anything is compiled."""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcal.apps.compass import fit_compass
from jaxcal.apps.compass_batch import BATCH_COLUMNS
from jaxcal.errors import InputError
from jaxcal.files.batch_input import CompassColumns, read_batch
from jaxcal.files.compass_json import compass_from_record, load_compass
from jaxcal.sim import simulator

NOISE = {"acc": 0.9, "mag": 0.125}
COMMON = ("--compass", "--acc-reference", 1000, "--acc-noise-sd", 0.9, "--mag-noise-sd", 0.125)


def _sim(seed):
    return simulator.simulate(sensor="both", protocol="compass", seed=seed, triad_rotation_vector_deg=[0.3, -0.2, 0.3],
                              body_rotation_deg=[0.0, 1.0, -1.1])


@pytest.fixture(scope="module")
def sims():
    good = [_sim(3), _sim(4)]
    bad = _sim(5)
    mag = bad.mag.copy()
    for i in (2, 5, 9, 14):  # the field at four positions tilted by 1° (a tool nearby)
        east = np.cross(-bad.acc[i], mag[i])
        mag[i] = Rotation.from_rotvec(np.radians(1.0) * east / np.linalg.norm(east)).as_matrix() @ mag[i]
    return good + [dataclasses.replace(bad, mag=mag)]


def _columns(sims, names, edit=None):
    cols = {}
    for name, s in zip(names, sims):
        c = {"unit": np.full(len(s.acc), name, dtype=object), **s.columns()}
        c["mag_x"], c["mag_y"], c["mag_z"] = s.mag.T
        if edit:
            edit(name, c)
        for k, v in c.items():
            cols.setdefault(k, []).append(np.asarray(v))
    return {k: np.concatenate(v) for k, v in cols.items()}


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def field(sims):
    return sims[0].field.magnitude


@pytest.fixture(scope="module")
def batch_run(sims, field, tmp_path_factory):
    """The CLI on 3 units (u0, u1 good; u2 disturbed) and a fourth with a NaN reading."""
    from jaxcal.cli import main
    from jaxcal.files.io import write_csv

    d = tmp_path_factory.mktemp("cbatch")

    def nan(name, c):
        if name == "u3":
            c["acc_x"] = c["acc_x"].copy()
            c["acc_x"][7] = np.nan

    write_csv(d / "units.csv", _columns(sims + [sims[0]], ["u0", "u1", "u2", "u3"], nan))
    code = main([str(a) for a in ("batch", d / "units.csv", *COMMON, "--mag-reference", field, "--out", d / "r.csv",
                                  "--json-dir", d / "json", "--no-progress")])  # accepted, as everywhere (issue 19)
    return code, d


@pytest.mark.slow
def test_cli_rows_flags_and_exit_code(batch_run):
    code, d = batch_run
    assert code == 1  # some unit flagged
    rows = _read(d / "r.csv")
    assert list(rows[0]) == list(BATCH_COLUMNS)
    assert [r["unit"] for r in rows] == ["u0", "u1", "u2", "u3"]
    assert rows[0]["flags"] == "" and rows[1]["flags"] == ""
    assert "chi2" in rows[2]["flags"].split(";")
    assert rows[3]["flags"] == "nonfinite_input" and math.isnan(float(rows[3]["dip_deg"]))
    assert all(r["converged"] == "True" for r in rows[:3])


def test_cli_results_equal_fit_compass_per_unit(batch_run, sims, field):
    _, d = batch_run
    rows = _read(d / "r.csv")
    for k in (0, 1):
        s = sims[k]
        f = fit_compass(s.acc, s.mag, gravity=1000.0, field=field, run=s.run, noise_sd=NOISE)
        r = rows[k]
        assert float(r["dip_deg"]) == pytest.approx(math.degrees(float(f.compass.dip)), abs=1e-7)
        rot = np.degrees(np.asarray(f.compass.mag_rotation))
        body = np.degrees(np.asarray(f.compass.body_rotation))
        got = [float(r[c]) for c in ("mag_to_acc_rx_deg", "mag_to_acc_ry_deg", "mag_to_acc_rz_deg", "body_ry_deg",
                                     "body_rz_deg")]
        np.testing.assert_allclose(got, [*rot, body[1], body[2]], atol=1e-6)
        assert float(r["heading_sd_rms_deg"]) == pytest.approx(f.heading_sd_rms, rel=1e-5)
        assert float(r["heading_sd_max_deg"]) == pytest.approx(f.heading_sd_max, rel=1e-5)
        assert float(r["chi2_dof"]) == pytest.approx(f.chi2_dof, rel=1e-6)
        # The JSON is jaxcal compass --json's, with unit and flags added; the loader reads it.
        rec = load_compass(d / "json" / f"u{k}.json")
        ref = f.to_json()
        assert rec["unit"] == f"u{k}" and rec["flags"] == ""
        assert list(rec)[:len(ref)] == list(ref)
        _, theta, cov, _ = compass_from_record(rec)
        _, theta0, cov0, _ = compass_from_record(ref)
        np.testing.assert_allclose(theta, theta0, atol=1e-7)
        np.testing.assert_allclose(cov, cov0, rtol=1e-4, atol=1e-14)
        assert rec["heading_sd_deg"]["rms"] == pytest.approx(ref["heading_sd_deg"]["rms"], rel=1e-5)
    assert (d / "json" / "u2.json").exists() and not (d / "json" / "u3.json").exists()


def test_directory_input_an_unreadable_unit_and_the_heading_sd_threshold(sims, field, write_columns, run_cli, tmp_path):
    d = tmp_path / "units"
    d.mkdir()
    for k, s in enumerate(sims):
        write_columns(f"units/u{k}.csv", s.columns())
    (d / "broken.csv").write_text("acc_x,acc_y\n1,2\n")
    code, out, err = run_cli("batch", d, *COMMON, "--mag-reference", field, "--out", tmp_path / "r.csv",
                             "--max-heading-sd", 1e-3)
    assert code == 1, err
    rows = {r["unit"]: r for r in _read(tmp_path / "r.csv")}
    assert rows["broken"]["flags"] == "unreadable_input"
    assert all("heading_sd" in rows[f"u{k}"]["flags"].split(";") for k in range(3))
    assert "4 units: 0 ok, 4 flagged" in out


def test_compass_npz_input_is_read(sims, tmp_path):
    acc = np.stack([s.acc for s in sims[:2]])
    mag = np.stack([s.mag for s in sims[:2]])
    np.savez(tmp_path / "u.npz", acc=acc, mag=mag, run=np.stack([sims[0].run] * 2), unit=np.array(["a", "b"]))
    inp = read_batch(tmp_path / "u.npz", compass=CompassColumns())
    np.testing.assert_array_equal(inp.mag, mag)
    np.testing.assert_array_equal(inp.run[1], sims[0].run)
    assert list(inp.unit) == ["a", "b"] and inp.sensor == "compass"
    np.savez(tmp_path / "acc_only.npz", acc=acc)
    with pytest.raises(InputError, match="'acc' and 'mag'"):
        read_batch(tmp_path / "acc_only.npz", compass=CompassColumns())


# --- refusals (exit 2, nothing compiled) -------------------------------------------------------

@pytest.fixture
def units_csv(sims, write_columns):
    def write(edit=None, name="units.csv", which=(0, 1)):
        return write_columns(name, _columns([sims[k] for k in which], [f"u{k}" for k in which], edit))

    return write


@pytest.mark.parametrize("extra, problem", [
    (("--sensor", "acc"), "--sensor: not with --compass"),
    (("--reference", 1000), "--reference: not with --compass"),
    (("--max-rmse", 1.0), "--max-rmse: not with --compass"),
    (("--progress",), "--progress: not with --compass"),  # no bar to draw; --no-progress is accepted (batch_run)
    (("--run-column", "auto"), "--run-column auto is not in the batch"),
    (("--mag-axes", "auto"), "--mag-axes auto is not in the batch"),
    (("--dip", "igrf"), "--dip igrf"),
    (("--dip", "95"), "not an inclination"),
    (("--max-heading-sd", -1), "--max-heading-sd must be a positive"),
    (("--run-column", "pointer"), "no column 'pointer'"),
    (("--acc-noise-sd", 0.9, "--mag-noise-sd", 0.125, "--acc-noise-sd", 0.9, "--mag-noise-sd", -1),
     "--mag-noise-sd must be a positive"),
])
def test_bad_options_with_compass(units_csv, run_cli, tmp_path, extra, problem):
    code, _, err = run_cli("batch", units_csv(), *COMMON, "--mag-reference", 481.25, "--out", tmp_path / "r.csv", *extra)
    assert code == 2 and problem in err, err


def test_compass_options_need_compass_and_references(units_csv, run_cli, tmp_path):
    path = units_csv()
    code, _, err = run_cli("batch", path, "--reference", 1000, "--sensor", "acc", "--acc-reference", 1000,
                           "--out", tmp_path / "r.csv")
    assert code == 2 and "--acc-reference: only with --compass" in err
    code, _, err = run_cli("batch", path, "--compass", "--mag-reference", 481.25, "--out", tmp_path / "r.csv")
    assert code == 2 and "--compass needs --acc-reference" in err
    code, _, err = run_cli("batch", path, "--sensor", "acc", "--out", tmp_path / "r.csv")
    assert code == 2 and "--reference is required" in err
    code, _, err = run_cli("batch", path, *COMMON, "--mag-reference", "lots", "--out", tmp_path / "r.csv")
    assert code == 2 and "--mag-reference 'lots'" in err


def _cli_error(run_cli, path, tmp_path):
    code, _, err = run_cli("batch", path, *COMMON, "--mag-reference", 481.25, "--out", tmp_path / "r.csv")
    assert code == 2
    return err


def test_units_with_different_numbers_of_positions_are_refused(units_csv, run_cli, tmp_path):
    def drop(name, c):
        if name == "u1":
            for k in c:
                c[k] = c[k][:-1]

    assert "one positions structure" in _cli_error(run_cli, units_csv(drop), tmp_path)


def test_units_with_different_runs_are_refused(units_csv, run_cli, tmp_path):
    def rerun(name, c):
        if name == "u1":
            c["run"] = np.where(np.asarray(c["run"]) == 1, -1, c["run"])

    assert "different pointer runs" in _cli_error(run_cli, units_csv(rerun), tmp_path)


def test_units_with_azimuths_at_different_rows_are_refused(units_csv, run_cli, tmp_path):
    def az(name, c):
        a = np.full(len(c["acc_x"]), np.nan)
        a[3 if name == "u0" else 4] = 10.0
        c["azimuth_deg"] = a

    assert "known azimuths at different rows" in _cli_error(run_cli, units_csv(az), tmp_path)


def test_input_without_mag_columns_is_refused(units_csv, run_cli, tmp_path):
    def no_mag(name, c):
        for a in "xyz":
            del c[f"mag_{a}"]

    assert "a compass batch needs columns mag_x, mag_y, mag_z" in _cli_error(run_cli, units_csv(no_mag), tmp_path)


def test_a_position_with_two_run_labels_is_refused(units_csv, run_cli, tmp_path):
    def twice(name, c):
        for k in c:
            c[k] = np.concatenate([c[k], c[k][45:46]])
        c["run"] = np.asarray(c["run"]).copy()
        c["run"][-1] = 0  # position 45 is in run 1, its repeat says run 0

    assert "different run values" in _cli_error(run_cli, units_csv(twice), tmp_path)


def test_fit_compass_batch_refusals(sims):
    from jaxcal.apps.compass_batch import fit_compass_batch

    acc = np.stack([s.acc for s in sims[:2]])
    mag = np.stack([s.mag for s in sims[:2]])
    with pytest.raises(InputError, match="different rows"):
        az = np.full((2, acc.shape[1]), np.nan)
        az[0, 3] = 1.0
        fit_compass_batch(acc, mag, field=481.25, azimuth_deg=az)
    with pytest.raises(InputError, match="one per unit"):
        fit_compass_batch(acc, mag, field=[481.25] * 3)
    with pytest.raises(InputError, match="one label per position"):
        fit_compass_batch(acc, mag, field=481.25, run=[0, 0, 0])
    with pytest.raises(ValueError, match="dip"):
        fit_compass_batch(acc, mag, field=481.25, dip="igrf")
