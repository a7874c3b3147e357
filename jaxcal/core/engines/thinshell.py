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
The engine, `ThinShell(mode=...)`, owns the schedule; its program calls LAPACK (an SVD per
round, in `principal_axes`), so the batch runs it on one CPU device.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from .. import model
from .. import problem as pb
from .. import status as st
from ._base import AbstractEngine, Solved

# Initial interval half-widths relative to the data (see module docstring).
ANGLE_HALF_WIDTH = math.radians(3.0)
SF_HALF_WIDTH = 0.10
BIAS_HALF_WIDTH = 0.25  # × data radius
# The finish of the default mode (see `search`): Gauss–Newton steps along the principal
# axes, each kept unless it raises σ by more than FINISH_RTOL (far above σ's rounding, so a
# step at the optimum is never refused on noise).
FINISH_STEPS = 2
FINISH_RTOL = 1e-9


MODES = ("default", "faithful")


class ThinShell(AbstractEngine):
    """The paper's search on σ (eq. 7): `mode="faithful"` as printed (`faithful_sweeps`
    sweeps, intervals only shrink), or `mode="default"` (the faithful sweeps, then `rounds`
    re-opened rounds of `sweeps` sweeps along the principal axes, widths × `shrink` per
    round, and the Gauss–Newton finish; held to the gradient test like every engine)."""

    mode: str = "default"
    rounds: int = 30
    sweeps: int = 8
    shrink: float = 0.8
    faithful_sweeps: int = 60
    uses_lapack = True
    name = "thinshell"

    def __check_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"ThinShell: unknown mode {self.mode!r}; choose default or faithful")
        if not (0 < self.shrink < 1):
            raise ValueError(f"ThinShell: shrink must be in (0, 1), got {self.shrink}")
        for k in ("rounds", "sweeps", "faithful_sweeps"):
            v = getattr(self, k)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"ThinShell: {k} must be a positive integer, got {v!r}")

    @property
    def label(self) -> str:
        return f"thinshell ({self.mode})"

    def run(self, y, problem, init, intervals) -> Solved:
        reference, mask = problem.reference, problem.mask
        lo0, hi0 = initial_intervals(y, reference, mask)
        lo, hi = (lo0, hi0) if intervals is None else intervals
        if self.mode == "faithful":
            v, ok, ev = faithful(y, reference, lo, hi, mask, sweeps=self.faithful_sweeps)
            it = self.faithful_sweeps
        else:
            v, ok, it, ev = search(y, reference, lo, hi, mask, rounds=self.rounds, sweeps=self.sweeps,
                                   shrink=self.shrink, faithful_sweeps=self.faithful_sweeps)
            # Held to the gradient test, as every engine here is: rounds whose widths ran
            # out before the estimate arrived also stop lowering σ, and pass their own test.
            ok = ok & (pb.gradient_cosine(pb.normalise(v, reference), problem) <= pb.GTOL)
        status = st.Status.where(ok, st.Status.converged,
                                 st.Status.where(jnp.all(jnp.isfinite(v)), st.Status.max_steps, st.Status.nonfinite))
        return Solved(v, st.code(status), jnp.asarray(it), jnp.asarray(ev))

    def reason(self, status) -> str:
        name = st.name(status)
        if self.mode == "faithful" and name == "converged":
            return "intervals closed (faithful search: not in general the least-squares optimum)"
        if self.mode == "faithful" and name == "max_steps":
            return "not converged: intervals still open after the sweeps"
        if name == "max_steps":
            return ("not converged: not at a least-squares optimum after the last round (sigma still falling, or "
                    "the gradient test fails); add rounds")
        return st.message(status)


def initial_intervals(y, reference, mask=None):
    """(lo, hi), each (9,) in model units (angles in radians), from the data alone: biases
    around the centre of the sphere fitted to the data ± a quarter of its radius, scale
    factors reference / radius ± 10 %, angles 0 ± 3°."""
    centre, radius = pb.sphere_fit(y, mask)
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
    scale = pb.param_scale(reference)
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
