"""The posterior's mode for one unit, and the goodness of fit there — pure JAX, vmapped over
units by `laplace_batch` (and over the starts inside a unit).

**The criterion** (issue 18). The least-squares engines minimise eq. 7's Σ rᵢ²; the
posterior's likelihood weighs each residual by its own sd, `noise_sd · fᵢ(θ)` with
fᵢ = 2|Mᵀŷᵢ|. Where the positions cover the sphere the two optima agree to a small fraction
of an sd; on a cap eq. 7 keeps falling away from the truth (it rewards shrinking M), the
posterior's density does not. So the Laplace approximation and the sampler start from the
maximum of the posterior's own log-density

    Φ(θ) = −½ S(θ) / σ² − Σ log fᵢ(θ) + log p(θ)             (noise sd σ given)
    Φ(θ) = −(m/2) log S(θ) − Σ log fᵢ(θ) + log p(θ)           (σ estimated: integrated out
                                                                with a flat prior on log σ)

with S(θ) = Σ (rᵢ/fᵢ)² and log p the Gaussian part of the prior (the flat bounds are checked
at the end: a maximum outside them, or pressed against one, is no mode of the posterior).

**The search.** A damped Gauss–Newton method on normalised parameters
(`problem.normalise`): (A + λ diag A) δ = ∇Φ with A the Gauss–Newton matrix of −Φ, a step
kept only when Φ increases, λ by Nielsen's rule (as the LM engine). It is run from two starts — the given least-squares optimum and the geometric
(sphere) fit, `problem.data_guess` — and the converged maximum with the highest Φ inside
the prior bounds is kept. A search that climbs past a prior bound stops there: the
posterior's density rises up to that bound, it has no mode to approximate.

**Convergence** needs the Newton step δ = A⁻¹∇Φ shorter than `MODE_TOL` posterior sd,
√(∇Φᵀ A⁻¹ ∇Φ) ≤ 10⁻³, with A the Gauss–Newton matrix of −Φ (the Fisher information, the
inverse of the approximation's covariance) — the gradient test in the posterior's own
metric: scale-free, and it says how far the reported mode can be from the true one in the
units the intervals are made of — and the exact Hessian of the log-posterior there negative
definite (checked where the approximation is taken, `laplace._laplace_unit`).

**Goodness of fit** at the mode, on the weighted residuals wᵢ = rᵢ/fᵢ (≈ the radial
distance of position i from the fitted ellipsoid, in the data's units) with leverages hᵢ of
their Jacobian:

* noise given: χ² = S/σ² against χ²_ν, ν = m − 9 (both tails: `chi2_p_high`, `chi2_p_low`);
* outliers: the studentized residual of each position, wᵢ/(σ√(1 − hᵢ)) ~ N(0, 1) with the
  noise given, or the externally studentized one wᵢ/(s₍ᵢ₎√(1 − hᵢ)) ~ t_{ν−1} with the
  noise estimated (s₍ᵢ₎ the noise sd from the other positions: the outlier does not inflate
  its own yardstick); the p-value of the worst, Bonferroni-adjusted (× m). A position found
  is left out of the (linearised) fit and the rest tested again, up to `MAX_OUTLIERS`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...core import diagnostics as dg
from ...core import model
from ...core import problem as pb
from .prior import Prior

#: Converged when the Newton step to the mode is shorter than this many posterior sd.
MODE_TOL = 1e-3
#: Steps of the damped Newton search from each start.
MAX_STEPS = 200
#: Nielsen's damping (as `jaxcal.core.engines.lm_solver`).
LAMBDA0, NU0 = 1e-3, 2.0
#: The search's outcomes, by code (`Laplace.status`).
STATUS = ("converged", "max_steps", "not_negative_definite", "past_prior_bound", "nonfinite")
#: Outliers are tested one at a time, at most this many left out (`goodness_of_fit`), each
#: when its Bonferroni-adjusted p-value is below `OUTLIER_ALPHA` (see `flags`).
MAX_OUTLIERS = 3
OUTLIER_ALPHA = 1e-3
#: Names of the starts, by index (`Laplace.start`).
STARTS = ("least-squares", "sphere")


def _weighted(u, y, reference, prior: Prior):
    """(w (m,), f (m,), z (9,)): weighted residuals rᵢ/fᵢ, the factors fᵢ, and the prior's
    standardised Gaussian terms, at normalised parameters `u`."""
    theta = pb.denormalise(u, reference)
    r = model.residuals(model.from_vector(theta), y, reference)
    f = dg.residual_sd_factor(theta, y)
    return r / f, f, (theta - prior.mean) * prior.inv_sd


def objective(u, y, reference, prior: Prior, noise_sd, *, fixed: bool):
    """Φ of the module docstring at normalised parameters `u` (−inf where undefined)."""
    return _pieces(u, y, reference, prior, noise_sd, fixed=fixed)[0]


def _pieces(u, y, reference, prior: Prior, noise_sd, *, fixed: bool):
    """(Φ, ∇Φ, A, w, J): Φ and its gradient, the Gauss–Newton matrix A of −Φ, the weighted
    residuals w and their Jacobian J, at normalised parameters `u` — all from one
    forward-mode pass (no reverse pass: a smaller program to compile under vmap)."""
    m = y.shape[0]

    def f(v):
        w, fac, _ = _weighted(v, y, reference, prior)
        out = jnp.concatenate([w, jnp.log(fac)])
        return out, out

    Jall, vals = jax.jacfwd(f, has_aux=True)(u)
    w, logf, J = vals[:m], vals[m:], Jall[:m]
    dz = prior.inv_sd * pb.param_scale(reference)  # ∂z/∂u, diagonal
    z = (pb.denormalise(u, reference) - prior.mean) * prior.inv_sd
    S = jnp.sum(w * w)
    c = 1.0 / noise_sd**2 if fixed else m / S
    data = -0.5 * S / noise_sd**2 if fixed else -0.5 * m * jnp.log(S)
    phi = data - jnp.sum(logf) - 0.5 * jnp.sum(z * z)
    g = -c * (J.T @ w) - jnp.sum(Jall[m:], axis=0) - dz * z
    A = c * (J.T @ J) + jnp.diag(dz * dz)
    return jnp.where(jnp.isfinite(phi), phi, -jnp.inf), g, A, w, J


def _newton_length(g, A):
    """(√(gᵀA⁻¹g), A positive definite): the Newton step's length in the metric of A."""
    L = jnp.linalg.cholesky(A)  # NaN unless A is positive definite
    pd = jnp.all(jnp.isfinite(L))
    z = jax.scipy.linalg.solve_triangular(jnp.where(pd, L, jnp.eye(A.shape[0])), g, lower=True)
    return jnp.where(pd, jnp.sqrt(jnp.sum(z * z)), jnp.inf), pd


class _State(NamedTuple):
    u: jax.Array
    phi: jax.Array
    g: jax.Array
    A: jax.Array  # the Gauss–Newton matrix of −Φ
    w: jax.Array
    J: jax.Array
    lam: jax.Array
    nu: jax.Array
    step: jax.Array  # Newton length in sd
    k: jax.Array


def search(u0, pieces_fn, m: int, max_steps: int = MAX_STEPS, box=None):
    """Damped Gauss–Newton ascent of Φ from `u0`: steps (A + λ diag A) δ = ∇Φ, with
    `pieces_fn(u)` = (Φ, ∇Φ, A, w, J) (`_pieces`); A, the Gauss–Newton matrix of −Φ, is
    positive semidefinite, so the steps need no line search, only Nielsen's damping.
    Returns (u, Φ(u), the Newton step's length in sd (in the metric of A, the Fisher
    information: at the mode ∇Φ = 0 and the exact Hessian's metric agrees), steps, w, J).
    With `box` = (lo, hi) (normalised prior bounds) the search stops when it leaves the box
    (a climb past a bound: the posterior has no mode there).
    Positive definiteness of the exact Hessian is checked where the approximation is taken
    (`laplace._laplace_unit`)."""
    n = u0.shape[0]
    # The first pass takes a zero step (g = 0) and evaluates the start: `pieces_fn` is traced once.
    init = _State(u0, jnp.asarray(-jnp.inf), jnp.zeros(n), jnp.eye(n), jnp.zeros(m), jnp.zeros((m, n)),
                  jnp.asarray(LAMBDA0), jnp.asarray(NU0), jnp.asarray(jnp.inf), jnp.asarray(-1))

    def cond(s):
        inside = True if box is None else jnp.all((s.u >= box[0]) & (s.u <= box[1]))
        return (s.step > MODE_TOL) & (s.k < max_steps) & ((s.k < 0) | (jnp.isfinite(s.phi) & inside))

    def body(s):
        dA = jnp.diagonal(s.A)
        d = jnp.maximum(dA, 1e-12 * jnp.max(dA))
        L = jnp.linalg.cholesky(s.A + jnp.diag(s.lam * d))
        ok_l = jnp.all(jnp.isfinite(L))
        delta = jax.scipy.linalg.cho_solve((jnp.where(ok_l, L, jnp.eye(n)), True), s.g)
        u2 = s.u + delta
        f2, g2, A2, w2, J2 = pieces_fn(u2)
        s2 = _newton_length(g2, A2)[0]
        pred = jnp.sum(s.g * delta) - 0.5 * jnp.sum(delta * (s.A @ delta))
        rho = (f2 - s.phi) / jnp.where(pred > 0, pred, 1.0)
        accept = ok_l & jnp.isfinite(f2) & (f2 > s.phi) & jnp.all(jnp.isfinite(u2))
        lam = jnp.where(accept, s.lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), s.lam * s.nu)
        lam = jnp.where(s.k < 0, s.lam, lam)
        nu = jnp.where(accept, NU0, 2 * s.nu)
        pick = lambda new, old: jnp.where(accept, new, old)
        return _State(pick(u2, s.u), pick(f2, s.phi), pick(g2, s.g), pick(A2, s.A), pick(w2, s.w), pick(J2, s.J),
                      lam, nu, pick(s2, s.step), s.k + 1)

    s = jax.lax.while_loop(cond, body, init)
    return s.u, s.phi, s.step, s.k, s.w, s.J


class Fit(NamedTuple):
    """Goodness of fit at the mode (leading unit axis in a batch). `chi2` = S/σ² (NaN
    when the noise is estimated); `chi2_p_high` / `chi2_p_low` its upper / lower tail
    probability on `dof` = m − 9; `studentized` (m,) per-position studentized residuals
    (N(0, 1) with the noise given, t_{ν−1} with it estimated: see the module docstring);
    `outlier` the index of the worst position, `outlier_p` its Bonferroni-adjusted p-value
    (NaN where no test is possible: ν < 2 estimated, ν < 1 given); `outlier_p_each` (m,)
    the adjusted p-value of every position."""

    chi2: jax.Array
    chi2_p_high: jax.Array
    chi2_p_low: jax.Array
    studentized: jax.Array
    outlier: jax.Array
    outlier_p: jax.Array
    outlier_p_each: jax.Array


def _outlier_pass(w, J, keep, noise_sd, fixed):
    """Studentized residuals (m,) and their two-sided p-values, the positions outside `keep`
    left out of the (linearised) fit: the kept ones against the fit of the kept, the left-out
    ones as prediction errors. With the noise estimated the yardstick of each kept position
    is the noise sd of the other kept ones (t with ν − 1 dof), of a left-out one that of all
    kept ones (t with ν dof)."""
    Jk = J * keep[:, None]
    L = jnp.linalg.cholesky(Jk.T @ Jk)
    pd = jnp.all(jnp.isfinite(L))
    L = jnp.where(pd, L, jnp.eye(9))
    d = jax.scipy.linalg.cho_solve((L, True), Jk.T @ (w * keep))  # the refit's step from the mode
    e = w - J @ d
    Z = jax.scipy.linalg.solve_triangular(L, J.T, lower=True)  # (9, m)
    h = jnp.sum(Z * Z, axis=0)  # leverage (kept) or J_j G⁻¹ J_jᵀ (left out)
    r = jnp.where(keep, e / jnp.sqrt(jnp.clip(1.0 - h, 1e-12, None)), e / jnp.sqrt(1.0 + h))
    nu = jnp.sum(keep) - 9
    if fixed:
        t = r / noise_sd
        p = 2.0 * jax.scipy.special.ndtr(-jnp.abs(t))
        ok = nu >= 1
    else:
        S = jnp.sum((e * keep) ** 2)
        df = jnp.where(keep, nu - 1, nu).astype(float)
        s2 = jnp.where(keep, S - r * r, S) / jnp.maximum(df, 1.0)
        t = r / jnp.sqrt(jnp.clip(s2, 1e-300, None))
        p = jax.scipy.special.betainc(jnp.maximum(df, 1.0) / 2.0, 0.5, df / (df + t * t))
        ok = nu >= 2
    ok = ok & pd & jnp.all(jnp.where(keep, h < 1.0 - 1e-9, True)) & jnp.all(jnp.isfinite(p))
    return jnp.where(ok, t, jnp.nan), jnp.where(ok, p, jnp.nan)


def goodness_of_fit(w, J, noise_sd, *, fixed: bool) -> Fit:
    """`Fit` from the weighted residuals `w` (m,) at the mode and their Jacobian `J` (m, 9);
    `noise_sd` the given sd (fixed). Outliers are found one at a time (at most
    `MAX_OUTLIERS`): the worst position, if its adjusted p-value is below `OUTLIER_ALPHA`,
    is left out and the others tested again — so one outlier that pulls the fit does not
    make its neighbours look like outliers too."""
    m = w.shape[0]
    nu = m - 9
    S = jnp.sum(w * w)
    if fixed:
        chi2 = S / noise_sd**2
        p_hi = jnp.where(nu > 0, jax.scipy.special.gammaincc(nu / 2.0, chi2 / 2.0), jnp.nan)
        p_lo = jnp.where(nu > 0, jax.scipy.special.gammainc(nu / 2.0, chi2 / 2.0), jnp.nan)
    else:
        chi2 = p_hi = p_lo = jnp.asarray(jnp.nan)

    def body(_, carry):
        keep, p_out, t_out = carry
        t, p = _outlier_pass(w, J, keep, noise_sd, fixed)
        p_adj = jnp.minimum(1.0, m * p)
        worst = jnp.argmin(jnp.where(keep & jnp.isfinite(p_adj), p_adj, jnp.inf))
        out = keep[worst] & (p_adj[worst] < OUTLIER_ALPHA)
        p_out = jnp.where(keep, p_adj, p_out)  # a left-out position keeps its p-value of the pass that found it
        t_out = jnp.where(keep, t, t_out)
        return keep.at[worst].set(jnp.where(out, False, keep[worst])), p_out, t_out

    keep0 = jnp.ones(m, bool)
    init = (keep0, jnp.full(m, jnp.nan), jnp.full(m, jnp.nan))
    _, p_each, t = jax.lax.fori_loop(0, MAX_OUTLIERS + 1, body, init)
    worst = jnp.argmin(jnp.where(jnp.isfinite(p_each), p_each, jnp.inf))
    return Fit(chi2, p_hi, p_lo, t, worst, p_each[worst], p_each)


def starts(v0, y, reference):
    """The two starts (2, 9) in model units: `v0` (the least-squares optimum) and the sphere
    fit (`problem.data_guess`: no angles, the centre and radius of the sphere through the
    positions — the geometric fit, which finds the centre of a cap where the ellipsoid fit
    and eq. 7's optimum run away)."""
    return jnp.stack([v0, pb.data_guess(y, reference)])


def find_mode(v0, y, reference, prior: Prior, noise_sd, *, fixed: bool, max_steps: int = MAX_STEPS):
    """The posterior's mode of one unit from the `starts` (pure; vmap it). Returns (mode (9,)
    model units, status code, start index, Φ, Newton length in sd, steps, `Fit` there)."""
    pieces = functools.partial(_pieces, y=y, reference=reference, prior=prior, noise_sd=noise_sd, fixed=fixed)
    U0 = jax.vmap(lambda v: pb.normalise(v, reference))(starts(v0, y, reference))
    U0 = jnp.where(jnp.isfinite(U0), U0, 0.0)  # a failed start: it will not converge
    box = (pb.normalise(prior.lower, reference), pb.normalise(prior.upper, reference))
    u, f, step, k, w, J = jax.vmap(lambda x: search(x, pieces, y.shape[0], max_steps, box))(U0)
    theta = jax.vmap(lambda x: pb.denormalise(x, reference))(u)
    inside = jnp.all((theta >= prior.lower) & (theta <= prior.upper), axis=1)
    finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(theta), axis=1)
    conv = (step <= MODE_TOL) & finite
    code = jnp.where(~finite, 4, jnp.where(~inside, 3, jnp.where(conv, 0, 1)))
    # The kept start: the best converged one inside the bounds; else the highest Φ (its code
    # says why it fails).
    # A start already outside the bounds takes no step: prefer a search that was made.
    good = code == 0
    tried = finite & (k > 0)
    best = jnp.where(jnp.any(good), jnp.argmax(jnp.where(good, f, -jnp.inf)),
                     jnp.where(jnp.any(tried), jnp.argmax(jnp.where(tried, f, -jnp.inf)),
                               jnp.argmax(jnp.where(finite, f, -jnp.inf))))
    gof = goodness_of_fit(w[best], J[best], noise_sd, fixed=fixed)
    return theta[best], code[best], best, f[best], step[best], k[best], gof
