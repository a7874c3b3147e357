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
* initial intervals (`initial_intervals`): biases = the centre of the sphere fitted to the
  data ± a quarter of its radius, scale factors = reference / that radius ± 10 %, angles
  0 ± 3°;
* stopping: a fixed number of sweeps per round.

Two modes:

* `faithful` (`faithful`): the intervals only ever shrink, as printed. Because parameters
  are correlated an interval can close before its neighbours settle, and the search stalls
  above the least-squares optimum (measured in `tests/test_calibration.py`).
* `default` (`search`): the faithful search, then rounds that re-open the intervals around
  the estimate on a shrinking schedule. Re-opening along the nine parameter axes alone is
  not enough on poorly conditioned data (it crawls along narrow valleys: measured σ still
  1–20 % above the optimum after 20 000 evaluations on a 40° cap of accelerometer
  positions), so the re-opened intervals lie along the principal axes of the local
  curvature of Σ r². The criterion (σ, eq. 7) and the min/mean/max halving rule are the
  paper's; the search directions of the re-opened rounds are this implementation's, and so
  is the finish (`finish`): comparisons of σ values place a flat minimum only to ~1e-10 of
  the parameters (σ's rounding noise), and where in that ball they land depends on how the
  program was compiled (one unit, a batch, a chunk size); two Gauss–Newton steps along the
  same axes end at the least-squares optimum to ~1e-12 in every program.

Everything is `lax` loops: jit-compiled, vmap-able over units, no Python loop over steps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from . import _linalg, model

# Initial interval half-widths relative to the data (see module docstring).
ANGLE_HALF_WIDTH = math.radians(3.0)
SF_HALF_WIDTH = 0.10
BIAS_HALF_WIDTH = 0.25  # × data radius
# The finish of the default mode (see `search`): Gauss–Newton steps along the principal
# axes, each kept unless it raises σ by more than FINISH_RTOL (far above σ's rounding noise,
# ~1e-13 relative, so a step at the optimum is never refused on noise).
FINISH_STEPS = 2
FINISH_RTOL = 1e-9


def data_centre_radius(y, mask=None):
    """Per-axis centre ((max + min)/2) and half-range of the positions, ignoring masked rows."""
    if mask is None:
        mask = jnp.ones(y.shape[:-1], bool)
    m = mask[..., None]
    hi = jnp.max(jnp.where(m, y, -jnp.inf), axis=-2)
    lo = jnp.min(jnp.where(m, y, jnp.inf), axis=-2)
    return (hi + lo) / 2, (hi - lo) / 2


def sphere_fit(y, mask=None):
    """Centre and radius of the sphere through the positions (linear least squares on
    |y|² = 2 c·y + k). Unlike the mid-range it finds the centre of data that cover only a
    cap of the sphere."""
    w = jnp.ones(y.shape[0], y.dtype) if mask is None else mask.astype(y.dtype)
    c0, half = data_centre_radius(y, mask)
    s = jnp.mean(half)
    x = jnp.where(w[:, None] > 0, (y - c0) / s, 0.0)  # centred and scaled; masked rows (maybe NaN) out
    A = jnp.concatenate([2 * x, jnp.ones((y.shape[0], 1), y.dtype)], axis=1) * w[:, None]
    # Normal equations of a well-conditioned 4-column problem (centred, scaled), written
    # out (`_linalg`): no LAPACK call per unit under vmap.
    sol = _linalg.spd_solve(_linalg.gram(A),
                            jnp.sum(A * (jnp.sum(x * x, axis=1) * w)[:, None], axis=0))
    c = sol[:3]
    return c0 + s * c, s * jnp.sqrt(sol[3] + c @ c)


def initial_intervals(y, reference, mask=None):
    """(lo, hi), each (9,) in model units (angles in radians), from the data alone: biases
    around the centre of the sphere fitted to the data ± a quarter of its radius, scale
    factors reference / radius ± 10 %, angles 0 ± 3°."""
    centre, radius = sphere_fit(y, mask)
    sf0 = jnp.full(3, reference / radius)
    k = jnp.concatenate([jnp.zeros(3), sf0, centre])
    w = jnp.concatenate([jnp.full(3, ANGLE_HALF_WIDTH), SF_HALF_WIDTH * sf0, jnp.full(3, BIAS_HALF_WIDTH * radius)])
    return k - w, k + w


def _halve(sig, k, d, w):
    """One step of the paper's rule on the interval k ± w·d: σ at min, mean and max; the
    mean moves half-way towards a winning end; the caller halves the width."""
    offsets = jnp.array([-1.0, 0.0, 1.0])
    moves = jnp.array([-0.5, 0.0, 0.5])
    s = jax.vmap(sig)(k[None, :] + (offsets * w)[:, None] * d[None, :])
    best = jnp.argmin(jnp.where(jnp.isnan(s), jnp.inf, s))
    return k + moves[best] * w * d


def faithful(y, reference, lo, hi, mask=None, *, sweeps: int, rtol: float = 1e-9):
    """The search as printed: one interval per parameter, sweeps over the nine in order,
    intervals only shrink. Returns `(vector, closed, sigma_evaluations)`."""
    sig = lambda v: model.sigma(model.from_vector(v), y, reference, mask)
    k0, w0 = (lo + hi) / 2, (hi - lo) / 2
    n = k0.shape[-1]

    def step(j, carry):
        k, w = carry
        k = _halve(sig, k, jax.nn.one_hot(j, n, dtype=k.dtype), w[j])
        return k, w.at[j].multiply(0.5)

    k, w = lax.fori_loop(0, sweeps, lambda _, c: lax.fori_loop(0, n, step, c), (k0, w0))
    closed = jnp.all(w <= rtol * w0) & jnp.all(jnp.isfinite(k))
    return k, closed, 3 * n * sweeps


def principal_axes(k, y, reference, mask=None):
    """The principal axes of the Gauss–Newton curvature of Σ r² at `k`, and where the local
    model puts the minimum along each. Returns `(D, t)`: the rows of D (9, 9) are the
    directions, each scaled so that a unit step along it changes the local quadratic model
    of Σ r² by one; t (9,) the model's minimum along each row (k + tᵀD is the Gauss–Newton
    step). (SVD of the Jacobian with the biases in units of |y|, for conditioning; a
    direction the data do not determine is left out, i.e. zero.)"""
    scale = jnp.concatenate([jnp.ones(6), jnp.full(3, reference)])
    ok = jnp.ones(y.shape[0], bool) if mask is None else mask

    def r(u):
        return jnp.where(ok, model.residuals(model.from_vector(u * scale), y, reference), 0.0)

    J = jax.jacfwd(r)(k / scale)
    U, S, Vt = jnp.linalg.svd(J, full_matrices=False)
    keep = S > 1e-12 * S[0]
    D = (Vt * scale[None, :]) * jnp.where(keep, 1.0 / jnp.where(keep, S, 1.0), 0.0)[:, None]
    return D, jnp.where(keep, -(U.T @ r(k / scale)), 0.0)


def finish(k, y, reference, mask=None, *, steps: int):
    """`steps` Gauss–Newton steps from `k`, each the minimum of the local model along every
    principal axis (`principal_axes`), each kept unless it raises σ by more than
    `FINISH_RTOL` (relative). The σ comparisons of the search cannot place the minimum
    closer than σ's rounding noise allows: its residuals cancel |ŷ|² against |y|², ~1e-13
    of σ, which the flat minimum turns into ~1e-10 of the parameters, and the same data in
    a differently compiled program (a batch, another chunk size) land elsewhere in that
    ball. A step computed from the derivative takes rounding in only linearly: it ends at
    the least-squares optimum to ~1e-12, the same in every program."""
    sig = lambda v: model.sigma(model.from_vector(v), y, reference, mask)

    def step(_, carry):
        k, s = carry
        D, t = principal_axes(k, y, reference, mask)
        k2 = k + t @ D
        s2 = sig(k2)
        take = s2 <= s * (1 + FINISH_RTOL)  # False on NaN
        return jnp.where(take, k2, k), jnp.where(take, s2, s)

    return lax.fori_loop(0, steps, step, (k, sig(k)))[0]


def search(y, reference, lo, hi, mask=None, *, rounds: int, sweeps: int, shrink: float,
           faithful_sweeps: int, rtol: float = 1e-9):
    """The default mode: the faithful search within (lo, hi), then `rounds` rounds that
    re-open the intervals around the estimate and halve them along the principal axes of
    the local curvature (`principal_axes`), the initial width of round r being
    ‖r(k)‖ · shrink^r (a step of ‖r‖ along a unit direction spans all of the reachable
    decrease of Σ r²). Along principal axes the correlated parameters no longer make the
    narrow valleys in which steps along single parameters zig-zag, so a few rounds reach the
    least-squares optimum even on poorly conditioned data, to the resolution of σ's
    rounding; `finish` then takes the last ~1e-10 by Gauss–Newton steps along the same axes.

    Returns `(vector, converged, sweeps_done, sigma_evaluations)`; `converged` means the
    last round lowered σ by less than `rtol` (relative)."""
    sig = lambda v: model.sigma(model.from_vector(v), y, reference, mask)
    ok = jnp.ones(y.shape[0], bool) if mask is None else mask
    k, _, ev0 = faithful(y, reference, lo, hi, mask, sweeps=faithful_sweeps)
    n = k.shape[-1]

    def one_round(r, carry):
        k, s_prev, s_last = carry
        D, _ = principal_axes(k, y, reference, mask)
        res = jnp.where(ok, model.residuals(model.from_vector(k), y, reference), 0.0)
        w = jnp.full(n, jnp.linalg.norm(res) * shrink**r)

        def step(j, c):
            k, w = c
            k = _halve(sig, k, D[j], w[j])
            return k, w.at[j].multiply(0.5)

        k, _ = lax.fori_loop(0, sweeps, lambda _, c: lax.fori_loop(0, n, step, c), (k, w))
        return k, s_last, sig(k)

    s0 = sig(k)
    k, s_prev, s_last = lax.fori_loop(0, rounds, one_round, (k, s0, s0))
    converged = ((s_prev - s_last) <= rtol * s_prev) & jnp.all(jnp.isfinite(k))
    k = finish(k, y, reference, mask, steps=FINISH_STEPS)
    return (k, converged, faithful_sweeps + rounds * sweeps,
            ev0 + 3 * n * rounds * sweeps + rounds + 2 + FINISH_STEPS)
