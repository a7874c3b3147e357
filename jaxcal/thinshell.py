"""The Thin-Shell interval-halving search of the paper's section 4, in JAX.

Every parameter k has an interval [k − w, k + w]. One *step* on parameter j evaluates σ
(eq. 7, `model.sigma`) with k_j at the interval's min, mean and max, and halves the
interval:

* σ_mean smallest → the interval is halved around the mean: w ← w/2;
* σ_min (σ_max) smallest → the new interval is [min, mean] ([mean, max]): k ← k ∓ w/2,
  w ← w/2. (The paper states this for σ_mean second; when the other end is second — a
  non-unimodal σ along k — the same rule is applied.)

Details not in the paper (they are in the authors' IEEE Sensors Journal paper, which was
not available) are settings, chosen here:

* order: the nine parameters in the JSON order (α_yx, α_zx, α_zy, sf_x..z, b_x..z), one
  step each per *sweep*;
* initial intervals (`initial_intervals`): biases = data centre ± a quarter of the data
  radius, scale factors = reference / per-axis half-range ± 10 %, angles 0 ± 3°;
* stopping: a fixed number of sweeps per round.

Two modes:

* `faithful`: one round; the intervals only ever shrink, as printed. Because parameters are
  correlated an interval can close before its neighbours settle, and the search stalls
  above the least-squares optimum (measured in `tests/test_calibration.py`).
* `default`: `rounds` rounds; each re-opens the intervals around the current estimate with
  the initial widths times `shrink ** round`, so the search keeps moving until σ stops
  falling and reaches the least-squares optimum.

Everything is `lax` loops: jit-compiled, vmap-able over units, no Python loop over steps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from . import model

# Initial interval half-widths relative to the data (see module docstring).
ANGLE_HALF_WIDTH = math.radians(3.0)
SF_HALF_WIDTH = 0.10
BIAS_HALF_WIDTH = 0.25  # × data radius


def data_centre_radius(y, mask=None):
    """Per-axis centre ((max + min)/2) and half-range of the positions, ignoring masked rows."""
    if mask is None:
        mask = jnp.ones(y.shape[:-1], bool)
    m = mask[..., None]
    hi = jnp.max(jnp.where(m, y, -jnp.inf), axis=-2)
    lo = jnp.min(jnp.where(m, y, jnp.inf), axis=-2)
    return (hi + lo) / 2, (hi - lo) / 2


def initial_intervals(y, reference, mask=None):
    """(lo, hi), each (9,) in model units (angles in radians), from the data alone."""
    centre, half = data_centre_radius(y, mask)
    radius = jnp.mean(half)
    sf0 = reference / half
    k = jnp.concatenate([jnp.zeros(3), sf0, centre])
    w = jnp.concatenate([jnp.full(3, ANGLE_HALF_WIDTH), SF_HALF_WIDTH * sf0, jnp.full(3, BIAS_HALF_WIDTH * radius)])
    return k - w, k + w


def search(y, reference, lo, hi, mask=None, *, rounds: int, sweeps: int, shrink: float, rtol: float = 1e-9):
    """Run the search from intervals (lo, hi).

    Returns `(vector, converged, sweeps_done, sigma_evaluations)`. `converged` means, for one
    round (faithful), that every interval has closed to below `rtol` of its start; for
    several rounds, that the last round lowered σ by less than `rtol` (relative)."""
    sig = lambda v: model.sigma(model.from_vector(v), y, reference, mask)
    k0 = (lo + hi) / 2
    w0 = (hi - lo) / 2
    n = k0.shape[-1]
    offsets = jnp.array([-1.0, 0.0, 1.0])
    moves = jnp.array([-0.5, 0.0, 0.5])

    def step(j, carry):
        k, w = carry
        cand = k[None, :] + (offsets * w[j])[:, None] * jax.nn.one_hot(j, n, dtype=k.dtype)[None, :]
        s = jax.vmap(sig)(cand)
        s = jnp.where(jnp.isnan(s), jnp.inf, s)
        best = jnp.argmin(s)
        k = k.at[j].add(moves[best] * w[j])
        w = w.at[j].multiply(0.5)
        return k, w

    def sweep(_, carry):
        return lax.fori_loop(0, n, step, carry)

    def one_round(r, carry):
        k, _, s_prev, s_last = carry
        w = w0 * shrink**r
        k, w = lax.fori_loop(0, sweeps, sweep, (k, w))
        return k, w, s_last, sig(k)

    s0 = sig(k0)
    k, w, s_prev, s_last = lax.fori_loop(0, rounds, one_round, (k0, w0, s0, s0))
    if rounds == 1:
        converged = jnp.all(w <= rtol * w0)
    else:
        converged = (s_prev - s_last) <= rtol * s_prev
    converged = converged & jnp.all(jnp.isfinite(k))
    n_sweeps = rounds * sweeps
    return k, converged, n_sweeps, 3 * n * n_sweeps
