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
from . import flags as flags_mod
from .density import log_likelihood
from .mode import Fit, find_mode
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
    σ̂ (or the fixed value).

    It is taken only at a converged mode of the posterior's density (`mode` module): `ok`
    is False — with the cause in `reason` — where no start converged to a mode inside the
    prior bounds, or the numbers are not finite. `status` is the search's code
    (`mode.STATUS`), `start` the start it kept (`mode.STARTS`), `iterations` its steps,
    `newton_sd` the last Newton step in posterior sd. `fit` holds the goodness of fit
    (`mode.Fit`), `flags` its findings in words (a misfit with its p-value, an outlier with
    its index, a noise estimate far from the data sheet's, an interval cut by a prior bound)
    and `flagged` whether there are any. In a batch `reason` and `flags` are tuples, one
    entry per unit."""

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
    reason: str | tuple = ""
    status: jax.Array | None = None
    start: jax.Array | None = None
    iterations: jax.Array | None = None
    newton_sd: jax.Array | None = None
    fit: Fit | None = None
    flags: tuple = ()
    flagged: jax.Array | bool = False
    noise_datasheet: float | None = None
    gauss_ratio: jax.Array | None = None


def _laplace_unit(v0, y, reference, prior, noise_sd, c, *, fixed: bool):
    """One unit: the mode search, the approximation there and the goodness of fit. Pure;
    `laplace_batch` vmaps it (and `laplace` is that batch at n = 1)."""
    mode, code, start, _, step, k, gof = find_mode(v0, y, reference, prior, noise_sd, fixed=fixed)
    # Normalised coordinates (angles, sf, bias / |y|) keep the Hessian well scaled.
    D = jnp.concatenate([jnp.ones(6), jnp.full(3, reference)])
    sd = noise_sd if fixed else dg.noise_sd_estimate(mode, y, reference)

    def lp(u):  # the log-posterior in θ at σ = σ̂ (the Student-t scale is its curvature)
        z = (u * D - prior.mean) * prior.inv_sd
        return log_likelihood(u * D, sd, y, reference) - 0.5 * jnp.sum(z * z)

    u = mode / D
    H = jax.jacfwd(jax.jacfwd(lp))(u)  # forward over forward: compiles faster than jax.hessian here
    L = jnp.linalg.cholesky(-H)  # NaN unless −H is positive definite
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(9), lower=True)
    cov = (Linv.T @ Linv) * D[:, None] * D[None, :]
    scale = jnp.sqrt(jnp.diag(cov))
    finite = jnp.all(jnp.isfinite(cov)) & jnp.isfinite(sd) & jnp.all(jnp.isfinite(mode))
    code = jnp.where((code == 0) & ~finite, 2, code)
    return mode, cov, scale, sd, code == 0, code, start, k, step, gof, _gauss_check(lp, u, Linv, c)


def _gauss_check(lp, u, Linv, c):
    """(2, 9): the drop of the log-posterior `lp` (at σ = σ̂, the function whose curvature
    is the approximation) from the mode to either end of each parameter's interval — mode ∓
    c · scale_j along that parameter's profile direction, the others at their conditional
    means — over the drop c²/2 of the Gaussian. 1 where the posterior is as Gaussian as the
    approximation says."""
    ucov = Linv.T @ Linv
    dirs = ucov / jnp.sqrt(jnp.diag(ucov))[None, :]  # column j: one scale of parameter j, the others following
    pts = jnp.concatenate([u[None, :] - c * dirs.T, u[None, :] + c * dirs.T])
    drop = jax.vmap(lp)(pts) - lp(u)
    return (drop / (-0.5 * c * c)).reshape(2, 9)


def _marginals(mode, scale, nu, fixed):
    if fixed:
        z = jax.scipy.special.ndtri(0.975)
        return scale, mode - z * scale, mode + z * scale
    t = _t_ppf(jnp.asarray(0.975), jnp.asarray(float(nu)))
    sd = scale * math.sqrt(nu / (nu - 2.0)) if nu > 2 else scale * math.inf
    return sd, mode - t * scale, mode + t * scale


@functools.partial(jax.jit, static_argnames=("fixed", "prior_axis"))
def _laplace_many(v0, y, reference, prior, noise_sd, *, fixed: bool, prior_axis):
    nu = y.shape[1] - 9
    c = jax.scipy.special.ndtri(0.975) if fixed else _t_ppf(jnp.asarray(0.975), jnp.asarray(float(nu)))
    f = functools.partial(_laplace_unit, c=c, fixed=fixed)
    return jax.vmap(f, in_axes=(0, 0, 0, prior_axis, 0))(v0, y, reference, prior, noise_sd)


def laplace(positions, reference, vector, *, noise_sd=None, prior: Prior | None = None, sensor: str | None = None,
            samples_per_position: int | None = None, warn: bool = True) -> Laplace:
    """The Laplace approximation of one unit at the posterior's mode, searched from `vector`
    (9,) (the least-squares optimum, model units) and the geometric fits. See the module
    docstring; `laplace_batch` for `sensor`, `samples_per_position` and the flags (issued as
    `RuntimeWarning`s with `warn`). `ok` False (with `reason`) where no mode was found."""
    y = checks.check_inputs(positions, reference)
    noise_sd = checks.check_noise_sd(noise_sd)
    checks.check_dof(len(y), noise_sd is not None)
    lap = laplace_checked(y, float(reference), vector, noise_sd=noise_sd, prior=prior, sensor=sensor,
                          samples_per_position=samples_per_position)
    if warn:
        _warn(lap.flags if lap.ok else (lap.reason,))
    return lap


def _warn(messages, stacklevel=3):
    import warnings

    for msg in messages:
        warnings.warn(msg, RuntimeWarning, stacklevel=stacklevel)


def laplace_checked(y, reference: float, vector, *, noise_sd=None, prior: Prior | None = None, sensor=None,
                    samples_per_position=None, fit_converged=None) -> Laplace:
    """`laplace` on input its caller has checked (`posterior` checks once): `laplace_batch`'s
    program at n = 1, so that one unit and a batch take the same code path."""
    prior = Prior.flat(reference) if prior is None else prior
    b = _run_batch(np.asarray(y, dtype=float)[None], np.array([float(reference)]),
                   None if noise_sd is None else np.array([float(noise_sd)]),
                   jnp.asarray(vector, dtype=float)[None], prior, sensor, samples_per_position,
                   None if fit_converged is None else np.array([bool(fit_converged)]))
    return b._replace(**{k: getattr(b, k)[0] for k in _UNIT_FIELDS}, reason=b.reason[0], flags=b.flags[0],
                      fit=Fit(*(a[0] for a in b.fit)))


#: The per-unit fields of a `Laplace` batch (indexed to give one unit's).
_UNIT_FIELDS = ("mode", "cov", "scale", "sd", "q025", "q975", "noise_sd", "ok", "status", "start", "iterations",
                "newton_sd", "flagged", "gauss_ratio")


@jax.jit
def _batch_fit(y, reference):
    from ...core.engines import LM, solve

    out = jax.vmap(lambda yy, rr: solve(LM(), yy, rr))(y, reference)
    return out.vector, out.status


def laplace_batch(y, reference, *, noise_sd=None, vectors=None, prior: Prior | None = None, sensor: str | None = None,
                  samples_per_position=None) -> Laplace:
    """The Laplace approximation of many units at once, vmapped.

    **Arguments:**
    - `y`: (n, m, 3) positions of n units (same m); `reference`: scalar or (n,).
    - `noise_sd`: per-axis sd of one position, scalar or (n,); default: estimated per unit
      (m ≥ 12).
    - `vectors`: (n, 9) least-squares optima (model units), one of the mode search's starts;
      default: fitted here with the vmapped LM engine (`engines.solve`).
    - `prior`: one `Prior` for all units, or a `Prior` with leading axis n; default
      `Prior.flat` of each unit's reference.
    - `sensor` ('acc' or 'mag', data in mg / mG): compare an estimated noise sd with the
      data sheet's (`jaxcal.sim.simulator.DATASHEET`); `samples_per_position` K: a position
      is a mean of K samples (sd per-sample / √K). Without K only a noise estimate above
      the single-sample figure can be flagged (see `flags`).

    **Returns:** a `Laplace` with a leading unit axis: `ok` False (and `reason`) marks
    units without a converged mode, `flagged` (and `flags`) those whose fit the goodness-of-
    fit checks question. No per-unit Python in the computation: the whole batch is one
    jitted call (two with the fits); the messages are written afterwards.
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
        sd_arr = None
    checks.check_dof(m, fixed)
    fit_ok = None
    if vectors is None:
        v0, status = _batch_fit(jnp.asarray(y), jnp.asarray(ref))
        fit_ok = np.asarray(status) == 0
    else:
        v0 = jnp.asarray(vectors, dtype=float)
        if v0.shape != (n, 9):
            raise ValueError(f"vectors must be (n, 9) = ({n}, 9), got {v0.shape}")
    if prior is None:  # one Prior for a common reference: the program `laplace` runs at n = 1
        prior = Prior.flat(float(ref[0])) if np.all(ref == ref[0]) else jax.vmap(Prior.flat)(jnp.asarray(ref))
    return _run_batch(y, ref, sd_arr, v0, prior, sensor, samples_per_position, fit_ok)


def _run_batch(y, ref, sd_arr, v0, prior, sensor, samples_per_position, fit_ok) -> Laplace:
    """The jitted batch and the host-side messages (shared by `laplace` and `laplace_batch`)."""
    n, m, _ = y.shape
    fixed = sd_arr is not None
    sd_in = jnp.asarray(sd_arr if fixed else np.full(n, np.nan), dtype=float)
    prior_axis = 0 if jnp.ndim(prior.lower) == 2 else None
    out = _laplace_many(jnp.asarray(v0), jnp.asarray(y), jnp.asarray(ref, dtype=float), prior, sd_in, fixed=fixed,
                        prior_axis=prior_axis)
    mode, cov, scale, sd, ok, code, start, k, step, gof, gauss = out
    msd, q025, q975 = _marginals(mode, scale, m - 9, fixed)
    lap = Laplace(mode, cov, scale, msd, q025, q975, sd, m - 9, fixed, ok, status=code, start=start, iterations=k,
                  newton_sd=step, fit=gof, gauss_ratio=gauss)
    return flags_mod.describe(lap, np.asarray(v0), prior, fit_ok, sensor, samples_per_position)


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
