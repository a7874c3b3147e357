"""`jaxcal.fit`, the traced calibration: its derivative is the implicit-function derivative
of the least-squares optimum, for every engine that reaches one, under jit and vmap, in
forward and reverse mode; NaN where there is no optimum; an error where there never is."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import least_squares

import jaxcal
from jaxcal.core import model
from jaxcal.core.engines import ENGINES, LM, Optimistix, Robust, ThinShell
from jaxcal.sim import simulator

from _problems import engines_quick_first

REF = 1000.0
#: Every registered engine that ends at the least-squares optimum, and a user's optimistix solver.
OPTIMUM_ENGINES = {**{n: e for n, e in ENGINES.items() if n != "ellipsoid"},
                   "optimistix-bfgs": Optimistix(optx.BFGS(rtol=1e-10, atol=1e-12))}


@pytest.fixture(scope="module")
def unit():
    """36 accelerometer positions and an independent derivative of the optimum: scipy's
    MINPACK optimum in model units, then dv/dy = −(∂G/∂v)⁻¹ ∂G/∂y with G = ∇ᵥ ½Σr² of the
    model-unit residuals (dense, numpy's solve)."""
    y = simulator.simulate(preset="adis16405-random", sensor="acc", seed=5).acc
    f = lambda v: np.asarray(model.residuals(model.from_vector(v), y, REF))
    x0 = np.asarray(model.to_vector(model.Params.identity()))
    v = least_squares(f, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=10000).x
    F = lambda vv, yy: 0.5 * jnp.sum(model.residuals(model.from_vector(vv), yy, REF) ** 2)
    Hvv = np.asarray(jax.hessian(F, argnums=0)(jnp.asarray(v), jnp.asarray(y)))
    Hvy = np.asarray(jax.jacfwd(jax.grad(F, argnums=0), argnums=1)(jnp.asarray(v), jnp.asarray(y)))  # (9, m, 3)
    dvdy = -np.linalg.solve(Hvv, Hvy.reshape(9, -1)).reshape(9, *y.shape)
    return jnp.asarray(y), v, dvdy


#: One jitted fit per engine (value, forward and reverse Jacobians), shared by the tests below
#: so that each engine compiles once.
_JITTED = {}


def _jitted(name):
    if name not in _JITTED:
        engine = OPTIMUM_ENGINES[name]
        f = jax.jit(lambda yy, r: jaxcal.fit(yy, r, engine).vector)
        _JITTED[name] = (f, jax.jit(jax.jacfwd(f, argnums=(0, 1))), jax.jit(jax.jacrev(f)))
    return _JITTED[name]


@pytest.mark.parametrize("name", engines_quick_first(OPTIMUM_ENGINES))
def test_the_derivative_is_the_implicit_function_derivative(unit, name):
    y, v_ref, dvdy = unit
    f, jf, jr = _jitted(name)
    np.testing.assert_allclose(np.asarray(f(y, REF)), v_ref, rtol=1e-7, atol=1e-9)
    scale = np.abs(dvdy).max(axis=(1, 2), keepdims=True)
    J = np.asarray(jf(y, REF)[0])
    assert np.max(np.abs(J - dvdy) / scale) < 1e-6
    # reverse mode (the tangent rule transposed) is the same derivative
    assert np.max(np.abs(np.asarray(jr(y, REF)) - J) / scale) < 1e-12


@pytest.mark.parametrize("name", engines_quick_first(OPTIMUM_ENGINES))
def test_the_derivative_matches_finite_differences(unit, name):
    """Central differences of the fitted vector (h = 0.01 mg, well inside the noise) against
    the derivative, for readings and the reference. Within 5e-5 of each parameter's largest
    entry: the BFGS engines stop less precisely than the others, and their stopping noise
    over 2h is what the differences carry (the others agree to ~1e-9)."""
    y, _, _ = unit
    f, jf, _ = _jitted(name)
    J, dref = (np.asarray(x) for x in jf(y, REF))
    scale = np.abs(J).max(axis=(1, 2))
    rng = np.random.default_rng(0)
    for _ in range(3):
        i, k = rng.integers(len(y)), rng.integers(3)
        h = np.zeros(y.shape)
        h[i, k] = 1e-2
        fd = (np.asarray(f(y + h, REF)) - np.asarray(f(y - h, REF))) / 2e-2
        assert np.max(np.abs(J[:, i, k] - fd) / scale) < 5e-5, (i, k)
    fd = (np.asarray(f(y, REF + 10.0)) - np.asarray(f(y, REF - 10.0))) / 20.0  # sf is linear in |y|: no truncation
    np.testing.assert_allclose(dref, fd, rtol=1e-5, atol=5e-5 * np.abs(dref).max())
    # sf ∝ |y| and the angles and biases do not depend on it: the exact answer
    v = np.asarray(f(y, REF))
    np.testing.assert_allclose(dref[3:6], v[3:6] / REF, rtol=1e-6)


@pytest.mark.parametrize("name", engines_quick_first(OPTIMUM_ENGINES))
def test_fit_vmaps_and_jits_with_its_gradient(unit, name):
    y, _, _ = unit
    engine = OPTIMUM_ENGINES[name]
    ys = jnp.stack([y, y * 1.001 + 0.5])
    grad = jax.grad(lambda yy: jaxcal.fit(yy, REF, engine).vector[3])
    g = np.asarray(jax.jit(jax.vmap(grad))(ys))
    _, jf, _ = _jitted(name)
    np.testing.assert_allclose(g[0], np.asarray(jf(ys[0], REF)[0])[3], rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(g[1], np.asarray(jf(ys[1], REF)[0])[3], rtol=1e-8, atol=1e-14)


@pytest.mark.slow
def test_second_derivatives_are_the_derivatives_of_the_first(unit):
    """Differentiated twice (a Hessian; a gradient of a sensitivity), the optimum moves with
    the data through the same rule. Known answer: sf is proportional to |y|, so its second
    derivative in the reference is 0 (the rule once took the optimum as a constant of the
    data: -2e-6 here, and 20 % off in the readings)."""
    y, _, _ = unit
    sf = lambda r: jaxcal.fit(y, r).vector[3]
    d1, d2 = jax.jit(jax.grad(sf)), jax.jit(jax.grad(jax.grad(sf)))
    assert abs(float(d2(REF))) < 1e-9 * abs(float(d1(REF))) / REF  # d1/REF: the size of the old error
    g = jax.grad(lambda a: jaxcal.fit(a, REF).vector[6])
    hvp = jax.jit(lambda a, e: jax.jvp(g, (a,), (e,))[1])  # a column of the Hessian in the readings
    g = jax.jit(g)
    for i, k in ((0, 0), (7, 2)):
        e = np.zeros(y.shape)
        e[i, k] = 1e-2
        fd = (np.asarray(g(y + e)) - np.asarray(g(y - e))) / 2e-2
        np.testing.assert_allclose(np.asarray(hvp(y, e / 1e-2)), fd, rtol=1e-4, atol=1e-5 * np.abs(fd).max())


@pytest.mark.slow
def test_nan_padding_is_safe_in_reverse_mode(unit):
    y, _, _ = unit
    padded = jnp.concatenate([y, jnp.full((5, 3), jnp.nan)])
    mask = jnp.arange(len(padded)) < len(y)
    for name in ("lm", "ellipsoid"):  # the implicit derivative (every iterative engine's) and the direct one
        g = jax.jit(jax.grad(lambda a: jaxcal.fit(a, REF, name, mask=mask).vector[5]))(padded)
        g0 = jax.jit(jax.grad(lambda a: jaxcal.fit(a, REF, name).vector[5]))(y)
        assert np.all(np.isfinite(np.asarray(g))), name
        np.testing.assert_array_equal(np.asarray(g[len(y):]), 0.0)
        np.testing.assert_allclose(np.asarray(g[: len(y)]), np.asarray(g0), rtol=1e-9, atol=1e-14)


#: Engines stopped before their optimum: an optimistix solve after one step, the search
#: after one sweep (the NaN comes from the status, whichever engine set it).
UNCONVERGED = {"lm": LM(max_steps=1), "thinshell": ThinShell(rounds=1, sweeps=1, faithful_sweeps=1)}


@pytest.mark.parametrize("name", engines_quick_first(UNCONVERGED))
def test_an_unconverged_solve_has_a_nan_derivative(unit, name):
    y, _, _ = unit
    engine = UNCONVERGED[name]
    f = lambda a: jaxcal.fit(a, REF, engine).vector[3]
    assert int(jaxcal.fit(y, REF, engine).status) != 0
    assert np.isfinite(float(f(y)))  # the value is the solver's, as solve gives it
    assert np.all(np.isnan(np.asarray(jax.jit(jax.grad(f))(y))))
    assert np.all(np.isnan(np.asarray(jax.jit(jax.jacfwd(f))(y))))


def test_the_faithful_search_refuses_to_be_differentiated(unit):
    y, _, _ = unit
    with pytest.raises(ValueError, match="faithful Thin-Shell search .* no derivative"):
        jax.grad(lambda a: jaxcal.fit(a, REF, ThinShell(mode="faithful")).vector[3])(y)


def test_a_robust_fit_refuses_to_be_differentiated(unit):
    """IRLS is not the least-squares optimum: the implicit derivative of that optimum gave
    1e-5 for a position the robust fit had rejected (finite differences: 0)."""
    y, _, _ = unit
    with pytest.raises(TypeError, match="Robust fit is not the least-squares optimum.*mask="):
        jaxcal.fit(y, REF, Robust())


def test_the_ellipsoid_fit_is_differentiated_as_the_function_it_is(unit):
    y, _, _ = unit
    f = jax.jit(lambda a: jaxcal.fit(a, REF, "ellipsoid").vector)
    J = np.asarray(jax.jacfwd(f)(y))
    h = np.zeros(y.shape)
    h[2, 1] = 1e-3
    fd = (np.asarray(f(y + h)) - np.asarray(f(y - h))) / 2e-3
    np.testing.assert_allclose(J[:, 2, 1], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("call, use", [
    (lambda y: jaxcal.calibrate(y, REF).params.sf_x, r"jaxcal\.fit\(positions"),
    (lambda y: jaxcal.calibrate_batch(y[None], REF).vector.sum(), r"jax\.vmap\(lambda y, mask: jaxcal\.fit"),
    (lambda y: jaxcal.fit_compass(y, y, gravity=REF).compass.dip, r"jaxcal\.fit_compass_traced"),
    (lambda y: jaxcal.fit_compass_batch(y[None], y[None], field=500.0).theta.sum(), r"jax\.vmap over jaxcal\.fit_compass_traced"),
], ids=["calibrate", "calibrate_batch", "fit_compass", "fit_compass_batch"])
def test_the_host_calls_refuse_tracers_naming_the_traced_function(unit, call, use):
    """calibrate & co. stay the checked host calls on top of fit; traced, they say so and
    name the function to use (it was JAX's TracerArrayConversionError from their checks)."""
    y, _, _ = unit
    with pytest.raises(TypeError, match=r"checked host call and cannot be traced .* In traced code use " + use):
        jax.grad(call)(y)
