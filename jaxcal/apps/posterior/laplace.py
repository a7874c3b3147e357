"""The Laplace approximation, for one unit (`laplace`) or vmapped over many (`laplace_batch`)."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...core import diagnostics as dg
from ...errors import InputError
from .. import checks
from .density import log_likelihood, log_prior_params
from .prior import Prior

#: Bisection steps of the quantile functions: each halves the bracket, so 200 reach float64's
#: resolution of any bracket in [0, 1] (t) or in log x over [−60, log(ν + 40√ν + 100)] (χ²)
#: with a wide margin (53 bits would do for [0, 1]); a fixed count keeps them jit-friendly.
BISECTION_STEPS = 200


@jax.jit
def _t_ppf(p, nu):
    """Student-t quantile for p > 0.5 (bisection on the regularised incomplete beta)."""
    target = 2.0 * (1.0 - p)  # I_x(ν/2, 1/2) with x = ν / (ν + t²)

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = jax.scipy.special.betainc(nu / 2.0, 0.5, mid) < target
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo, hi = jax.lax.fori_loop(0, BISECTION_STEPS, body, (jnp.zeros_like(p), jnp.ones_like(p)))
    x = 0.5 * (lo + hi)
    return jnp.sqrt(nu * (1.0 - x) / x)


@jax.jit
def _chi2_ppf(p, nu):
    """χ²_ν quantile (bisection on log x of the regularised lower incomplete gamma)."""

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = jax.scipy.special.gammainc(nu / 2.0, jnp.exp(mid) / 2.0) < p
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo0 = jnp.full_like(p, -60.0)
    hi0 = jnp.full_like(p, jnp.log(nu + 40.0 * jnp.sqrt(nu) + 100.0))
    lo, hi = jax.lax.fori_loop(0, BISECTION_STEPS, body, (lo0, hi0))
    return jnp.exp(0.5 * (lo + hi))


def _noise_marginal(sd_hat, nu):
    """Mean, sd, q025, q500, q975 of σ when ν σ̂² / σ² ~ χ²_ν (flat prior on log σ)."""
    rss = nu * sd_hat**2
    lg = jax.scipy.special.gammaln
    mean = jnp.sqrt(rss / 2.0) * jnp.exp(lg((nu - 1.0) / 2.0) - lg(nu / 2.0))
    var = rss / (nu - 2.0) - mean**2
    q = jnp.sqrt(rss / _chi2_ppf(jnp.array([0.975, 0.5, 0.025]), nu))
    return mean, jnp.sqrt(jnp.maximum(var, 0.0)), q[0], q[1], q[2]


# --- Laplace ---------------------------------------------------------------------------------

class Laplace(NamedTuple):
    """The Laplace approximation (model units; angles in radians). Leading unit axis in a
    batch. `scale` = √diag(cov); `sd`, `q025`, `q975` the marginal sd and 95 % interval
    (Student t with `dof` when the noise was estimated, Normal when fixed); `noise_sd`
    σ̂ (or the fixed value); `ok` False where the Hessian was not negative definite or
    the numbers are not finite."""

    mode: jax.Array
    cov: jax.Array
    scale: jax.Array
    sd: jax.Array
    q025: jax.Array
    q975: jax.Array
    noise_sd: jax.Array
    dof: int
    noise_fixed: bool
    ok: jax.Array


def _laplace_unit(v0, y, reference, prior, noise_sd, *, fixed: bool, newton_steps: int = 2):
    """One unit: (mode, cov, scale, noise sd, ok). Pure; vmapped by `laplace_batch`."""
    # Normalised coordinates (angles, sf, bias / |y|) keep the Hessian well scaled.
    D = jnp.concatenate([jnp.ones(6), jnp.full(3, reference)])

    def lp(u, sd):
        return log_likelihood(u * D, sd, y, reference) + log_prior_params(u * D, prior)

    def noise(u):
        return noise_sd if fixed else dg.noise_sd_estimate(u * D, y, reference)

    def newton(i, carry):
        # The last pass takes no step: it leaves the Hessian at the final point in the carry,
        # so the Hessian is traced (and compiled) once.
        u, _, _ = carry
        sd = noise(u)
        H = jax.hessian(lp)(u, sd)
        u_new = u - jnp.linalg.solve(H, jax.grad(lp)(u, sd))
        lp_new = lp(u_new, sd)
        better = (i < newton_steps) & jnp.isfinite(lp_new) & (lp_new >= lp(u, sd)) & jnp.all(jnp.isfinite(u_new))
        return jnp.where(better, u_new, u), H, sd

    u0 = v0 / D
    init = (u0, jnp.zeros((9, 9)), jnp.asarray(0.0))
    u, H, sd = jax.lax.fori_loop(0, newton_steps + 1, newton, init)
    L = jnp.linalg.cholesky(-H)  # NaN unless −H is positive definite
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(9), lower=True)
    cov = (Linv.T @ Linv) * D[:, None] * D[None, :]
    scale = jnp.sqrt(jnp.diag(cov))
    ok = jnp.all(jnp.isfinite(cov)) & jnp.isfinite(sd) & jnp.all(jnp.isfinite(u))
    return u * D, cov, scale, sd, ok


def _marginals(mode, scale, nu, fixed):
    if fixed:
        z = jax.scipy.special.ndtri(0.975)
        return scale, mode - z * scale, mode + z * scale
    t = _t_ppf(jnp.asarray(0.975), jnp.asarray(float(nu)))
    sd = scale * math.sqrt(nu / (nu - 2.0))
    return sd, mode - t * scale, mode + t * scale


_laplace_one = jax.jit(_laplace_unit, static_argnames=("fixed", "newton_steps"))


@functools.partial(jax.jit, static_argnames=("fixed", "prior_axis"))
def _laplace_many(v0, y, reference, prior, noise_sd, *, fixed: bool, prior_axis):
    f = functools.partial(_laplace_unit, fixed=fixed)
    return jax.vmap(f, in_axes=(0, 0, 0, prior_axis, 0))(v0, y, reference, prior, noise_sd)


def laplace(positions, reference, vector, *, noise_sd=None, prior: Prior | None = None) -> Laplace:
    """The Laplace approximation of one unit around `vector` (9,) (the least-squares
    optimum, model units). See the module docstring."""
    y = checks.check_inputs(positions, reference)
    noise_sd = checks.check_noise_sd(noise_sd)
    checks.check_dof(len(y), noise_sd is not None)
    return laplace_checked(y, float(reference), vector, noise_sd=noise_sd, prior=prior)


def laplace_checked(y, reference: float, vector, *, noise_sd=None, prior: Prior | None = None) -> Laplace:
    """`laplace` on input its caller has checked (`posterior` checks once)."""
    y = jnp.asarray(y, dtype=float)
    m = y.shape[0]
    fixed = noise_sd is not None
    prior = Prior.flat(reference) if prior is None else prior
    v0 = jnp.asarray(vector, dtype=float)
    sd_in = jnp.asarray(noise_sd if fixed else jnp.nan, dtype=float)
    mode, cov, scale, sd, ok = _laplace_one(v0, y, jnp.asarray(float(reference)), prior, sd_in, fixed=fixed)
    msd, q025, q975 = _marginals(mode, scale, m - 9, fixed)
    return Laplace(mode, cov, scale, msd, q025, q975, sd, m - 9, fixed, ok)


@jax.jit
def _batch_fit(y, reference):
    from ...core.engines import LM, solve

    out = jax.vmap(lambda yy, rr: solve(LM(), yy, rr))(y, reference)
    return out.vector, out.status


def laplace_batch(y, reference, *, noise_sd=None, vectors=None, prior: Prior | None = None) -> Laplace:
    """The Laplace approximation of many units at once, vmapped.

    **Arguments:**
    - `y`: (n, m, 3) positions of n units (same m); `reference`: scalar or (n,).
    - `noise_sd`: per-axis sd of one position, scalar or (n,); default: estimated per unit
      (m ≥ 12).
    - `vectors`: (n, 9) least-squares optima (model units); default: fitted here with the
      vmapped LM engine (`engines.solve`).
    - `prior`: one `Prior` for all units, or a `Prior` with leading axis n; default
      `Prior.flat` of each unit's reference.

    **Returns:** a `Laplace` with a leading unit axis (`ok` False marks units whose fit or
    Hessian failed). No per-unit Python: the whole batch is one jitted call (two with the
    fits).
    """
    y = np.asarray(y, dtype=float)
    if y.ndim != 3 or y.shape[-1] != 3:
        raise InputError(f"y must be an (n, m, 3) array of n units, got shape {y.shape}")
    n, m, _ = y.shape
    bad = np.flatnonzero(~np.all(np.isfinite(y), axis=(1, 2)))
    if bad.size:
        raise InputError(f"unit {bad[0]} has a NaN or infinite position ({bad.size} such unit(s)); remove those "
                         "positions (or those units) first")
    ref = np.broadcast_to(np.asarray(reference, dtype=float), (n,))
    for r in np.unique(ref):
        checks.check_reference(r)
    checks.check_count(m)
    fixed = noise_sd is not None
    if fixed:
        sd_arr = np.broadcast_to(np.asarray(noise_sd, dtype=float), (n,))
        for s in np.unique(sd_arr):
            checks.check_noise_sd(s)
    else:
        sd_arr = np.full(n, np.nan)
    checks.check_dof(m, fixed)
    y, ref, sd_arr = jnp.asarray(y), jnp.asarray(ref), jnp.asarray(sd_arr)
    if vectors is None:
        v0, status = _batch_fit(y, ref)
        fit_ok = status == 0
    else:
        v0 = jnp.asarray(vectors, dtype=float)
        if v0.shape != (n, 9):
            raise ValueError(f"vectors must be (n, 9) = ({n}, 9), got {v0.shape}")
        fit_ok = jnp.ones(n, bool)
    if prior is None:
        prior = jax.vmap(Prior.flat)(ref)
    prior_axis = 0 if jnp.ndim(prior.lower) == 2 else None
    mode, cov, scale, sd, ok = _laplace_many(v0, y, ref, prior, sd_arr, fixed=fixed, prior_axis=prior_axis)
    msd, q025, q975 = _marginals(mode, scale, m - 9, fixed)
    return Laplace(mode, cov, scale, msd, q025, q975, sd, m - 9, fixed, ok & fit_ok)


def _laplace_draws(lap: Laplace, n: int, rng) -> np.ndarray:
    """(n, 10) draws in model units [θ, σ]: θ | σ ~ N(mode, (σ/σ̂)² cov), σ² ~ ν σ̂² / χ²_ν
    (σ = σ̂ when fixed) — the multivariate t of the module docstring."""
    L = np.linalg.cholesky(np.asarray(lap.cov))
    z = rng.standard_normal((n, 9))
    sd_hat = float(lap.noise_sd)
    if lap.noise_fixed:
        sigma = np.full(n, sd_hat)
    else:
        sigma = np.sqrt(lap.dof * sd_hat**2 / rng.chisquare(lap.dof, size=n))
    theta = np.asarray(lap.mode)[None, :] + (sigma / sd_hat)[:, None] * (z @ L.T)
    return np.column_stack([theta, sigma])
