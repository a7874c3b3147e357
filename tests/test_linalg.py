"""The written-out small linear algebra (`jaxcal.core._linalg`) and the compressed least-squares
problem of the engines (`problem.Problem`), against numpy/LAPACK and the full residuals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.core import _linalg as la
from jaxcal.core import diagnostics as dg
from jaxcal.core import model
from jaxcal.core import problem as pb
from jaxcal.core.engines import solve
from jaxcal.sim import simulator


def _spd(rng, n, spread):
    A = rng.normal(size=(n + 2, n)) @ np.diag(np.logspace(0, spread, n))
    return A.T @ A, A


@pytest.mark.parametrize("spread", [0, 2, 4])
def test_cholesky_solves_and_inverse_diagonal_match_lapack(spread):
    rng = np.random.default_rng(spread)
    S, _ = _spd(rng, 9, spread)
    b = rng.normal(size=9)
    L = np.asarray(la.cholesky(jnp.asarray(S)))
    np.testing.assert_allclose(L, np.linalg.cholesky(S), atol=1e-13 * np.sqrt(np.abs(S).max()))
    x = np.linalg.solve(S, b)
    np.testing.assert_allclose(np.asarray(la.spd_solve(jnp.asarray(S), jnp.asarray(b))), x,
                               atol=1e-12 * np.abs(x).max() * 10.0**spread)
    np.testing.assert_allclose(np.asarray(la.inverse_diagonal(jnp.asarray(S))), np.diag(np.linalg.inv(S)),
                               rtol=1e-12 * 10.0**spread)
    B = rng.normal(size=(9, 4))  # several right-hand sides at once
    np.testing.assert_allclose(np.asarray(la.solve_lower(jnp.asarray(L), jnp.asarray(B))), np.linalg.solve(L, B),
                               rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(la.solve_upper(jnp.asarray(L.T), jnp.asarray(B))),
                               np.linalg.solve(L.T, B), rtol=1e-10, atol=1e-12)


def test_cholesky_of_a_singular_semidefinite_matrix_has_no_nan():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(10, 9))
    G = v @ v.T  # rank 9 of 10
    L = np.asarray(la.cholesky(jnp.asarray(G)))
    assert np.all(np.isfinite(L))
    np.testing.assert_allclose(L @ L.T, G, atol=1e-12 * np.abs(G).max())
    assert np.asarray(la.cholesky(jnp.ones((3, 3))))[1:, 1:].max() == 0.0  # rank one: zero columns


def test_qr_r_keeps_norms_and_condition_number_matches_svd():
    rng = np.random.default_rng(1)
    for spread in (0, 3, 6, 9):
        A = rng.normal(size=(10, 9)) @ np.diag(np.logspace(0, spread, 9))
        R = np.asarray(la.qr_r(jnp.asarray(A)))
        assert np.allclose(np.tril(R, -1), 0.0)
        np.testing.assert_allclose(R.T @ R, A.T @ A, rtol=1e-10, atol=1e-12 * np.abs(A.T @ A).max())
        assert float(la.condition_number(jnp.asarray(A))) == pytest.approx(np.linalg.cond(A), rel=1e-6)
    assert float(la.condition_number(jnp.asarray(np.ones((5, 2))))) >= 1e15  # rank deficient


def test_vmapped_factorisations_equal_one_at_a_time():
    rng = np.random.default_rng(2)
    S = np.stack([_spd(rng, 9, 2)[0] for _ in range(5)])
    batched = np.asarray(jax.vmap(la.cholesky)(jnp.asarray(S)))
    single = np.stack([np.asarray(la.cholesky(jnp.asarray(s))) for s in S])
    np.testing.assert_allclose(batched, single, rtol=1e-15, atol=0)


# --- the compressed problem ---------------------------------------------------------------

@pytest.fixture(scope="module")
def unit():
    s = simulator.simulate(preset="adis16405-random", sensor="acc", seed=11)
    return jnp.asarray(s.acc), s


def test_quadric_reproduces_the_model_residuals():
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = model.Params(*rng.normal(scale=0.02, size=3), 1 + rng.normal(scale=0.05, size=3),
                         rng.normal(scale=30, size=3))
        y = rng.normal(size=(36, 3)) * 1000
        c, s = rng.normal(scale=50, size=3), 900.0
        lhs = np.asarray(model.residuals(p, y, 1000.0)) / 1e6
        rhs = np.asarray(model.quadric_features((y - c) / s) @ model.quadric(p, 1000.0, c, s))
        np.testing.assert_allclose(rhs, lhs, atol=1e-13 * np.abs(lhs).max())


def test_compressed_residuals_have_the_full_sum_of_squares_normal_matrix_and_gradient(unit):
    y, _ = unit
    mask = jnp.ones(len(y), bool)
    prob = pb.compress(y, 1000.0, mask)
    u = pb.normalise(pb.initial_vector(y, 1000.0) * (1 + 1e-3), 1000.0)
    r_full = np.asarray(pb.scaled_residuals(u, (y, 1000.0, mask)))
    J_full = np.asarray(jax.jacfwd(pb.scaled_residuals)(u, (y, 1000.0, mask)))
    r = np.asarray(pb.compressed_residuals(u, prob))
    J = np.asarray(jax.jacfwd(pb.compressed_residuals)(u, prob))
    assert r.shape == (10,) and J.shape == (10, 9)
    assert r @ r == pytest.approx(r_full @ r_full, rel=1e-9)
    np.testing.assert_allclose(J.T @ J, J_full.T @ J_full, rtol=1e-9, atol=1e-12 * np.abs(J_full.T @ J_full).max())
    np.testing.assert_allclose(J.T @ r, J_full.T @ r_full, rtol=1e-7, atol=1e-9 * np.abs(J_full.T @ r_full).max())


def test_masked_rows_do_not_enter_the_compressed_problem(unit):
    y, _ = unit
    mask = np.ones(len(y), bool)
    mask[[2, 5, 7]] = False
    yy = np.asarray(y).copy()
    yy[[2, 5, 7]] = np.nan
    a = pb.compress(jnp.asarray(yy), 1000.0, jnp.asarray(mask))
    b = pb.compress(y[mask], 1000.0)
    np.testing.assert_allclose(np.asarray(a.L), np.asarray(b.L), rtol=1e-12, atol=1e-12)


def test_exact_data_are_fitted_exactly_and_converge_at_once():
    """Noise-free readings lie on an exact ellipsoid: the ellipsoid fit is the truth, and LM
    stops at once with 'converged' (its residuals are rounding, where the gradient test
    means nothing)."""
    rng = np.random.default_rng(4)
    truth = simulator.random_unit("acc", rng)
    dirs = rng.normal(size=(36, 3))
    y = np.asarray(model.invert(truth, 1000.0 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)))
    v = np.asarray(solve("ellipsoid", jnp.asarray(y), 1000.0).vector)
    np.testing.assert_allclose(v, np.asarray(model.to_vector(truth)), rtol=1e-9, atol=1e-9)
    sol = solve("lm", jnp.asarray(y), 1000.0)
    assert int(sol.status) == 0 and int(sol.iterations) <= 3
    np.testing.assert_allclose(np.asarray(sol.vector), np.asarray(model.to_vector(truth)), rtol=1e-9, atol=1e-9)


def test_planarity_and_crb_without_lapack_match_numpy(unit):
    y, _ = unit
    c = np.asarray(y) - np.asarray(y).mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    assert float(dg.planarity(y)) == pytest.approx(sv[-1] / sv[0], rel=1e-3)
    flat = np.asarray(y).copy()
    flat[:, 2] = 5.0
    assert float(dg.planarity(jnp.asarray(flat))) < 1e-6
    v = solve("lm", y, 1000.0).vector
    full = np.sqrt(np.diag(np.linalg.inv(np.asarray(dg.crb_information(v, y, 1000.0, 0.9)))))
    np.testing.assert_allclose(np.asarray(dg.crb_sd(v, y, 1000.0, 0.9)), full, rtol=1e-9)
    J = np.asarray(jax.jacfwd(lambda w: model.residuals(model.from_vector(w), y, 1000.0))(v))
    sd = 0.9 * np.asarray(dg.residual_sd_factor(v, y))
    info = (J / sd[:, None]).T @ (J / sd[:, None])  # the textbook sum over positions
    np.testing.assert_allclose(np.asarray(dg.crb_information(v, y, 1000.0, 0.9)), info, rtol=1e-8,
                               atol=1e-10 * np.abs(info).max())


def test_masked_nan_rows_change_neither_the_sphere_fit_nor_the_solve(unit):
    """Masked rows may hold NaN: the sphere fit (the Thin-Shell intervals, the LM's second
    start candidate) used to read them and return NaN."""
    y, _ = unit
    yy = jnp.concatenate([y, jnp.full((4, 3), jnp.nan)])
    mask = jnp.arange(len(yy)) < len(y)
    for a, b in zip(pb.sphere_fit(yy, mask), pb.sphere_fit(y)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    for method in ("lm", "ellipsoid"):
        a = np.asarray(solve(method, yy, 1000.0, mask=mask).vector)
        b = np.asarray(solve(method, y, 1000.0).vector)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)
