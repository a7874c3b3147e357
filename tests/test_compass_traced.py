"""`jaxcal.fit_compass_traced`, the compass counterpart of `jaxcal.fit` (issue 19): the
compass fit as a traced function whose derivative is the implicit-function derivative of
each stage's optimum, under jit, vmap, forward and reverse mode; NaN where a stage did not
converge; its value is `fit_compass`'s.

Compiling the derivative of the three-stage fit is most of this file's time (about a minute
for each of forward and reverse mode); one compiled forward-mode program serves the value,
the derivative and the finite differences."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal.apps import compass_batch as cb
from jaxcal.core import compass as cm
from jaxcal.core import compass_fit
from jaxcal.core import compass_problem as cp
from jaxcal.sim import simulator

#: Every test here compiles the traced compass fit or its derivatives: the slow run only.
pytestmark = pytest.mark.slow

NOISE = {"acc": 0.9, "mag": 0.125}


@pytest.fixture(scope="module")
def session():
    """The simulator's compass protocol (52 paired positions, two pointer runs), a 0.4°
    rotation between the triads and a 1.5° body misalignment."""
    s = simulator.simulate(sensor="both", protocol="compass", seed=3, triad_rotation_vector_deg=[0.3, -0.2, 0.3],
                           body_rotation_deg=[0.0, 1.0, -1.1])
    return s, jnp.asarray(s.acc), jnp.asarray(s.mag), float(s.field.magnitude)


def _outputs(c, reading_acc, reading_mag):
    """What a user differentiates: the triad rotation, the body alignment, the dip, and the
    heading of one reading pair."""
    return jnp.concatenate([c.mag_rotation, c.body_rotation[1:], c.dip[None],
                            cm.attitude(c, reading_acc, reading_mag)[2][None]])


@pytest.fixture(scope="module")
def forward(session):
    """(value, directional derivative) of `_outputs` in acc, mag, field and gravity, jitted."""
    s, acc, mag, _ = session

    def f(a, m, field, gravity):
        sol = jaxcal.fit_compass_traced(a, m, gravity=gravity, field=field, run=s.run, noise_sd=NOISE)
        return _outputs(sol.compass, acc[0], mag[0])

    return f, jax.jit(lambda p, t: jax.jvp(f, p, t))


def _direction(session, seed=1):
    _, acc, _, _ = session
    rng = np.random.default_rng(seed)
    return (jnp.asarray(rng.normal(size=acc.shape)), jnp.asarray(rng.normal(size=acc.shape)), jnp.asarray(0.7),
            jnp.asarray(-0.4))


def test_the_value_is_fit_compass(session, forward):
    s, acc, mag, field = session
    _, jvp = forward
    value, _ = jvp((acc, mag, jnp.asarray(field), jnp.asarray(1000.0)), _direction(session))
    host = jaxcal.fit_compass(s.acc, s.mag, gravity=1000.0, field=field, run=s.run, noise_sd=NOISE)
    want = _outputs(host.compass, acc[0], mag[0])
    np.testing.assert_allclose(np.asarray(value), np.asarray(want), rtol=1e-9, atol=1e-12)
    sol = jaxcal.fit_compass_traced(acc, mag, gravity=1000.0, field=field, run=s.run, noise_sd=NOISE)
    assert bool(sol.converged) and sol.runs.shape == (2, 2)
    np.testing.assert_allclose(np.asarray(sol.theta), host.theta, rtol=1e-9, atol=1e-12)


def test_the_derivative_matches_finite_differences(session, forward):
    """Central differences (h = 1e-3 of a reading's noise-size direction) of the whole
    three-stage fit, readings, field and gravity at once: the implicit-function chain is the
    derivative of what is computed (measured: 1e-12 of the largest entry; 5e-10 for the
    heading)."""
    _, acc, mag, field = session
    _, jvp = forward
    p = (acc, mag, jnp.asarray(field), jnp.asarray(1000.0))
    t = _direction(session)
    _, d = jvp(p, t)
    d = np.asarray(d)
    h = 1e-3
    plus = jvp(tuple(x + h * dx for x, dx in zip(p, t)), t)[0]
    minus = jvp(tuple(x - h * dx for x, dx in zip(p, t)), t)[0]
    fd = (np.asarray(plus) - np.asarray(minus)) / (2 * h)
    assert np.all(np.isfinite(d)) and np.abs(d).max() > 0
    np.testing.assert_allclose(d[:-1], fd[:-1], rtol=0, atol=1e-8 * np.abs(d[:-1]).max())
    np.testing.assert_allclose(d[-1], fd[-1], rtol=1e-7)


def test_reverse_mode_is_the_same_derivative(session, forward):
    """jax.grad of the heading (the tangent rule transposed) against the forward-mode
    directional derivative: ∇h · v = dh(v)."""
    _, acc, mag, field = session
    f, jvp = forward
    p = (acc, mag, jnp.asarray(field), jnp.asarray(1000.0))
    t = _direction(session)
    g = jax.jit(jax.grad(lambda *q: f(*q)[-1], argnums=(0, 1, 2, 3)))(*p)
    along = sum(float(jnp.sum(gi * ti)) for gi, ti in zip(g, t))
    np.testing.assert_allclose(along, float(jvp(p, t)[1][-1]), rtol=1e-9)


def test_vmap_over_units_equals_one_unit_at_a_time(session, forward):
    _, acc, mag, field = session
    f, jvp = forward
    accs = jnp.stack([acc, acc * 1.0005 + 0.3])
    mags = jnp.stack([mag, mag])
    out = jax.jit(jax.vmap(lambda a, m: f(a, m, field, 1000.0)))(accs, mags)
    for k in range(2):
        one = jvp((accs[k], mags[k], jnp.asarray(field), jnp.asarray(1000.0)), _direction(session))[0]
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(one), rtol=1e-9, atol=1e-12)


def test_an_unconverged_stage_has_a_nan_derivative(session):
    """The joint stage from a start 0.5° off, cut at one step: its value is the solver's, its
    derivative NaN (never an optimum-style derivative at a point that is not an optimum)."""
    s, acc, mag, field = session
    sol = jaxcal.fit_compass_traced(acc, mag, gravity=1000.0, field=field, run=s.run, noise_sd=NOISE)
    st = cb._structure(len(s.acc), s.run, np.zeros(len(s.acc), bool), "+X+Y+Z", None, "free", False, None, 0.05,
                       "joint", None)
    data = st.data0._replace(acc=acc, mag=mag, noise=sol.noise)
    c0 = dataclasses.replace(sol.compass, mag_rotation=sol.compass.mag_rotation + np.radians(0.5))
    every = {b for b, _ in st.layout.blocks()}

    def joint(m, max_steps):
        c, _, ok, _ = compass_fit.stage(st.solver, max_steps, c0, sol.runs, st.layout, data._replace(mag=m), every,
                                        cp.KINDS_ALL)
        return c.mag_rotation, ok

    rot, ok = joint(mag, 1)
    assert not bool(ok) and np.all(np.isfinite(np.asarray(rot)))
    d = jax.jit(lambda m, dm: jax.jvp(lambda x: joint(x, 1)[0], (m,), (dm,))[1])(mag, jnp.ones_like(mag))
    assert np.all(np.isnan(np.asarray(d)))


def test_the_positions_structure_must_be_concrete(session):
    _, acc, mag, field = session
    with pytest.raises(TypeError, match="azimuth_deg says which rows have a known azimuth"):
        jax.jit(lambda z: jaxcal.fit_compass_traced(acc, mag, field=field, azimuth_deg=z).theta)(jnp.zeros(len(acc)))
    with pytest.raises(ValueError, match="field must be a number or 'auto'"):
        jaxcal.fit_compass_traced(acc, mag, field="igrf")
