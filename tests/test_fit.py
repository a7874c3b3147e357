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
from jaxcal.core.engines import ENGINES, LM, Optimistix, ThinShell
from jaxcal.sim import simulator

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


@pytest.mark.parametrize("name", list(OPTIMUM_ENGINES))
def test_the_derivative_is_the_implicit_function_derivative(unit, name):
    y, v_ref, dvdy = unit
    engine = OPTIMUM_ENGINES[name]
    f = jax.jit(lambda yy: jaxcal.fit(yy, REF, engine).vector)
    np.testing.assert_allclose(np.asarray(f(y)), v_ref, rtol=1e-7, atol=1e-9)
    J = np.asarray(jax.jacfwd(f)(y))
    scale = np.abs(dvdy).max(axis=(1, 2), keepdims=True)
    assert np.max(np.abs(J - dvdy) / scale) < 1e-6


def test_reverse_mode_equals_forward_mode(unit):
    y, _, dvdy = unit
    f = jax.jit(lambda yy: jaxcal.fit(yy, REF).vector)
    Jf, Jr = np.asarray(jax.jacfwd(f)(y)), np.asarray(jax.jacrev(f)(y))
    assert np.max(np.abs(Jr - Jf) / np.abs(dvdy).max(axis=(1, 2), keepdims=True)) < 1e-12


def test_the_derivative_matches_finite_differences(unit):
    y, _, _ = unit
    f = jax.jit(lambda yy, r: jaxcal.fit(yy, r).vector)
    J = np.asarray(jax.jacfwd(f)(y, REF))
    dref = np.asarray(jax.jacfwd(f, argnums=1)(y, REF))
    rng = np.random.default_rng(0)
    for _ in range(3):
        i, k = rng.integers(len(y)), rng.integers(3)
        h = np.zeros(y.shape)
        h[i, k] = 1e-3
        fd = (np.asarray(f(y + h, REF)) - np.asarray(f(y - h, REF))) / 2e-3
        np.testing.assert_allclose(J[:, i, k], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    fd = (np.asarray(f(y, REF + 0.01)) - np.asarray(f(y, REF - 0.01))) / 0.02
    np.testing.assert_allclose(dref, fd, rtol=1e-5, atol=1e-12)


def test_fit_vmaps_and_jits_with_its_gradient(unit):
    y, _, _ = unit
    ys = jnp.stack([y, y * 1.001 + 0.5])
    grad = jax.grad(lambda yy: jaxcal.fit(yy, REF).vector[3])
    g = jax.jit(jax.vmap(grad))(ys)
    g0 = jax.jit(grad)(ys[1])
    np.testing.assert_allclose(np.asarray(g[1]), np.asarray(g0), rtol=1e-10, atol=1e-15)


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


def test_an_unconverged_solve_has_a_nan_derivative(unit):
    y, _, _ = unit
    f = lambda a: jaxcal.fit(a, REF, LM(max_steps=1)).vector[3]
    assert int(jaxcal.fit(y, REF, LM(max_steps=1)).status) != 0
    assert np.all(np.isnan(np.asarray(jax.jit(jax.grad(f))(y))))
    assert np.all(np.isnan(np.asarray(jax.jit(jax.jacfwd(f))(y))))


def test_the_faithful_search_refuses_to_be_differentiated(unit):
    y, _, _ = unit
    with pytest.raises(ValueError, match="faithful Thin-Shell search .* no derivative"):
        jax.grad(lambda a: jaxcal.fit(a, REF, ThinShell(mode="faithful")).vector[3])(y)


def test_the_ellipsoid_fit_is_differentiated_as_the_function_it_is(unit):
    y, _, _ = unit
    f = jax.jit(lambda a: jaxcal.fit(a, REF, "ellipsoid").vector)
    J = np.asarray(jax.jacfwd(f)(y))
    h = np.zeros(y.shape)
    h[2, 1] = 1e-3
    fd = (np.asarray(f(y + h)) - np.asarray(f(y - h))) / 2e-3
    np.testing.assert_allclose(J[:, 2, 1], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
