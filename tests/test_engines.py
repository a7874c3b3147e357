"""Engines as objects (`jaxcal.core.engines`): one registry, settings checked when an engine
is built, any optimistix solver through `Optimistix`, and an engine passed anywhere a method
is taken runs as itself."""

import dataclasses
import warnings

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import least_squares

import jaxcal
from jaxcal.apps import compare
from jaxcal.core import model
from jaxcal.core import status as st
from jaxcal.core.engines import (BFGS, ENGINES, LM, AbstractEngine, Dogleg, Ellipsoid, GaussNewton, Optimistix,
                                 ThinShell, get, solve)
from jaxcal.sim import simulator

from _problems import engines_quick_first

USER_SOLVERS = {
    "indirect-lm": Optimistix(optx.IndirectLevenbergMarquardt(rtol=1e-8, atol=1e-10)),
    "bfgs": Optimistix(optx.BFGS(rtol=1e-8, atol=1e-10)),
}


@pytest.fixture(scope="module")
def units():
    """Four simulated accelerometers (36 paper positions) and scipy's least-squares σ of each."""
    sims = [simulator.simulate(preset="adis16405-random", sensor="acc", seed=30 + i) for i in range(4)]
    y = np.stack([s.acc for s in sims])
    ref = 1000.0
    sig = []
    for yy in y:
        f = lambda v: np.asarray(model.residuals(model.from_vector(v), yy, ref))
        x0 = np.asarray(model.to_vector(model.Params.identity()))
        ls = least_squares(f, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=10000)
        sig.append(float(model.sigma(model.from_vector(ls.x), yy, ref)))
    return y, ref, np.array(sig)


def test_the_registry_names_each_engine_by_its_own_name():
    assert list(ENGINES) == ["lm", "gn", "dogleg", "bfgs", "thinshell", "ellipsoid"]
    for name, engine in ENGINES.items():
        assert isinstance(engine, AbstractEngine) and engine.name == name
        assert get(name) is engine and get(engine) is engine
    with pytest.raises(ValueError, match="unknown method 'newton'.*lm, gn, dogleg, bfgs, thinshell, ellipsoid"):
        get("newton")


def test_the_cli_choices_come_from_the_registry(run_cli):
    code, _, err = run_cli("calibrate", "x.csv", "--reference", "1", "--method", "newton")
    assert code == 2
    assert "choose from 'lm', 'gn', 'dogleg', 'bfgs', 'thinshell', 'ellipsoid'" in err


@pytest.mark.parametrize("build,setting", [
    (lambda: ThinShell(mode="fast"), "mode"),
    (lambda: ThinShell(shrink=1.0), "shrink"),
    (lambda: ThinShell(rounds=0), "rounds"),
    (lambda: ThinShell(sweeps=2.5), "sweeps"),
    (lambda: ThinShell(faithful_sweeps=-1), "faithful_sweeps"),
    (lambda: LM(max_steps=0), "max_steps"),
    (lambda: GaussNewton(rtol=-1.0), "rtol"),
    (lambda: Dogleg(atol="small"), "atol"),
    (lambda: BFGS(max_steps=1.5), "max_steps"),
    (lambda: Optimistix("lm"), "solver"),
    (lambda: Optimistix(optx.BFGS(rtol=1e-8, atol=1e-10), max_steps=0), "max_steps"),
])
def test_an_invalid_setting_fails_when_the_engine_is_built(build, setting):
    with pytest.raises(ValueError, match=setting):
        build()


def test_solve_refuses_what_is_not_an_engine():
    with pytest.raises(TypeError, match="expected an engine"):
        solve(3, jnp.ones((9, 3)), 1.0)


@pytest.mark.parametrize("name", engines_quick_first(USER_SOLVERS, quick=()))
def test_an_optimistix_solver_reaches_scipys_sigma_through_calibrate_and_the_batch(units, name):
    y, ref, sig = units
    engine = USER_SOLVERS[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        single = [jaxcal.calibrate(yy, ref, method=engine) for yy in y]
    assert all(c.converged for c in single), [c.reason for c in single]
    np.testing.assert_allclose([c.sigma_after for c in single], sig, rtol=1e-6)
    assert {c.method for c in single} == {engine.name} and engine.name.startswith("optimistix.")
    batch = jaxcal.calibrate_batch(y, ref, method=engine)
    assert batch.converged.all(), batch.reasons()
    np.testing.assert_allclose(batch.sigma_after, sig, rtol=1e-6)
    assert set(batch.columns()["method"]) == {engine.name}


def test_faithful_thinshell_runs_wherever_it_is_passed(units, tmp_path, run_cli):
    """The mode lives in the engine alone: `calibrate`, the batch, the comparison and the CLI
    all run the faithful search when handed `ThinShell(mode="faithful")` (its reason, its
    fixed evaluation count), and the default mode otherwise."""
    y, ref, _ = units
    faithful = ThinShell(mode="faithful")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        cal = jaxcal.calibrate(y[0], ref, method=faithful)
        default = jaxcal.calibrate(y[0], ref, method="thinshell")
    assert cal.reason.startswith("intervals closed (faithful search")
    assert cal.evaluations == 3 * 9 * faithful.faithful_sweeps
    assert default.evaluations > cal.evaluations and default.reason == "converged"
    b = jaxcal.calibrate_batch(y, ref, method=faithful)
    assert all(r.startswith("intervals closed (faithful search") for r in b.reasons())
    np.testing.assert_array_equal(b.evaluations, 3 * 9 * faithful.faithful_sweeps)
    prob = compare.Problem("p", y, ref, np.zeros((len(y), 9)), np.ones((len(y), 9)))
    run = compare.run_strategy(prob, faithful, timing_units=1)
    np.testing.assert_allclose(run["vector"], b.vector, rtol=0, atol=1e-6 * ref)
    assert compare.strategy_engine(faithful)[0] == "thinshell (faithful)"
    path = tmp_path / "acc.csv"
    jaxcal.files.io.write_csv(path, {"x": y[0][:, 0], "y": y[0][:, 1], "z": y[0][:, 2]})
    code, out, _ = run_cli("calibrate", str(path), "--reference", "1000", "--method", "thinshell",
                           "--thinshell-mode", "faithful")
    assert code == 0 and "method thinshell (faithful): converged (intervals closed" in out


def test_statuses_carry_their_messages():
    assert st.NAMES == ("converged", "max_steps", "singular", "diverged", "nonfinite", "other")
    for name in st.NAMES:
        item = getattr(st.Status, name)
        assert st.name(item) == name and st.name(int(st.code(item))) == name
        assert st.message(item) == st.Status[item]
    assert st.message(st.Status.max_steps) == "not converged: the step limit was reached"
    # optimistix's results are mapped by name, not by position
    assert st.name(st.from_optimistix(optx.RESULTS.successful)) == "converged"
    assert st.name(st.from_optimistix(optx.RESULTS.nonlinear_max_steps_reached)) == "max_steps"
    assert st.name(st.from_optimistix(optx.RESULTS.nonlinear_divergence)) == "diverged"


def test_max_steps_is_a_setting_of_the_engine(units):
    y, ref, _ = units
    far = model.Params(0.0, 0.0, 0.0, np.ones(3) * 1.3, np.array([80.0, -60.0, 40.0]))
    with pytest.warns(RuntimeWarning, match="step limit"):
        res = jaxcal.calibrate(y[0], ref, method=dataclasses.replace(LM(), max_steps=1), init=far)
    assert not res.converged and res.iterations == 1


def test_ellipsoid_is_one_closed_form_step(units):
    y, ref, _ = units
    sol = solve(Ellipsoid(), y[0], ref)
    assert st.name(sol.status) == "converged" and int(sol.iterations) == 1
