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
  is the finish (`finish`): two Gauss–Newton steps along the same axes, which end at the
  least-squares optimum to rounding.

Both modes compare σ at points that differ by ever smaller offsets, so σ is evaluated about
a fixed point (`model.sigma_about`: its rounding is ε of σ, where `model.sigma`'s jumps by
~1e-13 of σ from point to point, as |ŷ|² − |y|² cancels). Even so, comparisons place a flat
minimum only to ~√ε of the parameters' scale, and where in that ball a run lands depends on
how the program was compiled (one unit, a batch, a chunk size). Measured, batch against
single unit, over 260 units (160 magnetometers, 100 accelerometers): in `faithful` mode a
median 7e-12 of the parameters, all but one within 1e-10 and that one at 1.3e-10; in
`default` mode, after the finish, at most 2.2e-16.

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
# axes, each kept unless it raises σ by more than FINISH_RTOL (far above σ's rounding, so a
# step at the optimum is never refused on noise).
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
    k0, w0 = (lo + hi) / 2, (hi - lo) / 2
    sig = _sigma_about(k0, y, reference, mask)
    n = k0.shape[-1]

    def step(j, carry):
        d, w = carry
        d = _halve(sig, d, jax.nn.one_hot(j, n, dtype=d.dtype), w[j])
        return d, w.at[j].multiply(0.5)

    d, w = lax.fori_loop(0, sweeps, lambda _, c: lax.fori_loop(0, n, step, c), (jnp.zeros_like(k0), w0))
    k = k0 + d
    closed = jnp.all(w <= rtol * w0) & jnp.all(jnp.isfinite(k))
    return k, closed, 3 * n * sweeps


def _sigma_about(k0, y, reference, mask):
    """d ↦ σ at k0 + d (`model.sigma_about`): the searches move an offset d from a fixed
    point, so that σ at nearby points compares to ε of σ, not to the ~1e-13 of σ by which
    `model.sigma`'s rounding jumps from point to point."""
    base = model.from_vector(k0)
    return lambda d: model.sigma_about(base, model.from_vector(d), y, reference, mask)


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
    `FINISH_RTOL` (relative). The σ comparisons of the search cannot place a flat minimum
    closer than σ's rounding allows (~√ε of the parameters; see the module docstring), and
    the same data in a differently compiled program (a batch, another chunk size) land
    elsewhere in that ball. A step computed from the derivative takes rounding in only
    linearly: it ends at the least-squares optimum to rounding, the same in every program
    (measured: 2e-16 batch against single unit, 3e-15 from LM)."""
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
    rounding; `finish` then takes the rest by Gauss–Newton steps along the same axes.

    Returns `(vector, converged, sweeps_done, sigma_evaluations)`; `converged` means the
    last round lowered σ by less than `rtol` (relative)."""
    ok = jnp.ones(y.shape[0], bool) if mask is None else mask
    k0, _, ev0 = faithful(y, reference, lo, hi, mask, sweeps=faithful_sweeps)
    sig = _sigma_about(k0, y, reference, mask)  # of the offset d from k0
    n = k0.shape[-1]

    def one_round(r, carry):
        d, s_prev, s_last = carry
        D, _ = principal_axes(k0 + d, y, reference, mask)
        res = jnp.where(ok, model.residuals(model.from_vector(k0 + d), y, reference), 0.0)
        w = jnp.full(n, jnp.linalg.norm(res) * shrink**r)

        def step(j, c):
            d, w = c
            d = _halve(sig, d, D[j], w[j])
            return d, w.at[j].multiply(0.5)

        d, _ = lax.fori_loop(0, sweeps, lambda _, c: lax.fori_loop(0, n, step, c), (d, w))
        return d, s_last, sig(d)

    d = jnp.zeros_like(k0)
    s0 = sig(d)
    d, s_prev, s_last = lax.fori_loop(0, rounds, one_round, (d, s0, s0))
    k = k0 + d
    converged = ((s_prev - s_last) <= rtol * s_prev) & jnp.all(jnp.isfinite(k))
    k = finish(k, y, reference, mask, steps=FINISH_STEPS)
    return (k, converged, faithful_sweeps + rounds * sweeps,
            ev0 + 3 * n * rounds * sweeps + rounds + 2 + FINISH_STEPS)
