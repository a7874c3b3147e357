"""The sensor error model (eq. 5), σ (eq. 7) and the norm RMSE of `jaxcal.core.model`."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.core import model
from jaxcal.core.model import Params


def random_params(rng, n=None) -> Params:
    """Parameters well away from the identity (so a wrong formula cannot pass): angles of a
    few degrees, scale factors ±20 %, biases of tens of units. `n` units if given."""
    shape = () if n is None else (n,)
    return Params(
        rng.normal(scale=0.05, size=shape),
        rng.normal(scale=0.05, size=shape),
        rng.normal(scale=0.05, size=shape),
        rng.uniform(0.8, 1.2, size=shape + (3,)),
        rng.normal(scale=30.0, size=shape + (3,)),
    )


def numpy_sem(p: Params, y_m):
    """Eq. 5 written out in numpy: T · SF · (y_m − b)."""
    T = np.array([[1.0, 0.0, 0.0],
                  [float(p.alpha_yx), 1.0, 0.0],
                  [float(p.alpha_zx), float(p.alpha_zy), 1.0]])
    SF = np.diag(np.asarray(p.sf))
    return (T @ SF @ (np.asarray(y_m) - np.asarray(p.bias)).T).T


# --- apply and invert -------------------------------------------------------------------

def test_invert_then_apply_is_identity():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = random_params(rng)
        y_p = rng.normal(scale=500.0, size=(200, 3))
        y_m = model.invert(p, y_p)
        assert np.max(np.abs(np.asarray(y_m) - y_p)) > 1.0  # the parameters do something
        back = np.asarray(model.apply(p, y_m))
        assert np.max(np.abs(back - y_p)) <= 1e-12 * np.max(np.abs(y_p))


def test_apply_then_invert_is_identity():
    rng = np.random.default_rng(1)
    for _ in range(20):
        p = random_params(rng)
        y_m = rng.normal(scale=500.0, size=(200, 3))
        back = np.asarray(model.invert(p, model.apply(p, y_m)))
        assert np.max(np.abs(back - y_m)) <= 1e-12 * np.max(np.abs(y_m))


def test_apply_is_eq5_and_matrix_is_T_times_SF():
    rng = np.random.default_rng(2)
    p = random_params(rng)
    y_m = rng.normal(scale=300.0, size=(50, 3))
    np.testing.assert_allclose(np.asarray(model.apply(p, y_m)), numpy_sem(p, y_m), rtol=1e-13, atol=1e-11)
    M = np.asarray(model.matrix(p))
    assert M[0, 1] == M[0, 2] == M[1, 2] == 0.0  # lower triangular: platform x = sensor x
    T = np.array([[1, 0, 0], [float(p.alpha_yx), 1, 0], [float(p.alpha_zx), float(p.alpha_zy), 1]])
    np.testing.assert_allclose(M, T @ np.diag(np.asarray(p.sf)), rtol=1e-15, atol=1e-15)


def test_apply_batches_over_leading_axes():
    rng = np.random.default_rng(3)
    p = random_params(rng)
    y = rng.normal(size=(4, 5, 3))
    out = np.asarray(model.apply(p, y))
    assert out.shape == (4, 5, 3)
    np.testing.assert_allclose(out.reshape(20, 3), np.asarray(model.apply(p, y.reshape(20, 3))), rtol=1e-14, atol=1e-12)


def test_identity_is_a_no_op():
    rng = np.random.default_rng(4)
    y = rng.normal(scale=100.0, size=(30, 3))
    ident = Params.identity()
    np.testing.assert_array_equal(np.asarray(model.apply(ident, y)), y)
    np.testing.assert_array_equal(np.asarray(model.invert(ident, y)), y)
    np.testing.assert_array_equal(np.asarray(model.matrix(ident)), np.eye(3))
    np.testing.assert_array_equal(np.asarray(model.to_vector(ident)), [0, 0, 0, 1, 1, 1, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(model.residuals(ident, y, 2.0)), np.sum(y**2, axis=1) - 4.0, rtol=1e-15)


def test_params_are_float64():
    p = Params(0, 0, 0, [1, 1, 1], [0, 0, 0])  # integers in, float64 out
    for leaf in jax.tree_util.tree_leaves(p):
        assert leaf.dtype == jnp.float64
    assert model.apply(p, jnp.ones((2, 3))).dtype == jnp.float64


# --- vmap and jit -------------------------------------------------------------------------

def test_vmap_over_units_equals_a_loop():
    rng = np.random.default_rng(5)
    units = random_params(rng, n=6)
    y = rng.normal(scale=400.0, size=(6, 21, 3))
    ref = 481.25
    got_apply = np.asarray(jax.vmap(model.apply)(units, y))
    got_sigma = np.asarray(jax.vmap(model.sigma, in_axes=(0, 0, None))(units, y, ref))
    got_rmse = np.asarray(jax.vmap(model.norm_rmse, in_axes=(0, 0, None))(units, y, ref))
    got_shared = np.asarray(jax.vmap(model.invert, in_axes=(0, None))(units, y[0]))
    apply, sigma, rmse, invert = (jax.jit(f) for f in (model.apply, model.sigma, model.norm_rmse, model.invert))
    for u in range(6):
        p = jax.tree_util.tree_map(lambda leaf: leaf[u], units)
        np.testing.assert_allclose(got_apply[u], np.asarray(apply(p, y[u])), rtol=1e-13, atol=1e-11)
        np.testing.assert_allclose(got_sigma[u], float(sigma(p, y[u], ref)), rtol=1e-13)
        np.testing.assert_allclose(got_rmse[u], float(rmse(p, y[u], ref)), rtol=1e-13)
        np.testing.assert_allclose(got_shared[u], np.asarray(invert(p, y[0])), rtol=1e-13, atol=1e-11)
    assert len(set(np.round(got_sigma, 6))) == 6  # the units really differ


def test_to_vector_from_vector_batched():
    rng = np.random.default_rng(6)
    v = rng.normal(size=(4, 9))
    np.testing.assert_array_equal(np.asarray(model.to_vector(model.from_vector(v))), v)
    p = model.from_vector(v)
    assert p.sf.shape == (4, 3) and p.alpha_zy.shape == (4,)
    np.testing.assert_array_equal(np.asarray(p.bias), v[:, 6:9])
    np.testing.assert_array_equal(np.asarray(p.alpha_zx), v[:, 1])


def test_jit_equals_eager():
    rng = np.random.default_rng(7)
    p = random_params(rng)
    y = rng.normal(scale=400.0, size=(36, 3))
    assert float(jax.jit(model.sigma)(p, y, 1000.0)) == pytest.approx(float(model.sigma(p, y, 1000.0)), rel=1e-13)
    np.testing.assert_allclose(np.asarray(jax.jit(model.invert)(p, y)), np.asarray(model.invert(p, y)), rtol=1e-13, atol=1e-11)


# --- σ and RMSE against hand-computed values -------------------------------------------

# A four-position example small enough to check by eye. With α_yx = 0.5, α_zy = 0.25,
# SF = diag(2, 1, 1), b = (1, 0, 0):
#   (1.5, 0, 0) → u = (0.5, 0, 0) → SF·u = (1, 0, 0) → T·SF·u = (1, 0.5, 0)
#   (1,   1, 0) → u = (0, 1, 0)   → (0, 1, 0)       → (0, 1, 0.25)
#   (1,   0, 1) → u = (0, 0, 1)   → (0, 0, 1)       → (0, 0, 1)
#   (0.5, 0, 0) → u = (−0.5, 0, 0)→ (−1, 0, 0)      → (−1, −0.5, 0)
HAND_PARAMS = Params(0.5, 0.0, 0.25, [2.0, 1.0, 1.0], [1.0, 0.0, 0.0])
HAND_Y_M = np.array([[1.5, 0, 0], [1, 1, 0], [1, 0, 1], [0.5, 0, 0]], dtype=float)
HAND_Y_P = np.array([[1, 0.5, 0], [0, 1, 0.25], [0, 0, 1], [-1, -0.5, 0]], dtype=float)


def test_hand_example_apply():
    np.testing.assert_allclose(np.asarray(model.apply(HAND_PARAMS, HAND_Y_M)), HAND_Y_P, atol=1e-15)


def test_hand_example_sigma_and_rmse():
    # |ŷ|² = 1.25, 1.0625, 1, 1.25 against |y| = 1: residuals 0.25, 0.0625, 0, 0.25.
    np.testing.assert_allclose(np.asarray(model.residuals(HAND_PARAMS, HAND_Y_M, 1.0)), [0.25, 0.0625, 0, 0.25],
                               atol=1e-15)
    sigma = math.sqrt((0.25**2 + 0.0625**2 + 0.0 + 0.25**2) / (4 - 1))  # eq. 7, m − 1 = 3
    assert float(model.sigma(HAND_PARAMS, HAND_Y_M, 1.0)) == pytest.approx(sigma, rel=1e-14)
    norms = [math.sqrt(1.25), math.sqrt(1.0625), 1.0, math.sqrt(1.25)]
    np.testing.assert_allclose(np.asarray(model.norm_errors(HAND_PARAMS, HAND_Y_M, 1.0)), np.array(norms) - 1.0,
                               atol=1e-15)
    rmse = math.sqrt(sum((n - 1.0) ** 2 for n in norms) / 4)  # mean over m, not m − 1
    assert float(model.norm_rmse(HAND_PARAMS, HAND_Y_M, 1.0)) == pytest.approx(rmse, rel=1e-14)


def test_sigma_and_rmse_match_numpy_formulas_on_random_data():
    rng = np.random.default_rng(8)
    p = random_params(rng)
    y_m = rng.normal(scale=300.0, size=(21, 3))
    ref = 481.25
    y_p = numpy_sem(p, y_m)
    sq = np.sum(y_p**2, axis=1)
    sigma = np.sqrt(np.sum((sq - ref**2) ** 2) / (len(y_m) - 1))
    rmse = np.sqrt(np.mean((np.sqrt(sq) - ref) ** 2))
    assert float(model.sigma(p, y_m, ref)) == pytest.approx(sigma, rel=1e-12)
    assert float(model.norm_rmse(p, y_m, ref)) == pytest.approx(rmse, rel=1e-12)


def test_sigma_is_zero_on_exact_data():
    rng = np.random.default_rng(9)
    p = random_params(rng)
    d = rng.normal(size=(36, 3))
    y_p = 1000.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    y_m = model.invert(p, y_p)
    assert float(model.sigma(p, y_m, 1000.0)) < 1e-8  # units² on |y|² = 1e6
    assert float(model.norm_rmse(p, y_m, 1000.0)) < 1e-10
    assert float(model.sigma(Params.identity(), y_m, 1000.0)) > 1e3  # uncorrected: far off


def test_residuals_about_are_the_residuals_at_base_plus_delta():
    """`residuals_about(base, delta)` is `residuals(base + delta)`, for offsets from tiny to
    as large as the parameters themselves (checked against an 80-bit numpy evaluation)."""
    rng = np.random.default_rng(12)
    y_m = rng.normal(scale=300.0, size=(21, 3))
    ref = 481.25
    for scale in (1e-12, 1e-6, 1e-2, 0.3):
        base, off = random_params(rng), random_params(rng)
        delta = Params(scale * off.alpha_yx, scale * off.alpha_zx, scale * off.alpha_zy,
                       scale * (off.sf - 1.0), scale * off.bias)
        v = np.asarray(model.to_vector(base), np.longdouble) + np.asarray(model.to_vector(delta), np.longdouble)
        T = np.array([[1, 0, 0], [v[0], 1, 0], [v[1], v[2], 1]], np.longdouble)
        y_p = (T @ np.diag(v[3:6]) @ (y_m.astype(np.longdouble) - v[6:9]).T).T
        want = np.sum(y_p * y_p, axis=1) - np.longdouble(ref) ** 2
        got = np.asarray(model.residuals_about(base, delta, y_m, ref))
        scale_sq = float(np.max(np.sum(y_p * y_p, axis=1)))
        assert np.max(np.abs(got - want.astype(float))) <= 1e-14 * scale_sq, scale


def test_sigma_about_changes_smoothly_where_sigma_jumps_by_rounding():
    """Why the Thin-Shell search uses `sigma_about`: σ at points 1e-12..1e-9 apart (where a
    flat minimum's σ changes by ≈ ε of itself) jumps by ≈ 1e-13 of σ in `sigma`, which
    cancels |ŷ|² against |y|²; `sigma_about` moves by a few ε."""
    from jaxcal.sim import simulator

    sim = simulator.simulate(preset="adis16405-random", sensor="mag", seed=0)
    y, ref = jnp.asarray(sim.mag), 481.25
    # Near the optimum, where σ is small against |y|² (≈ 0.2 %; within 1e-3 of the truth).
    base = model.from_vector(model.to_vector(sim.truth["mag"]) * (1 + 1e-3 * np.linspace(-1, 1, 9)))
    rng = np.random.default_rng(13)
    direction = rng.normal(size=9) * np.r_[np.full(6, 1e-3), np.full(3, 0.5)]
    steps = np.linspace(1e-12, 1e-9, 40)[:, None] * direction
    about = jax.vmap(lambda d: model.sigma_about(base, model.from_vector(d), y, ref))(steps)
    plain = jax.vmap(lambda d: model.sigma(model.from_vector(model.to_vector(base) + d), y, ref))(steps)
    eps = np.finfo(float).eps
    s = float(about[0])
    expected = np.asarray(about)  # over 1e-9 its own change (the gradient at base) is linear
    trend = np.polyval(np.polyfit(np.arange(40), expected, 1), np.arange(40))
    assert np.max(np.abs(expected - trend)) <= 8 * eps * s
    assert np.max(np.abs(np.asarray(plain) - trend)) >= 100 * eps * s  # the jumps it avoids
    np.testing.assert_allclose(np.asarray(plain), expected, rtol=1e-12)


# --- mask ---------------------------------------------------------------------------------

@pytest.mark.parametrize("as_float", [False, True])
def test_mask_equals_dropping_the_masked_positions(as_float):
    rng = np.random.default_rng(10)
    p = random_params(rng)
    y = rng.normal(scale=300.0, size=(30, 3))
    keep = rng.random(30) < 0.6
    assert 5 < keep.sum() < 30
    mask = keep.astype(float) if as_float else keep
    # Masked-out rows may hold anything (padding): make them huge.
    y_padded = np.where(keep[:, None], y, 1e9)
    for f in (model.sigma, model.norm_rmse):
        want = float(f(p, y[keep], 481.25))
        assert float(f(p, y_padded, 481.25, mask)) == pytest.approx(want, rel=1e-12)
        assert float(f(p, y_padded, 481.25)) > 1e3 * want  # without the mask the padding counts


def test_mask_under_vmap_for_padded_batches():
    rng = np.random.default_rng(11)
    units = random_params(rng, n=3)
    y = rng.normal(scale=300.0, size=(3, 25, 3))
    counts = [25, 18, 11]
    mask = np.arange(25)[None, :] < np.array(counts)[:, None]
    got = np.asarray(jax.vmap(model.sigma, in_axes=(0, 0, None, 0))(units, y, 481.25, mask))
    for u, n in enumerate(counts):
        p = jax.tree_util.tree_map(lambda leaf: leaf[u], units)
        sq = np.sum(numpy_sem(p, y[u, :n]) ** 2, axis=1)  # eq. 7 on the first n positions only
        assert got[u] == pytest.approx(np.sqrt(np.sum((sq - 481.25**2) ** 2) / (n - 1)), rel=1e-12)


# --- gradient -----------------------------------------------------------------------------

def test_gradient_of_sigma_matches_central_differences():
    rng = np.random.default_rng(12)
    truth = random_params(rng)
    d = rng.normal(size=(36, 3))
    y_p = 481.25 * d / np.linalg.norm(d, axis=1, keepdims=True)
    y_m = np.asarray(model.invert(truth, y_p)) + rng.normal(scale=2.0, size=(36, 3))
    # Evaluate away from the optimum so no component of the gradient is trivially small.
    v0 = np.asarray(model.to_vector(truth)) + np.array([0.01, -0.02, 0.015, 0.01, -0.01, 0.02, 3.0, -2.0, 1.0])

    @jax.jit
    def f(v):
        return model.sigma(model.from_vector(v), y_m, 481.25)

    g = np.asarray(jax.grad(f)(jnp.asarray(v0)))
    fd = np.empty(9)
    for k in range(9):
        h = 1e-6 * max(1.0, abs(v0[k]))
        e = np.zeros(9)
        e[k] = h
        fd[k] = (float(f(v0 + e)) - float(f(v0 - e))) / (2 * h)
    assert np.all(np.abs(g) > 10.0)  # every parameter matters here (units² per unit)
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_gradient_through_the_pytree_equals_gradient_through_the_vector():
    rng = np.random.default_rng(13)
    p = random_params(rng)
    y = rng.normal(scale=300.0, size=(21, 3))
    gp = jax.jit(jax.grad(lambda q: model.sigma(q, y, 481.25)))(p)
    assert isinstance(gp, Params)
    gv = jax.jit(jax.grad(lambda v: model.sigma(model.from_vector(v), y, 481.25)))(model.to_vector(p))
    np.testing.assert_allclose(np.asarray(model.to_vector(gp)), np.asarray(gv), rtol=1e-12)


# --- the JSON dict --------------------------------------------------------------------------

def test_to_dict_from_dict_round_trip_with_degrees():
    rng = np.random.default_rng(14)
    p = random_params(rng)
    d = model.to_dict(p)
    assert list(d) == list(model.PARAM_KEYS)
    assert all(type(x) is float for x in d.values())  # plain floats: json.dump takes them
    assert d["alpha_yx_deg"] == pytest.approx(math.degrees(float(p.alpha_yx)), rel=1e-15)
    assert d["alpha_zx_deg"] == pytest.approx(math.degrees(float(p.alpha_zx)), rel=1e-15)
    assert d["alpha_zy_deg"] == pytest.approx(math.degrees(float(p.alpha_zy)), rel=1e-15)
    assert [d["sf_x"], d["sf_y"], d["sf_z"]] == [float(x) for x in p.sf]
    assert [d["b_x"], d["b_y"], d["b_z"]] == [float(x) for x in p.bias]
    back = model.from_dict(d)
    np.testing.assert_allclose(np.asarray(model.to_vector(back)), np.asarray(model.to_vector(p)), rtol=1e-15)


def test_from_dict_reads_degrees():
    d = {"alpha_yx_deg": 1.0, "alpha_zx_deg": -2.0, "alpha_zy_deg": 0.5,
         "sf_x": 1.1, "sf_y": 0.9, "sf_z": 1.0, "b_x": 1.0, "b_y": 2.0, "b_z": 3.0}
    p = model.from_dict(d)
    assert float(p.alpha_yx) == pytest.approx(math.pi / 180, rel=1e-15)
    assert float(p.alpha_zx) == pytest.approx(-2 * math.pi / 180, rel=1e-15)
    assert float(p.alpha_zy) == pytest.approx(0.5 * math.pi / 180, rel=1e-15)
    np.testing.assert_array_equal(np.asarray(p.sf), [1.1, 0.9, 1.0])
    np.testing.assert_array_equal(np.asarray(p.bias), [1.0, 2.0, 3.0])


def test_from_dict_names_every_missing_key():
    d = dict(model.to_dict(Params.identity()))
    del d["sf_y"], d["b_z"]
    with pytest.raises(KeyError, match="sf_y, b_z"):
        model.from_dict(d)


def test_to_dict_refuses_a_batch():
    units = model.from_vector(np.tile(np.asarray(model.to_vector(Params.identity())), (2, 1)))
    with pytest.raises(ValueError, match="one unit"):
        model.to_dict(units)
