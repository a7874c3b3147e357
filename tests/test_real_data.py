"""Real data as it comes (issue 14): hard iron larger than the field, readings in raw
counts, geometry too weak to determine the nine parameters (refused, or MAP-fitted with the
data sheet's prior), in `calibrate`, the batch, the posterior and the CLI."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import jaxcal
from jaxcal.apps import checks
from jaxcal.apps.batch import BIT, FLAGS, calibrate_batch
from jaxcal.core import model
from jaxcal.errors import InputError
from jaxcal.sim import simulator

from _problems import poorly_conditioned

FIELD = 481.25


def _quiet(f, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return f(*a, **kw)


def hard_iron(seed=3):
    """A magnetometer with hard iron ≈ 2 × the field (|b| ≈ 930 mG; raw median |y| ≈ 1100 mG)."""
    t = model.from_dict(dict(alpha_yx_deg=0.1, alpha_zx_deg=-0.2, alpha_zy_deg=0.15, sf_x=1.01, sf_y=0.99,
                             sf_z=1.005, b_x=620.0, b_y=-500.0, b_z=450.0))
    return simulator.simulate(sensor="mag", protocol="paper", positions=36, seed=seed, params={"mag": t})


def near_vertical(seed=0, tilt_deg=5.0, n=36):
    """A magnetometer turned about the vertical with small tilts (singular value ratio ≈ 0.1)."""
    rng = np.random.default_rng(seed)
    C = simulator.rotation(rng.uniform(0, 360, n), rng.normal(0, tilt_deg, n), rng.normal(0, tilt_deg, n))
    return simulator.simulate(preset="adis16405-random", sensor="mag", rotations=C, seed=seed)


def cap(seed=0, deg=25.0, n=36):
    """An accelerometer with pitch and roll within ±`deg`."""
    rng = np.random.default_rng(seed)
    C = simulator.rotation(rng.uniform(0, 360, n), rng.uniform(-deg, deg, n), rng.uniform(-deg, deg, n))
    return simulator.simulate(preset="adis16405-random", sensor="acc", rotations=C, seed=seed)


def _counts(y_mg, seed=0):
    """Accelerometer readings in ADC counts: 3.33 mg/LSB and offsets near 32 768."""
    off = 32768 + np.random.default_rng(seed).uniform(-300, 300, 3)
    return y_mg / 3.33 + off


# --- 1. the reference check on the fitted radius ---------------------------------------------

def test_hard_iron_twice_the_field_calibrates_with_the_true_reference():
    sim = hard_iron()
    y = sim.mag
    assert np.median(np.linalg.norm(y, axis=1)) > 2 * FIELD  # the old median check refused this
    res = _quiet(jaxcal.calibrate, y, FIELD, noise_sd=sim.noise_sd["mag"] / 10)
    assert res.converged
    err = (np.asarray(model.to_vector(res.params)) - np.asarray(model.to_vector(sim.truth["mag"])))
    sd = np.array(list(res.crb_sd.values())) / model.JSON_SCALE
    assert np.all(np.abs(err) <= 5 * sd)


def test_a_physically_wrong_reference_is_still_refused_on_the_fitted_radius():
    y = hard_iron().mag
    with pytest.raises(InputError, match="both look like mG"):
        jaxcal.calibrate(y, 650.0)  # a field 35 % too strong (the wrong place, or another unit)


def test_reference_message_names_the_units_of_data_and_reference():
    y = hard_iron().mag
    with pytest.raises(InputError) as e:
        jaxcal.calibrate(y, FIELD / 1000)
    msg = str(e.value)
    assert "radius of the sphere fitted to the data is 48" in msg
    assert "data look like mG" in msg and "reference like gauss" in msg and "--input-units counts" in msg
    # a radius that is |g| or the field in no unit (an HMC5883L's counts at some gain) is said to be counts
    with pytest.raises(InputError) as e:
        jaxcal.calibrate(y * 189.6 / FIELD, 47.8)
    msg = str(e.value)
    assert "data look like raw counts" in msg and "reference like µT" in msg and "--input-units counts" in msg


def test_sphere_fits_vectorised_with_a_mask():
    a, b = hard_iron(3).mag, hard_iron(4).mag
    y = np.stack([a, b])
    y[1, 30:] = np.nan
    mask = np.ones((2, 36), bool)
    mask[1, 30:] = False
    c, r = checks.sphere_fits(y, mask)
    c1, r1 = checks.sphere_fits(b[:30])
    np.testing.assert_allclose(r[1], r1, rtol=1e-12)
    np.testing.assert_allclose(c[0], checks.sphere_fits(a)[0], rtol=1e-12)
    assert abs(r[0] - FIELD) < 0.02 * FIELD
    _, r = checks.sphere_fits(np.zeros((1, 5, 3)))
    assert np.isnan(r[0])


def test_batch_checks_the_fitted_radius_like_calibrate():
    good = hard_iron().mag
    r = calibrate_batch([good, good / 1000], FIELD)
    assert r.flag_names(0) == [] or r.flag_names(0) == ["weak_coverage"]
    assert "reference_mismatch" in r.flag_names(1) and "reference like mG" in r.reason(1)
    single = _quiet(jaxcal.calibrate, good, FIELD)
    v = np.asarray(model.to_vector(single.params))
    assert np.abs((r.vector[0] - v) / np.r_[np.ones(6), np.full(3, FIELD)]).max() <= 1e-10


# --- 2. counts ------------------------------------------------------------------------------

def test_counts_give_the_calibrated_vectors_of_the_same_data_in_mg():
    sim = simulator.simulate(preset="adis16405-random", sensor="acc", seed=7)
    y_mg = sim.acc
    y_c = _counts(y_mg)
    with pytest.raises(InputError, match="input_units='counts'"):
        jaxcal.calibrate(y_c, 1000.0)
    mg = _quiet(jaxcal.calibrate, y_mg, 1000.0)
    c = _quiet(jaxcal.calibrate, y_c, 1000.0, input_units="counts")
    assert c.converged and c.input_units == "counts"
    out_mg = np.asarray(model.apply(mg.params, y_mg))
    out_c = np.asarray(model.apply(c.params, y_c))
    assert np.abs(out_c - out_mg).max() <= 1e-6 * 1000
    d = model.to_dict(c.params)
    assert abs(d["sf_x"] - 3.33 * model.to_dict(mg.params)["sf_x"]) < 1e-6
    assert 32000 < d["b_x"] < 33500
    assert c.sigma_after == pytest.approx(mg.sigma_after, rel=1e-6)
    rec = c.to_json(sensor="acc", units="mg")
    assert rec["input_units"] == "counts" and rec["units"] == "mg" and rec["reference"] == 1000.0


def test_counts_options_are_checked():
    y = _counts(simulator.simulate(sensor="acc", seed=1).acc)
    with pytest.raises(InputError, match="input_units must be"):
        jaxcal.calibrate(y, 1000.0, input_units="lsb")
    with pytest.raises(InputError, match="prior"):
        jaxcal.calibrate(y, 1000.0, input_units="counts", prior="datasheet", sensor="acc")


def test_cli_counts_then_apply_gives_mg(write_columns, run_cli, tmp_path):
    sim = simulator.simulate(preset="adis16405-random", sensor="acc", seed=8)
    y = _counts(sim.acc)
    path = write_columns("counts.csv", {"acc_x": y[:, 0], "acc_y": y[:, 1], "acc_z": y[:, 2]})
    code, _, err = run_cli("calibrate", path, "--reference", "1000")
    assert code == 2 and "--input-units counts" in err
    out = tmp_path / "c.json"
    code, stdout, _ = run_cli("calibrate", path, "--reference", "1000", "--input-units", "counts", "--json", out)
    assert code == 0 and "readings in counts" in stdout and "mg/counts" in stdout
    rec = json.loads(out.read_text())
    assert rec["input_units"] == "counts" and rec["units"] == "mg"
    cal = model.from_dict(rec["params"])
    norms = np.linalg.norm(np.asarray(model.apply(cal, y)), axis=1)
    assert np.abs(norms - 1000).max() < 5  # mg, to the noise


@pytest.mark.parametrize("reference, unit", [(9.80665, "m/s^2"), (1.0, "g"), (1000.0, "mg")])
def test_the_unit_of_a_counts_calibration_is_the_one_its_reference_is_in(write_columns, run_cli, tmp_path,
                                                                         reference, unit):
    # IMU-TK's users give |g| in m/s^2 with counts; the acc_* columns' mg convention says nothing then
    sim = simulator.simulate(preset="adis16405-random", sensor="acc", seed=8)
    y = _counts(sim.acc)
    path = write_columns("counts.csv", {"acc_x": y[:, 0], "acc_y": y[:, 1], "acc_z": y[:, 2]})
    out = tmp_path / "c.json"
    code, stdout, err = run_cli("calibrate", path, "--reference", str(reference), "--input-units", "counts",
                                "--json", out)
    assert code == 0, err
    assert f"reference {reference:g} {unit}, readings in counts" in stdout and f"{unit}/counts" in stdout
    rec = json.loads(out.read_text())
    assert rec["units"] == unit
    norms = np.linalg.norm(np.asarray(model.apply(model.from_dict(rec["params"]), y)), axis=1)
    assert np.abs(norms / reference - 1).max() < 5e-3


def test_a_reference_in_no_known_unit_leaves_a_counts_calibration_without_one(write_columns, run_cli, tmp_path):
    sim = simulator.simulate(preset="adis16405-random", sensor="acc", seed=8)
    y = _counts(sim.acc)
    path = write_columns("counts.csv", {"acc_x": y[:, 0], "acc_y": y[:, 1], "acc_z": y[:, 2]})
    out = tmp_path / "c.json"
    code, _, err = run_cli("calibrate", path, "--reference", "5", "--input-units", "counts", "--json", out)
    assert code == 0 and "is not the size of |g| or of the Earth's field" in err and "--units" in err
    assert json.loads(out.read_text())["units"] is None
    code, _, err = run_cli("calibrate", path, "--reference", "5", "--input-units", "counts", "--units", "g",
                           "--json", out)
    assert code == 0 and "--units" not in err  # said: no note
    assert json.loads(out.read_text())["units"] == "g"


def test_acc_columns_in_m_per_s2_are_labelled_m_per_s2_with_a_note(write_columns, run_cli, tmp_path):
    y = simulator.simulate(preset="adis16405-random", sensor="acc", seed=8).acc * 9.80665 / 1000
    path = write_columns("ms2.csv", {"acc_x": y[:, 0], "acc_y": y[:, 1], "acc_z": y[:, 2]})
    out = tmp_path / "c.json"
    code, stdout, err = run_cli("calibrate", path, "--reference", "9.80665", "--json", out)
    assert code == 0 and "not in the mg of the acc_* columns" in err
    assert "reference 9.80665 m/s^2" in stdout and json.loads(out.read_text())["units"] == "m/s^2"
    # mg data with the mg reference: no note, the columns' unit
    path = write_columns("mg.csv", {"acc_x": y[:, 0] * 1000 / 9.80665, "acc_y": y[:, 1] * 1000 / 9.80665,
                                    "acc_z": y[:, 2] * 1000 / 9.80665})
    code, _, err = run_cli("calibrate", path, "--reference", "1000", "--json", out)
    assert code == 0 and "note" not in err and json.loads(out.read_text())["units"] == "mg"


# --- 3. identifiability ---------------------------------------------------------------------

def test_near_vertical_turns_are_refused_with_the_parameters_and_the_motion():
    sim = near_vertical()
    y = sim.mag
    c = y - y.mean(0)
    sv = np.linalg.svd(c, compute_uv=False)
    assert 0.05 < sv[2] / sv[0] < 0.15  # above the planarity limit: the old check let it through
    with pytest.raises(InputError) as e:
        jaxcal.calibrate(y, FIELD)
    msg = str(e.value)
    assert "do not determine" in msg and "b_z" in msg and "z axis" in msg and "--prior datasheet" in msg
    # in counts the data sheet's prior (mg / mG) cannot apply: the refusal does not offer it
    with pytest.raises(InputError) as e:
        jaxcal.calibrate(_counts(y), FIELD, input_units="counts")
    msg = str(e.value)
    assert "do not determine" in msg and "b_z" in msg and "z axis" in msg and "prior" not in msg


def test_a_25_degree_cap_is_refused():
    sim = cap()
    with pytest.raises(InputError, match="do not determine.*b_z"):
        jaxcal.calibrate(sim.acc, 1000.0)


@pytest.mark.parametrize("make,sensor", [(near_vertical, "mag"), (cap, "acc")])
def test_datasheet_prior_gives_a_plausible_map_with_the_prior_dominated_parameters(make, sensor):
    sim = make()
    y, ref = getattr(sim, sensor), sim.reference[sensor]
    res = _quiet(jaxcal.calibrate, y, ref, prior="datasheet", sensor=sensor)
    assert res.prior == "datasheet" and res.converged
    dom = res.diagnostics["prior_dominated"]
    assert "b_z" in dom and "sf_z" in dom
    v = np.asarray(model.to_vector(res.params))
    truth = np.asarray(model.to_vector(sim.truth[sensor]))
    ds = simulator.DATASHEET[sensor]
    assert np.degrees(np.abs(v[:3] - truth[:3])).max() < 3 * ds["nonorth_deg"]
    assert np.abs(v[3:6] - truth[3:6]).max() < 0.05
    assert np.abs(v[6:] - truth[6:]).max() < 3 * ds["bias_sd"]
    rec = res.to_json(sensor=sensor)
    assert rec["prior"] == "datasheet" and rec["estimate"] == "map" and "b_z" in rec["diagnostics"]["prior_dominated"]
    assert any("prior-dominated" in w for w in rec["diagnostics"]["warnings"])


def test_prior_needs_the_sensor():
    with pytest.raises(InputError, match="sensor"):
        jaxcal.calibrate(near_vertical().mag, FIELD, prior="datasheet")
    with pytest.raises(InputError, match="prior must be"):
        jaxcal.calibrate(near_vertical().mag, FIELD, prior="flat")


def test_a_determined_problem_ignores_the_prior():
    sim = simulator.simulate(preset="adis16405-random", sensor="acc", seed=2)
    a = _quiet(jaxcal.calibrate, sim.acc, 1000.0)
    b = _quiet(jaxcal.calibrate, sim.acc, 1000.0, prior="datasheet", sensor="acc")
    assert b.prior is None and model.to_dict(a.params) == model.to_dict(b.params)


def test_still_determined_caps_calibrate_and_report_identifiability():
    """The ±40° caps of the engine tests (ten seeds) stay calibrations (worst CRB/range 1.4)."""
    for seed in range(14, 24):
        res = _quiet(jaxcal.calibrate, poorly_conditioned(seed).acc, 1000.0)
        ident = res.diagnostics["identifiability"]
        assert ident["not_determined"] == [] and max(ident["crb_over_range_after"].values()) < 3
    res = _quiet(jaxcal.calibrate, simulator.simulate(sensor="mag", seed=1).mag, FIELD)
    assert max(res.diagnostics["identifiability"]["crb_over_range_after"].values()) < 0.1


def test_implausible_fits_are_named():
    centre, radius = np.zeros(3), 1000.0
    assert checks.implausible(np.r_[0, 0, 0, 1, 1, 1, 0, 0, 0.0], centre, radius) == []
    assert "angle" in checks.implausible(np.r_[0.9, 0, 0, 1, 1, 1, 0, 0, 0.0], centre, radius)[0]
    assert "scale factors" in checks.implausible(np.r_[0, 0, 0, 1, 1, 0.2, 0, 0, 0.0], centre, radius)[0]
    assert "bias" in checks.implausible(np.r_[0, 0, 0, 1, 1, 1, 0, 0, 3000.0], centre, radius)[0]
    assert "not finite" in checks.implausible(np.full(9, np.nan), centre, radius)[0]


def test_cli_refuses_weak_geometry_with_exit_2_or_fits_the_map(write_columns, run_cli, tmp_path):
    m = near_vertical().mag
    path = write_columns("vert.csv", {"mag_x": m[:, 0], "mag_y": m[:, 1], "mag_z": m[:, 2]})
    code, _, err = run_cli("calibrate", path, "--reference", str(FIELD))
    assert code == 2 and "do not determine" in err and "Traceback" not in err
    out = tmp_path / "map.json"
    code, stdout, _ = run_cli("calibrate", path, "--reference", str(FIELD), "--prior", "datasheet", "--json", out)
    assert code == 0 and "prior-dominated" in stdout
    rec = json.loads(out.read_text())
    assert rec["prior"] == "datasheet" and "b_z" in rec["diagnostics"]["prior_dominated"]


def test_batch_flags_not_identifiable_last_and_withholds_the_fit():
    assert FLAGS[-1] == "not_identifiable" and BIT["qa_max_bias"] == 1 << 13  # existing bits unchanged
    good = [simulator.simulate(preset="adis16405-random", sensor="mag", positions=36, protocol="random",
                               seed=s).mag for s in (1, 2)]
    r = calibrate_batch([good[0], near_vertical().mag, good[1]], FIELD)
    assert "not_identifiable" in r.flag_names(1) and not r.fitted[1]
    assert np.isnan(r.vector[1]).all() and "b_z" in r.reason(1) and "z axis" in r.reason(1)
    assert r.fitted[[0, 2]].all() and "not_identifiable" not in r.flag_names(0)
    with pytest.raises(ValueError, match="not fitted"):
        r.record(1)


def test_posterior_refuses_what_calibrate_refuses():
    from jaxcal.apps.posterior import posterior

    # Refused either way: by the identifiability check at a converged mode, or (depending on
    # the machine's floating point) because no mode converges; both messages say why.
    with pytest.raises(InputError, match="do(es)? not determine"):
        posterior(near_vertical().mag, FIELD, method="laplace")


def test_batch_counts_equal_calibrate_counts():
    sims = [simulator.simulate(preset="adis16405-random", sensor="acc", seed=s).acc for s in (7, 8)]
    ys = [_counts(y, s) for s, y in enumerate(sims)]
    r = calibrate_batch(ys, 1000.0, input_units="counts")
    assert r.fitted.all() and "reference_mismatch" in calibrate_batch(ys, 1000.0).flag_names(0)
    for i, y in enumerate(ys):
        c = _quiet(jaxcal.calibrate, y, 1000.0, input_units="counts")
        out_b = np.asarray(model.apply(model.from_vector(r.vector[i]), y))
        assert np.abs(out_b - np.asarray(model.apply(c.params, y))).max() <= 1e-6 * 1000
    assert r.record(0, sensor="acc", units="mg")["input_units"] == "counts"


def test_batch_cli_labels_counts_calibrations_by_their_reference(write_columns, run_cli, tmp_path):
    sims = [simulator.simulate(preset="adis16405-random", sensor="acc", seed=s).acc for s in (7, 8)]
    ys = [_counts(y, s) for s, y in enumerate(sims)]
    cols = {"unit": np.repeat([0, 1], [len(y) for y in ys]),
            **{f"acc_{a}": np.concatenate([y[:, i] for y in ys]) for i, a in enumerate("xyz")}}
    path = write_columns("units.csv", cols)
    code, _, err = run_cli("batch", path, "--reference", "9.80665", "--input-units", "counts",
                           "--out", tmp_path / "r.csv", "--json-dir", tmp_path / "cal")
    assert code == 0, err
    for u in (0, 1):
        rec = json.loads((tmp_path / "cal" / f"{u}.json").read_text())
        assert rec["units"] == "m/s^2" and rec["input_units"] == "counts"


# --- 4. big inputs: row counts in buckets ----------------------------------------------------

@pytest.mark.slow
def test_files_of_different_lengths_in_one_bucket_compile_once():
    from jaxcal.apps import calibration

    rng = np.random.default_rng(0)
    sims = [simulator.simulate(preset="adis16405-random", sensor="acc", seed=5, samples=4,
                               rotations=simulator._random_rotations(rng, n)) for n in (80, 100, 120)]
    assert {calibration.bucket_rows(n) for n in (80, 100, 120)} == {128} and calibration.bucket_rows(36) == 36
    first = _quiet(jaxcal.calibrate, sims[0].acc, 1000.0)
    before = calibration.TRACES[0]
    for sim in sims[1:]:
        res = _quiet(jaxcal.calibrate, sim.acc, 1000.0)
        assert res.converged and len(res.residuals) == len(sim.acc) and res.n_positions == len(sim.acc)
    assert calibration.TRACES[0] == before  # the 100- and 120-row files reuse the 128-row program
    # Padding changes nothing: the batch (its own padding and mask) gives the same fit.
    r = calibrate_batch([sims[0].acc], 1000.0)
    v = np.asarray(model.to_vector(first.params))
    assert np.abs((r.vector[0] - v) / np.r_[np.ones(6), np.full(3, 1000.0)]).max() <= 1e-10


@pytest.mark.parametrize("gravity, field, units", [(1000.0, 481.25, ("mg", "mG")), (9.80665, 47.9, ("m/s^2", "uT")),
                                                   (1.0, 0.479, ("g", "G")), (1.0, 47900.0, ("g", "nT")),
                                                   (1000.0, 2000.0, ("mg", "mG"))])
def test_a_compass_is_labelled_in_the_units_its_references_are_in(gravity, field, units):
    # a compass session in m/s^2 and uT was written as mg / mG, and exported scaled by 1/100
    from types import SimpleNamespace

    from jaxcal._cli.compass import compass_units

    fit = SimpleNamespace(compass=SimpleNamespace(gravity=np.float64(gravity), field=np.float64(field)))
    assert compass_units(fit) == units  # a lab field no unit names: the mag_* columns' mG
