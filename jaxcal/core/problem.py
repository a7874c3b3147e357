"""One unit's least-squares problem: the parameter scaling, the compressed problem, the
data's centre and radius, the closed-form starts and the optimality test. Every engine, the
diagnostics and the posterior take these from here; none derives them again.

**Normalised parameters.** The iterative engines work on u = (angles, scale factors,
bias / |y|) (`normalise`, `denormalise`, `PARAM_SCALE`) and on residuals divided by |y|²,
so that one tolerance fits every unit system; σ and every reported number are computed
from the full residuals, in the data's units.

**The compressed problem.** The scaled residuals are linear in the ten coefficients of
`model.quadric`, rᵢ/|y|² = φ(xᵢ)·q(θ) with xᵢ = (yᵢ − centre)/scale, so
Σ rᵢ² = qᵀ G q with G = Σ φ(xᵢ)φ(xᵢ)ᵀ = L Lᵀ, and the ten numbers Lᵀ q(θ) are residuals
with exactly the same sum of squares, Gauss–Newton matrix JᵀJ and gradient Jᵀr as the m
original ones. The iterative engines work on those: their cost per step no longer grows
with m, and all small linear algebra is written out (`jaxcal.core._linalg`), so that under
vmap a step is a few fused loops over the units, with no LAPACK call per unit.

Masked rows may hold NaN: every function here keeps them out of the arithmetic.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _linalg, model


def mask_or_ones(y, mask=None):
    """`mask`, or every row of `y` valid."""
    return jnp.ones(y.shape[0], bool) if mask is None else mask


def param_scale(reference):
    """The scale of each parameter in model units: 1 for angles and scale factors, |y| for
    the biases. u = v / param_scale is the normalised vector."""
    return jnp.concatenate([jnp.ones(6), jnp.full(3, reference)])


def normalise(v, reference):
    """Model units (9,) → normalised parameters (angles, scale factors, bias / |y|)."""
    return v / param_scale(reference)


def denormalise(u, reference):
    """Normalised parameters → model units (the inverse of `normalise`)."""
    return u * param_scale(reference)


def scaled_residuals(u, args):
    """Residuals |ŷ|² − |y|² divided by |y|², of normalised parameters `u` (masked rows 0);
    `args` = (y, reference, mask)."""
    y, reference, mask = args
    r = model.residuals(model.from_vector(denormalise(u, reference)), y, reference) / reference**2
    return jnp.where(mask, r, 0.0)


class Problem(NamedTuple):
    """One unit's least-squares problem, compressed (see the module docstring)."""

    reference: jax.Array
    mask: jax.Array  # (m,) bool, the positions behind the ten residuals
    centre: jax.Array  # (3,) mean of the valid positions
    scale: jax.Array  # rms distance of the valid positions from the centre
    L: jax.Array  # (10, 10) lower-triangular, L Lᵀ = G


def compress(y, reference, mask=None) -> Problem:
    """The compressed problem of positions `y` (m, 3) (valid rows `mask`)."""
    mask = mask_or_ones(y, mask)
    w = mask.astype(y.dtype)
    n = jnp.sum(w)
    ys = jnp.where(mask[:, None], y, 0.0)
    centre = jnp.sum(ys, axis=0) / n
    scale = jnp.sqrt(jnp.sum(jnp.sum((ys - centre) ** 2, axis=1) * w) / n)
    F = quadric_rows(y, mask, centre, scale)
    return Problem(jnp.asarray(reference, dtype=y.dtype), mask, centre, scale, _linalg.cholesky(_linalg.gram(F)))


def quadric_rows(y, mask, centre, scale):
    """φ((yᵢ − centre)/scale) (m, 10) of `model.quadric_features`, masked rows zero (they
    may hold NaN)."""
    x = jnp.where(mask[:, None], (jnp.where(mask[:, None], y, 0.0) - centre) / scale, 0.0)
    return jnp.where(mask[:, None], model.quadric_features(x), 0.0)


def compressed_residuals(u, problem: Problem):
    """Lᵀ q(θ) (10,) at normalised parameters `u`: see `Problem`."""
    p = model.from_vector(denormalise(u, problem.reference))
    q = model.quadric(p, problem.reference, problem.centre, problem.scale)
    return jnp.sum(problem.L * q[:, None], axis=0)  # Lᵀ q, element-wise: see _linalg.matmul


# --- the data's centre and radius ------------------------------------------------------------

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
    x = jnp.where(w[:, None] > 0, (jnp.where(w[:, None] > 0, y, 0.0) - c0) / s, 0.0)  # masked rows (maybe NaN) out
    A = jnp.concatenate([2 * x, jnp.ones((y.shape[0], 1), y.dtype)], axis=1) * w[:, None]
    # Normal equations of a well-conditioned 4-column problem (centred, scaled), written
    # out (`_linalg`): no LAPACK call per unit under vmap.
    sol = _linalg.spd_solve(_linalg.gram(A),
                            jnp.sum(A * (jnp.sum(x * x, axis=1) * w)[:, None], axis=0))
    c = sol[:3]
    return c0 + s * c, s * jnp.sqrt(sol[3] + c @ c)


# --- closed-form starts -----------------------------------------------------------------------

def ellipsoid_vector(problem: Problem):
    """Closed-form algebraic ellipsoid fit → nine-parameter vector (NaN when the data do not
    define an ellipsoid). The general quadric xᵀAx + 2gᵀx = 1 in the centred, scaled
    coordinates of `problem` is the least-squares regression of the constant feature on the
    other nine, read off the Cholesky factor: a = L₁₁⁻ᵀ l₂₁. It is converted exactly to the
    lower-triangular factor M = T · SF (any lower-triangular matrix with a positive diagonal
    *is* a nine-parameter SEM); it minimises an algebraic distance, not σ."""
    L = problem.L
    a = _linalg.solve_upper(L[:9, :9].T, L[9, :9])
    A = jnp.array([[a[0], a[3], a[4]], [a[3], a[1], a[5]], [a[4], a[5], a[2]]])
    adj, det = _linalg.adjugate3(A)
    centre = -(adj @ a[6:9]) / det  # NaN or ∞ when A is singular
    k = 1.0 + centre @ A @ centre
    S = (problem.reference / problem.scale) ** 2 * A / k  # (y − b)ᵀ S (y − b) = |y|²  in raw units
    # M with Mᵀ M = S and M lower-triangular: reverse the axes, take the ordinary Cholesky
    # factor L (S' = L Lᵀ), reverse back.
    P = jnp.eye(3)[::-1]
    C = _linalg.cholesky(P @ S @ P)
    M = P @ C.T @ P
    sf = jnp.diag(M)
    ok = jnp.all(sf > 0)
    sf = jnp.where(ok, sf, jnp.nan)
    alpha = jnp.array([M[1, 0] / sf[0], M[2, 0] / sf[0], M[2, 1] / sf[1]])
    bias = problem.centre + problem.scale * centre
    return jnp.concatenate([alpha, sf, bias])


def data_guess(y, reference, mask=None):
    """A start from the data alone: no angles, the centre and radius of a sphere fit."""
    centre, radius = sphere_fit(y, mask)
    return jnp.concatenate([jnp.zeros(3), jnp.full(3, reference / radius), centre])


def initial_vector(y, reference, mask=None, problem: Problem | None = None):
    """The default start of the iterative engines: the ellipsoid fit or the sphere fit,
    whichever has the lower σ (the ellipsoid fit is poor, or not an ellipsoid, when the
    positions cover the sphere badly)."""
    mask = mask_or_ones(y, mask)
    problem = compress(y, reference, mask) if problem is None else problem
    cands = jnp.stack([ellipsoid_vector(problem), data_guess(y, reference, mask)])
    ys = jnp.where(mask[:, None], y, 0.0)
    s = jax.vmap(lambda v: model.sigma(model.from_vector(v), ys, reference, mask))(cands)
    ok = jnp.all(jnp.isfinite(cands), axis=1) & jnp.all(cands[:, 3:6] > 0, axis=1) & jnp.isfinite(s)
    s = jnp.where(ok, s, jnp.inf)
    return cands[jnp.argmin(s)]


# --- optimality ---------------------------------------------------------------------------------

#: MINPACK's gradient test: the largest cosine between the residual vector and a column of
#: the Jacobian. At an optimum it is rounding (≤ 1e-9 measured); ≈ 1e-5 at the ellipsoid
#: start. No solve is called converged above it.
GTOL = 1e-6


def cosine(g, colsq, f):
    """max_j |J_jᵀ r| / (|J_j| |r|) from the gradient g = Jᵀr, the squared column norms
    (the diagonal of JᵀJ) and f = |r|²."""
    den = jnp.sqrt(colsq * f)
    return jnp.max(jnp.abs(g) / jnp.where(den > 0, den, 1.0))


def gradient_cosine(u, problem: Problem):
    """max_j |J_jᵀ r| / (|J_j| |r|) of the scaled residuals at normalised parameters `u`
    (computed on the compressed residuals, which have the same JᵀJ, Jᵀr and |r|)."""
    r = compressed_residuals(u, problem)
    J = jax.jacfwd(compressed_residuals)(u, problem)
    return cosine(J.T @ r, jnp.sum(J * J, axis=0), jnp.sum(r * r))
