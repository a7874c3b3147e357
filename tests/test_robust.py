"""Outliers (issue 14): the robust fit (`engines.Robust`, `calibrate(..., robust=...)`) and
the per-position outlier list of the calibration JSON."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import jaxcal
from jaxcal.core import diagnostics as dg
from jaxcal.core import engines, model
from jaxcal.errors import InputError
from jaxcal.sim import simulator

FIELD = 481.25
POS_SD = simulator.DATASHEET["mag"]["noise_sd"] / 10


def _quiet(f, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return f(*a, **kw)


def _displaced(seed=0, where=(3, 9, 15), by=(30.0, -20.0, 12.0)):
    """A magnetometer (paper protocol, 21 positions) with positions moved along the reading
    by `by` noise sds (a steel desk adds to the field's magnitude)."""
    sim = simulator.simulate(preset="adis16405-random", sensor="mag", seed=seed)
    y = sim.mag.copy()
    for i, d in zip(where, by):
        y[i] += d * POS_SD * y[i] / np.linalg.norm(y[i])
    return sim, y


def _crb(sim, keep):
    return np.asarray(dg.crb_sd(model.to_vector(sim.truth["mag"]), sim.mag[keep], FIELD, POS_SD))


def test_robust_fit_rejects_displaced_positions_and_lists_them():
    sim, y = _displaced()
    plain = _quiet(jaxcal.calibrate, y, FIELD)
    rob = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy")
    keep = np.setdiff1d(np.arange(21), [3, 9, 15])
    truth = np.asarray(model.to_vector(sim.truth["mag"]))
    crb = _crb(sim, keep)
    err = lambda c: np.abs(np.asarray(model.to_vector(c.params)) - truth) / crb
    assert err(plain).max() > 3 and err(rob).max() <= 3
    assert sorted(o["position"] for o in rob.diagnostics["outliers"]) == [3, 9, 15]
    assert all("noise sd" in o["reason"] for o in rob.diagnostics["outliers"])
    assert "motion within a position" in rob.diagnostics["outlier_note"]
    assert any("outlier position" in w for w in rob.diagnostics["warnings"])


@pytest.mark.slow
def test_huber_is_also_available_and_better_than_plain():
    sim, y = _displaced()
    truth = np.asarray(model.to_vector(sim.truth["mag"]))
    err = lambda c: np.abs(np.asarray(model.to_vector(c.params)) - truth).max()
    assert err(_quiet(jaxcal.calibrate, y, FIELD, robust="huber")) < err(_quiet(jaxcal.calibrate, y, FIELD))


def test_on_clean_data_the_robust_fit_is_the_plain_fit():
    for seed in (1, 2, 3):
        y = simulator.simulate(preset="adis16405-random", sensor="mag", seed=seed).mag
        a = _quiet(jaxcal.calibrate, y, FIELD)
        b = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy")
        assert model.to_dict(a.params) == model.to_dict(b.params)  # bit for bit
        assert b.diagnostics["outliers"] == []


def test_a_given_noise_sd_keeps_a_clean_extreme_position_that_the_estimated_scale_rejects():
    # Seed 385 is the one of seeds 0-399 whose clean position 12 lies in the t tail of the
    # fit's own scale (9-12 degrees of freedom): rejected without the noise sd; with the true
    # sd given the test has a normal tail and the robust fit is the plain fit, bit for bit.
    y = simulator.simulate(preset="adis16405-random", sensor="mag", seed=385).mag
    plain = _quiet(jaxcal.calibrate, y, FIELD)
    estimated = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy")
    given = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy", noise_sd=POS_SD)
    assert model.to_dict(estimated.params) != model.to_dict(plain.params)
    assert model.to_dict(given.params) == model.to_dict(plain.params)


def _samples_file(write_columns, y, seed=0, n=100, name="samples.csv"):
    """Every position as `n` sample rows with one `position` id, scattered by √n × POS_SD
    about exactly its mean (so that the means are those of `y`)."""
    rng = np.random.default_rng(seed)
    e = rng.normal(scale=POS_SD * np.sqrt(n), size=(len(y), n, 3))
    rows = (y[:, None, :] + e - e.mean(axis=1, keepdims=True)).reshape(-1, 3)
    return write_columns(name, {"position": np.repeat(np.arange(len(y)), n),
                                "mag_x": rows[:, 0], "mag_y": rows[:, 1], "mag_z": rows[:, 2]})


def test_the_reader_measures_the_noise_within_positions(write_columns):
    from jaxcal.files.io import read_positions

    y = simulator.simulate(preset="adis16405-random", sensor="mag", seed=385).mag
    pos = read_positions(_samples_file(write_columns, y))
    assert np.allclose(pos.xyz, y, rtol=0, atol=1e-9) and pos.mean_sd == pytest.approx(POS_SD, rel=0.1)
    # segment's columns: the sample sd (largest axis) over √samples, the median over positions
    sd = np.full(len(y), 0.9)
    sd[:3] = 50.0  # a bumped position or two do not move the median
    seg = write_columns("seg.csv", {"position": np.arange(len(y)), "mag_x": y[:, 0], "mag_y": y[:, 1],
                                    "mag_z": y[:, 2], "samples": np.full(len(y), 81), "mag_sd": sd})
    assert read_positions(seg).mean_sd == pytest.approx(0.1, rel=1e-12)
    # one row per position and no sd columns: the file does not tell
    means = write_columns("means.csv", {"mag_x": y[:, 0], "mag_y": y[:, 1], "mag_z": y[:, 2]})
    assert np.isnan(read_positions(means).mean_sd)
    # repeated rows without scatter (readings quantised to one count): no sd, not a zero one
    twice = np.repeat(y, 2, axis=0)
    flat = write_columns("flat.csv", {"position": np.repeat(np.arange(len(y)), 2), "mag_x": twice[:, 0],
                                      "mag_y": twice[:, 1], "mag_z": twice[:, 2]})
    assert np.isnan(read_positions(flat).mean_sd)


def test_the_noise_within_positions_floors_the_robust_test_as_a_given_sd(write_columns, run_cli, tmp_path):
    # Seed 385's clean position 12 (the test above): from the position means alone the robust
    # fit rejects it; from a file of the samples themselves it is the plain fit, bit for bit.
    y = simulator.simulate(preset="adis16405-random", sensor="mag", seed=385).mag
    files = {"means": write_columns("means.csv", {"mag_x": y[:, 0], "mag_y": y[:, 1], "mag_z": y[:, 2]}),
             "samples": _samples_file(write_columns, y)}  # the same means, to rounding
    out = {}
    for name, path in files.items():
        for robust in ((), ("--robust", "cauchy")):
            j = tmp_path / f"{name}{len(robust)}.json"
            code, _, err = run_cli("calibrate", path, "--reference", str(FIELD), "--json", j, *robust)
            assert code == 0, err
            out[name, bool(robust)] = json.loads(j.read_text())
    assert out["means", True]["params"] != out["means", False]["params"]
    assert out["samples", True]["params"] == out["samples", False]["params"]
    assert out["samples", True]["diagnostics"]["position_sd"] == pytest.approx(POS_SD, rel=0.1)
    assert "position_sd" not in out["means", True]["diagnostics"]
    # the noise estimate and the CRB stay those of the residuals: the floor is the test's only
    assert out["samples", True]["noise_sd_source"] == "residuals"
    assert out["samples", True]["crb_sd"] == out["samples", False]["crb_sd"]


def test_a_bad_position_sd_is_refused():
    y = simulator.simulate(sensor="mag").mag
    for bad in (0.0, -1.0, float("nan"), "x"):
        with pytest.raises(ValueError, match="position_sd must be a positive number"):
            jaxcal.calibrate(y, FIELD, robust="cauchy", position_sd=bad)


def test_a_given_noise_sd_still_rejects_the_displaced_positions():
    sim, y = _displaced()
    rob = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy", noise_sd=POS_SD)
    truth = np.asarray(model.to_vector(sim.truth["mag"]))
    crb = _crb(sim, np.setdiff1d(np.arange(21), [3, 9, 15]))
    assert (np.abs(np.asarray(model.to_vector(rob.params)) - truth) / crb).max() <= 3
    assert sorted(o["position"] for o in rob.diagnostics["outliers"]) == [3, 9, 15]


def test_robust_settings_are_checked():
    with pytest.raises(InputError, match="robust must be"):
        jaxcal.calibrate(simulator.simulate(sensor="mag").mag, FIELD, robust="tukey")
    with pytest.raises(InputError, match="inner"):
        jaxcal.calibrate(simulator.simulate(sensor="mag").mag, FIELD, method="thinshell", robust="huber")
    for bad in (dict(loss="l1"), dict(k=0.0), dict(rounds=0), dict(max_outliers=-1)):
        with pytest.raises(ValueError):
            engines.Robust(**bad)


@pytest.mark.slow
def test_batch_takes_the_robust_engine_and_equals_calibrate():
    from jaxcal.apps.batch import calibrate_batch

    _, y = _displaced()
    r = calibrate_batch([y, y], FIELD, method=engines.Robust())
    single = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy")
    v = np.asarray(model.to_vector(single.params))
    assert np.abs((r.vector[0] - v) / np.r_[np.ones(6), np.full(3, FIELD)]).max() <= 1e-9


def test_cli_robust_prints_the_outliers(write_columns, run_cli, tmp_path):
    _, y = _displaced()
    path = write_columns("desk.csv", {"mag_x": y[:, 0], "mag_y": y[:, 1], "mag_z": y[:, 2]})
    out = tmp_path / "r.json"
    code, stdout, _ = run_cli("calibrate", path, "--reference", str(FIELD), "--robust", "cauchy", "--json", out)
    assert code == 0 and "robust cauchy" in stdout and stdout.count("outlier: position") == 3
    rec = json.loads(out.read_text())
    assert [o["position"] for o in rec["diagnostics"]["outliers"]] == [3, 9, 15]


def test_the_noise_and_crb_of_a_robust_fit_are_those_of_the_positions_it_kept():
    """The outliers a robust fit rejects do not inflate its noise estimate or its CRB: both
    are computed on the positions kept (the plain fit's estimate is several times the truth)."""
    sim, y = _displaced()
    plain = _quiet(jaxcal.calibrate, y, FIELD)
    rob = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy")
    kept = _quiet(jaxcal.calibrate, np.delete(y, [3, 9, 15], axis=0), FIELD)
    assert plain.noise_sd > 3 * POS_SD
    assert rob.noise_sd == pytest.approx(kept.noise_sd, rel=1e-6) and rob.noise_sd < 1.6 * POS_SD
    for k, sd in kept.crb_sd.items():
        assert rob.crb_sd[k] == pytest.approx(sd, rel=1e-6)
    assert len(rob.residuals) == 21  # σ, RMSE and the residuals stay those of every position


def test_the_batch_reports_the_noise_of_the_kept_positions_too():
    from jaxcal.apps.batch import calibrate_batch

    _, y = _displaced()
    r = calibrate_batch([y], FIELD, method=engines.Robust())
    single = _quiet(jaxcal.calibrate, y, FIELD, robust="cauchy")
    assert float(r.noise_sd[0]) == pytest.approx(single.noise_sd, rel=1e-9)


def test_the_batch_reader_measures_the_noise_within_each_units_positions(write_columns, tmp_path):
    # The per-unit form of the reader's `mean_sd`: one definition (`io.group_mean_sd`).
    from jaxcal.files.batch_input import read_batch
    from jaxcal.files.io import read_positions

    y = simulator.simulate(preset="adis16405-random", sensor="mag", seed=385).mag
    one = read_positions(_samples_file(write_columns, y, name="one.csv"))
    rng = np.random.default_rng(1)
    n = 50
    cols = {k: [] for k in ("unit", "position", "mag_x", "mag_y", "mag_z")}
    for unit, sd in (("a", POS_SD), ("b", 3 * POS_SD)):
        e = rng.normal(scale=sd * np.sqrt(n), size=(len(y), n, 3))
        rows = (y[:, None, :] + e).reshape(-1, 3)
        cols["unit"] += [unit] * len(rows)
        cols["position"] += list(np.repeat(np.arange(len(y)), n))
        for j, a in enumerate("xyz"):
            cols[f"mag_{a}"] += list(rows[:, j])
    cols["unit"] += ["means"] * len(y)  # one row per position: the file does not tell
    cols["position"] += list(np.arange(len(y)))
    for j, a in enumerate("xyz"):
        cols[f"mag_{a}"] += list(y[:, j])
    got = read_batch(write_columns("units.csv", cols)).position_sd
    assert got[0] == pytest.approx(POS_SD, rel=0.15) and got[1] == pytest.approx(3 * POS_SD, rel=0.15)
    assert np.isnan(got[2])
    # each unit alone gives what read_positions gives for its file
    for i, unit in enumerate(("a", "b")):
        sel = np.array(cols["unit"]) == unit
        alone = write_columns(f"{unit}.csv", {k: np.array(v)[sel] for k, v in cols.items() if k != "unit"})
        assert got[i] == pytest.approx(read_positions(alone).mean_sd, rel=1e-12)
    # segment's columns per unit; a directory of per-unit files
    sd = np.full(len(y), 0.9)
    seg = {"unit": np.repeat(["s", "t"], len(y)), "position": np.tile(np.arange(len(y)), 2),
           "mag_x": np.tile(y[:, 0], 2), "mag_y": np.tile(y[:, 1], 2), "mag_z": np.tile(y[:, 2], 2),
           "samples": np.full(2 * len(y), 81), "mag_sd": np.concatenate([sd, 2 * sd])}
    assert read_batch(write_columns("seg.csv", seg)).position_sd == pytest.approx([0.1, 0.2], rel=1e-12)
    d = tmp_path / "units"
    d.mkdir()
    (d / "one.csv").write_bytes((tmp_path / "one.csv").read_bytes())
    (d / "two.csv").write_text("mag_x,mag_y,mag_z\n" + "\n".join(",".join(map(str, r)) for r in y) + "\n")
    (d / "bad.csv").write_text("nothing,here\n1,2\n")
    got = read_batch(d)
    assert list(got.unit) == ["bad", "one", "two"]
    assert np.isnan(got.position_sd[0]) and got.position_sd[1] == pytest.approx(one.mean_sd, rel=1e-12)
    assert np.isnan(got.position_sd[2])


def test_an_npz_position_sd_is_read_and_checked(tmp_path):
    from jaxcal.files.batch_input import read_batch

    y = np.stack([simulator.simulate(sensor="mag", seed=s).mag for s in (0, 1)])
    np.savez(tmp_path / "ok.npz", positions=y, position_sd=[0.1, np.nan])
    got = read_batch(tmp_path / "ok.npz").position_sd
    assert got[0] == 0.1 and np.isnan(got[1])
    np.savez(tmp_path / "none.npz", positions=y)
    assert np.isnan(read_batch(tmp_path / "none.npz").position_sd).all()
    for name, bad in (("short", [0.1]), ("negative", [0.1, -1.0]), ("zero", [0.0, 0.1]), ("inf", [np.inf, 0.1])):
        np.savez(tmp_path / f"{name}.npz", positions=y, position_sd=bad)
        with pytest.raises(InputError, match="'position_sd' must hold one positive number"):
            read_batch(tmp_path / f"{name}.npz")


def test_calibrate_batch_checks_position_sd():
    from jaxcal.apps.batch import calibrate_batch

    y = np.stack([simulator.simulate(sensor="mag", seed=s).mag for s in (0, 1)])
    for bad in (0.0, -1.0, [0.1, np.inf]):
        with pytest.raises(ValueError, match="position_sd must be a positive number"):
            calibrate_batch(y, FIELD, method=engines.Robust(), position_sd=bad)
    with pytest.raises(InputError, match="position_sd must be a number or one per unit"):
        calibrate_batch(y, FIELD, method=engines.Robust(), position_sd=[0.1, 0.1, 0.1])


@pytest.mark.slow
def test_batch_robust_floors_its_test_by_the_noise_within_each_units_positions(write_columns, run_cli, tmp_path):
    # Seed 385 (above) as two units of one batch file: its samples, and its position means.
    # As with calibrate, the unit of samples is the plain fit bit for bit and says the sd
    # its test used; the unit of means rejects its clean position 12.
    y = simulator.simulate(preset="adis16405-random", sensor="mag", seed=385).mag
    n = 100
    rng = np.random.default_rng(0)
    e = rng.normal(scale=POS_SD * np.sqrt(n), size=(len(y), n, 3))
    rows = (y[:, None, :] + e - e.mean(axis=1, keepdims=True)).reshape(-1, 3)
    both = np.concatenate([rows, y])
    path = write_columns("units.csv", {"unit": ["samples"] * len(rows) + ["means"] * len(y),
                                       "position": np.concatenate([np.repeat(np.arange(len(y)), n), np.arange(len(y))]),
                                       "mag_x": both[:, 0], "mag_y": both[:, 1], "mag_z": both[:, 2]})
    got = {}
    for robust in ((), ("--robust", "cauchy")):
        d = tmp_path / f"json{len(robust)}"
        code, _, err = run_cli("batch", path, "--reference", str(FIELD), "--out", tmp_path / "r.csv",
                               "--json-dir", d, *robust)
        assert code == 0, err
        for unit in ("samples", "means"):
            got[unit, bool(robust)] = json.loads((d / f"{unit}.json").read_text())
    assert got["samples", True]["params"] == got["samples", False]["params"]
    assert got["means", True]["params"] != got["means", False]["params"]
    assert got["samples", True]["diagnostics"]["position_sd"] == pytest.approx(POS_SD, rel=0.1)
    assert "position_sd" not in got["means", True]["diagnostics"]
    assert "position_sd" not in got["samples", False]["diagnostics"]


def test_in_counts_the_position_sd_is_reported_in_the_readings_units():
    # Counts are fitted scaled to the reference; the JSON's noise figures are the readings'.
    y = simulator.simulate(preset="adis16405-random", sensor="mag", seed=2).mag
    scale = 68.0  # counts per mG
    cal = _quiet(jaxcal.calibrate, y * scale, FIELD, robust="cauchy", input_units="counts",
                 position_sd=POS_SD * scale)
    assert cal.diagnostics["position_sd"] == pytest.approx(POS_SD * scale, rel=1e-12)
