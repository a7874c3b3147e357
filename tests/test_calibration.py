"""The calibration engines: every method on every problem of a table, against an
independent least-squares reference (scipy) and the simulated truth; degenerate inputs;
unconverged solves; the CLI round trip."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import least_squares

import jaxcal
from jaxcal.core import model
from jaxcal.sim import simulator
from jaxcal.errors import InputError
from jaxcal.files.io import load_calibration
from jaxcal.core.engines import ENGINES, Optimistix, ThinShell

from _problems import engine_for, engines_quick_first, normalised, poorly_conditioned


PROBLEMS = {
    "table1-mag-21": lambda: simulator.simulate(preset="adis16405-table1", sensor="mag", protocol="paper", seed=11),
    "table1-acc-36": lambda: simulator.simulate(preset="adis16405-table1", sensor="acc", protocol="paper", seed=12),
    "random-unit-36": lambda: simulator.simulate(preset="adis16405-random", sensor="mag", protocol="random", positions=36, seed=13),
    "poorly-conditioned-36": lambda: poorly_conditioned(14),
}


@pytest.fixture(scope="module", params=list(PROBLEMS))
def problem(request):
    sim = PROBLEMS[request.param]()
    s = "mag" if sim.mag is not None else "acc"
    y = getattr(sim, s)
    ref = sim.reference[s]
    truth = model.to_vector(sim.truth[s])
    pos_sd = sim.noise_sd[s] / math.sqrt(sim.samples)
    # Independent reference: scipy's MINPACK LM on the same residuals, from the truth.
    f = lambda v: np.asarray(model.residuals(model.from_vector(v), y, ref))
    ls = least_squares(f, np.asarray(truth), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=10000)
    sigma_ref = float(model.sigma(model.from_vector(ls.x), y, ref))
    return dict(name=request.param, y=y, ref=ref, truth=np.asarray(truth), pos_sd=pos_sd, sigma_ref=sigma_ref)


def _fit(problem, method, mode="default"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # coverage warnings on 21 positions
        return jaxcal.calibrate(problem["y"], problem["ref"], method=engine_for(method, mode), noise_sd=problem["pos_sd"])


#: Every registered engine that searches for the least-squares optimum (all but the
#: closed-form ellipsoid baseline, which has its own test), and optimistix solvers brought
#: by the user through `Optimistix`: a new engine joins the table by being registered.
OPTIMUM_ENGINES = {
    **{n: e for n, e in ENGINES.items() if n != "ellipsoid"},
    "optimistix-indirect-lm": Optimistix(optx.IndirectLevenbergMarquardt(rtol=1e-8, atol=1e-10)),
    "optimistix-bfgs": Optimistix(optx.BFGS(rtol=1e-8, atol=1e-10)),
}


@pytest.mark.parametrize("method", engines_quick_first(OPTIMUM_ENGINES))
def test_reaches_least_squares_optimum_and_truth(problem, method):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # coverage warnings on 21 positions
        res = jaxcal.calibrate(problem["y"], problem["ref"], method=OPTIMUM_ENGINES[method], noise_sd=problem["pos_sd"])
    assert res.converged, res.reason
    rel = res.sigma_after / problem["sigma_ref"] - 1
    assert abs(rel) < 1e-6, f"{method} on {problem['name']}: sigma {res.sigma_after} vs reference {problem['sigma_ref']}"
    # Within 4 CRB sd of the simulated truth, every parameter.
    est = np.asarray(model.to_vector(res.params))
    crb = np.array([res.crb_sd[k] for k in model.PARAM_KEYS])
    crb[:3] = np.radians(crb[:3])
    z = (est - problem["truth"]) / crb
    assert np.all(np.abs(z) < 4), dict(zip(model.PARAM_KEYS, np.round(z, 2)))


@pytest.mark.slow
def test_default_thinshell_converges_on_poorly_conditioned_caps():
    """±40° caps of accelerometer positions (Jacobian condition number ≈ 400): the default
    rounds (30 of 8 sweeps, widths × 0.8) reach the least-squares optimum on each of seeds
    14–23, and a converged unit is at LM's σ. (With 8 rounds of 30 sweeps, widths halving,
    the same σ budget, 5 of those 10 were not converged, 4 of them 0.1–2.2 % above it.)"""
    from jaxcal.apps.batch import calibrate_batch

    caps = np.stack([poorly_conditioned(s).acc for s in range(14, 24)])
    ts = calibrate_batch(caps, 1000.0, method="thinshell")
    lm = calibrate_batch(caps, 1000.0, method="lm")
    assert ts.converged.all() and lm.converged.all()
    assert np.abs(ts.sigma_after / lm.sigma_after - 1).max() < 1e-9


def test_thinshell_is_not_called_converged_where_its_widths_ran_out():
    """Rounds whose widths halve 32 times stop lowering σ 2.6e-3 above the optimum on this
    cap, which passes the search's own test (the last round lowered σ by < 1e-9); the
    gradient test, which every solver is held to, reports it."""
    y = poorly_conditioned(16).acc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = jaxcal.calibrate(y, 1000.0, method=ThinShell(rounds=32, sweeps=30, shrink=0.5))
        lm = jaxcal.calibrate(y, 1000.0, method="lm")
    assert res.sigma_after / lm.sigma_after - 1 > 1e-4  # really short of the optimum
    assert not res.converged and "gradient test" in res.reason


def test_thinshell_finish_keeps_a_step_that_lowers_sigma_and_refuses_one_that_raises_it():
    """`ts.finish`, the end of the default mode: Gauss–Newton steps along the
    principal axes, each kept only if σ does not rise (beyond `FINISH_RTOL`)."""
    from jaxcal.core.engines import thinshell as ts

    sim = simulator.simulate(preset="adis16405-random", sensor="acc", seed=1)
    y, ref = jnp.asarray(sim.acc), 1000.0
    best = np.asarray(model.to_vector(jaxcal.calibrate(sim.acc, ref, method="lm").params))
    sig = lambda v: float(model.sigma(model.from_vector(v), y, ref))
    finish = lambda k: np.asarray(ts.finish(jnp.asarray(k), y, ref, steps=2))
    # Near the optimum: the steps are taken and end on it.
    near = best * (1 + 1e-6 * np.arange(1, 10))
    assert np.abs(normalised(finish(near), ref) - normalised(best, ref)).max() <= 1e-10
    # Far from it (biases 100s of mg out, scale factors 40 % off) a Gauss–Newton step
    # overshoots (σ would rise by 18 %): the finish stays where it was.
    far = best.copy()
    far[3:6] *= [1.4, 0.7, 1.2]
    far[6:] += [300.0, -250.0, 400.0]
    D, t = ts.principal_axes(jnp.asarray(far), y, ref)
    assert sig(far + np.asarray(t @ D)) > 1.1 * sig(far)  # the step the finish must refuse
    np.testing.assert_array_equal(finish(far), far)


def test_ellipsoid_baseline_is_close_but_not_the_optimum(problem):
    res = _fit(problem, "ellipsoid")
    assert res.converged
    gap = res.sigma_after / problem["sigma_ref"]
    # An algebraic fit: never better than least squares, within 5 % of it at this noise.
    assert 1 - 1e-9 <= gap < 1.05, gap


def test_faithful_thinshell_stalls_above_the_optimum():
    """The paper's search as printed (intervals only shrink) closes its intervals above the
    least-squares σ: parameters are correlated and an interval closes before its neighbours
    settle. Measured on Table-I MAG, seeds 0–9, jaxcal's data intervals: σ 0.03–26 % above
    the optimum, median ≈ 1.7 % (README); the default mode reaches it."""
    gaps, default_gaps = [], []
    for seed in range(10):
        sim = simulator.simulate(preset="adis16405-table1", sensor="mag", protocol="paper", seed=seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lm = jaxcal.calibrate(sim.mag, 481.25, method="lm")
            faithful = jaxcal.calibrate(sim.mag, 481.25, method=ThinShell(mode="faithful"))
            default = jaxcal.calibrate(sim.mag, 481.25, method="thinshell")
        assert faithful.converged and "faithful" in faithful.reason
        assert faithful.evaluations == 3 * 9 * ThinShell().faithful_sweeps
        gaps.append(faithful.sigma_after / lm.sigma_after - 1)
        default_gaps.append(abs(default.sigma_after / lm.sigma_after - 1))
    gaps = np.array(gaps)
    assert np.all(gaps > 1e-4), gaps  # never reaches the optimum to the test's 1e-6
    assert 0.002 < np.median(gaps) < 0.2, gaps
    assert max(default_gaps) < 1e-9, default_gaps


def test_thinshell_intervals_can_be_overridden():
    sim = PROBLEMS["table1-acc-36"]()
    y = sim.acc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        # An interval for b_x that excludes the truth (−13.54 mg) pins the estimate inside it.
        res = jaxcal.calibrate(y, 1000.0, method=ThinShell(mode="faithful"), intervals={"b_x": (0.0, 10.0)})
    assert 0.0 <= model.to_dict(res.params)["b_x"] <= 10.0
    with pytest.raises(ValueError, match="unknown parameter"):
        jaxcal.calibrate(y, 1000.0, method="thinshell", intervals={"bx": (0, 1)})
    with pytest.raises(ValueError, match="lo < hi"):
        jaxcal.calibrate(y, 1000.0, method="thinshell", intervals={"b_x": (1, 0)})


def test_result_fields():
    sim = PROBLEMS["table1-acc-36"]()
    res = jaxcal.calibrate(sim.acc, 1000.0, method="lm")
    assert res.n_positions == 36 and res.residuals.shape == (36,)
    assert res.sigma_after < res.sigma_before and res.rmse_after < res.rmse_before
    np.testing.assert_allclose(res.residuals, np.asarray(model.residuals(res.params, sim.acc, 1000.0)))
    assert res.iterations > 0 and res.evaluations is None
    assert res.noise_sd_source == "residuals"
    # The noise estimate is of the right size (per-position sd 9 mg / 10).
    assert 0.5 < res.noise_sd / 0.9 < 1.6
    d = res.diagnostics
    assert d["coverage_ok"] and np.min(d["coverage_after"]) >= 3
    assert 1 <= d["condition_number"] < 100
    rec = res.to_json(sensor="acc", units="mg")
    for k in ("format", "version", "params", "diagnostics", "crb_sd", "converged", "iterations", "n_positions"):
        assert k in rec
    json.dumps(rec, allow_nan=False)


# --- refusals -------------------------------------------------------------------------

def _acc(seed=0):
    return simulator.simulate(sensor="acc", seed=seed).acc


def test_refuses_fewer_than_nine_positions():
    with pytest.raises(InputError, match="at least 9"):
        jaxcal.calibrate(_acc()[:8], 1000.0)


def test_refuses_coplanar_positions():
    """Rotations about one axis only: gravity sweeps one great circle."""
    C = simulator.paper_rotations(12, np.random.default_rng(0), jitter_deg=0.0)[:12]
    y = simulator.simulate(sensor="acc", rotations=C, seed=0).acc
    with pytest.raises(InputError, match="one plane or one cone"):
        jaxcal.calibrate(y, 1000.0)


def test_refuses_positions_on_one_cone():
    """A magnetometer turned about the vertical only: the field sweeps one cone."""
    C = simulator.rotation(np.arange(0, 360, 20.0), 0.0, 0.0)
    y = simulator.simulate(sensor="mag", rotations=C, seed=0).mag
    with pytest.raises(InputError, match="one plane or one cone"):
        jaxcal.calibrate(y, 481.25)


@pytest.mark.parametrize("scale,units", [(9.80665 / 1000, "m/s"), (1 / 1000, "g \\(gravity in g\\)")])
def test_refuses_reference_in_other_units(scale, units):
    with pytest.raises(InputError, match=f"look like {units}"):
        jaxcal.calibrate(_acc() * scale, 1000.0)


def test_refuses_nan_positions_and_bad_reference():
    y = _acc()
    y[3, 1] = np.nan
    with pytest.raises(InputError, match="position 3 is NaN"):
        jaxcal.calibrate(y, 1000.0)
    for ref in (0.0, -1000.0, float("nan")):
        with pytest.raises(InputError, match="positive number"):
            jaxcal.calibrate(_acc(), ref)
    with pytest.raises(InputError, match=r"\(m, 3\)"):
        jaxcal.calibrate(_acc()[:, :2], 1000.0)
    with pytest.raises(ValueError, match="unknown method"):
        jaxcal.calibrate(_acc(), 1000.0, method="newton")
    with pytest.raises(ValueError, match="noise_sd"):
        jaxcal.calibrate(_acc(), 1000.0, noise_sd=-1.0)


def test_weak_coverage_warns():
    sim = poorly_conditioned(14)  # a cap: gravity never points up in the body frame
    with pytest.warns(RuntimeWarning, match="weak coverage"):
        res = jaxcal.calibrate(sim.acc, 1000.0)
    assert not res.diagnostics["coverage_ok"]
    assert min(min(row) for row in res.diagnostics["coverage_after"]) == 0


def test_paper_protocol_meets_the_coverage_rule():
    """The paper's 36 positions give at least 3 per quadrant per axis whatever the
    placement jitter (quadrants centred on the axes)."""
    for seed in range(5):
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            res = jaxcal.calibrate(_acc(seed), 1000.0)
        assert res.diagnostics["coverage_ok"]


# --- unconverged ----------------------------------------------------------------------

@pytest.mark.parametrize("method", engines_quick_first(["lm", "gn", "dogleg", "bfgs"]))
def test_step_limit_is_reported_as_unconverged(method):
    far = model.Params(0.0, 0.0, 0.0, np.ones(3) * 1.3, np.array([80.0, -60.0, 40.0]))
    with pytest.warns(RuntimeWarning, match="step limit"):
        res = jaxcal.calibrate(_acc(), 1000.0, method=dataclasses.replace(ENGINES[method], max_steps=2), init=far)
    assert not res.converged
    assert "step limit" in res.reason


def test_thinshell_too_few_rounds_is_unconverged():
    with pytest.warns(RuntimeWarning, match="not converged"):
        res = jaxcal.calibrate(_acc(), 1000.0, method=ThinShell(rounds=1, sweeps=1, faithful_sweeps=2))
    assert not res.converged and "sigma still falling" in res.reason


# --- CLI ------------------------------------------------------------------------------

def test_cli_round_trip(tmp_path, run_cli):
    csv = tmp_path / "acc.csv"
    out = tmp_path / "acc.json"
    code, _, _ = run_cli("simulate", "--sensor", "both", "--protocol", "paper", "--seed", "5", "--out", csv)
    assert code == 0
    code, stdout, err = run_cli("calibrate", csv, "--sensor", "acc", "--reference", "1000", "--json", out)
    assert code == 0, err
    assert "converged" in stdout and "RMSE" in stdout
    rec = load_calibration(out)
    assert rec["sensor"] == "acc" and rec["units"] == "mg" and rec["method"] == "lm" and rec["n_positions"] == 36
    assert set(rec["crb_sd"]) == set(model.PARAM_KEYS) and "coverage_after" in rec["diagnostics"]
    # The JSON loads back to exactly the parameters of the Python API.
    pos = jaxcal.read_positions(csv, "acc")
    res = jaxcal.calibrate(pos.xyz, 1000.0)
    back = model.from_dict(rec["params"])
    np.testing.assert_allclose(np.asarray(model.to_vector(back)), np.asarray(model.to_vector(res.params)), rtol=1e-13, atol=1e-13)


def test_cli_xyz_file_thinshell_faithful(write_columns, run_cli, tmp_path):
    y = _acc(3)
    path = write_columns("xyz.csv", {"x": y[:, 0], "y": y[:, 1], "z": y[:, 2]})
    out = tmp_path / "c.json"
    code, stdout, _ = run_cli("calibrate", path, "--reference", "1000", "--method", "thinshell",
                              "--thinshell-mode", "faithful", "--noise-sd", "0.9", "--json", out)
    assert code == 0
    assert "faithful" in stdout and "sigma evaluations" in stdout
    rec = json.loads(out.read_text())
    assert rec["method"] == "thinshell" and rec["noise_sd"] == 0.9 and rec["noise_sd_source"] == "given"


def test_cli_refusals_exit_2(write_columns, run_cli):
    y = _acc()
    path = write_columns("few.csv", {"x": y[:5, 0], "y": y[:5, 1], "z": y[:5, 2]})
    code, _, err = run_cli("calibrate", path, "--reference", "1000")
    assert code == 2 and "at least 9" in err and "Traceback" not in err
    path = write_columns("ok.csv", {"x": y[:, 0], "y": y[:, 1], "z": y[:, 2]})
    code, _, err = run_cli("calibrate", path, "--reference", "9.81")
    assert code == 2 and "look like mg" in err
    code, _, err = run_cli("calibrate", path, "--reference", "one-g")
    assert code == 2 and "not a number" in err
    C = simulator.rotation(np.arange(0, 360, 20.0), 0.0, 0.0)
    m = simulator.simulate(sensor="mag", rotations=C).mag
    path = write_columns("cone.csv", {"mag_x": m[:, 0], "mag_y": m[:, 1], "mag_z": m[:, 2]})
    code, _, err = run_cli("calibrate", path, "--reference", "481.25")
    assert code == 2 and "one cone" in err


def test_cli_unconverged_exits_1(write_columns, run_cli, tmp_path):
    y = _acc()
    path = write_columns("ok.csv", {"x": y[:, 0], "y": y[:, 1], "z": y[:, 2]})
    out = tmp_path / "u.json"
    code, stdout, err = run_cli("calibrate", path, "--reference", "1000", "--method", "bfgs", "--max-steps", "1", "--json", out)
    assert code == 1
    assert "NOT CONVERGED" in stdout and "step limit" in err
    assert json.loads(out.read_text())["converged"] is False


@pytest.mark.slow
def test_compare_table_smoke(run_cli):
    code, stdout, _ = run_cli("compare", "--units", "3", "--problems", "table1-acc", "--methods", "lm", "ellipsoid")
    assert code == 0
    lines = [l for l in stdout.splitlines() if l.startswith("table1-acc")]
    assert len(lines) == 2
    lm = [l for l in lines if " lm " in l][0].split()
    assert float(lm[4]) == pytest.approx(1.0)  # sigma / best: LM is the least-squares optimum


@pytest.mark.parametrize("method", engines_quick_first(["lm", "dogleg", "bfgs"]))
def test_step_limit_at_the_optimum_passes_the_gradient_test(method):
    """A solve stopped by the step limit *at* the optimum is converged (MINPACK's gradient
    test), as happens when rounding makes the trust region reject every step there; one
    stopped away from it is not (test_step_limit_is_reported_as_unconverged)."""
    y = _acc()
    best = jaxcal.calibrate(y, 1000.0, method="gn")
    res = jaxcal.calibrate(y, 1000.0, method=dataclasses.replace(ENGINES[method], max_steps=1), init=best.params)
    assert res.converged, res.reason
    assert res.sigma_after == pytest.approx(best.sigma_after, rel=1e-9)


def test_nine_positions_warn_of_no_residual_dof_and_the_json_is_still_written(run_cli, write_columns, tmp_path):
    """Exactly nine positions fit exactly: the warning says so, the CRB and the noise sd are
    reported as unknown (null, n/a), and the JSON — which cannot hold an infinity — is written."""
    y = _acc()[::4][:9]
    with pytest.warns(RuntimeWarning, match="no residual degrees of freedom"):
        res = jaxcal.calibrate(y, 1000.0)
    assert res.diagnostics["residual_dof"] == 0 and all(v is None for v in res.crb_sd.values())
    path = write_columns("nine.csv", {"acc_x": y[:, 0], "acc_y": y[:, 1], "acc_z": y[:, 2]})
    code, out, err = run_cli("calibrate", path, "--reference", "1000", "--json", tmp_path / "nine.json")
    assert code == 0, err
    assert "no residual degrees of freedom" in err and "CRB sd n/a: no residual degrees of freedom" in out
    rec = load_calibration(tmp_path / "nine.json")
    assert rec["noise_sd"] is None and rec["diagnostics"]["residual_dof"] == 0


def test_a_json_that_cannot_be_written_leaves_no_truncated_file(tmp_path):
    from jaxcal.files.io import save_json

    path = tmp_path / "bad.json"
    with pytest.raises(ValueError):
        save_json(path, {"a": 1.0, "b": float("inf")})
    assert not path.exists()
