"""Parameter uncertainty: the posterior of the nine SEM parameters (emcee), its Laplace
approximation, and the heading uncertainty it implies.

    post = jaxcal.apps.posterior(positions, reference)              # emcee, 32 walkers × 5000 steps
    post.summary                                               # the `jaxcal.apps.posterior` JSON dict
    post.samples                                               # (S, 10): PARAM_KEYS + noise_sd, JSON units

## The model

The likelihood is that of the shared Thin-Shell residuals (`model.residuals`):
r_i = |ŷ_i|² − |y|² is taken as Gaussian with sd `noise_sd · f_i(θ)`, where
f_i = 2 |Mᵀ ŷ_i| (`diagnostics.residual_sd_factor`) is the first-order sd of r_i per unit of
per-axis reading noise. `noise_sd` is the per-axis sd of one **position** (a mean of K
samples has the per-sample sd / √K). The density keeps the −Σ log(noise_sd · f_i) term,
so it is the proper density of the residuals under that variance model (its θ-dependence
through f_i is tiny). The noise sd is a parameter, sampled as log σ, unless fixed.

Priors (`Prior`, all overridable):

* **flat** (the default, `Prior.flat(reference)`): uniform within wide bounds — angles
  within ±30°, scale factors in [0.2, 5], biases within ±2 |y| — which a real sensor never
  reaches, so the posterior is the likelihood's.
* **datasheet** (`Prior.datasheet(sensor, reference)`): the same bounds plus independent
  Gaussians from the ADIS16405 data sheet (`jaxcal.sim.simulator.DATASHEET`): angles
  N(0, non-orthogonality), scale factors N(mid, half-range) of actual / nominal
  sensitivity, biases N(0, initial bias 1σ) — in mg / mG; `unit_scale` converts, `widen`
  multiplies every sd.
* **noise**: log σ ~ Normal(log(1e-3 |y|), 3²) — weakly informative (a factor 20 per sd,
  centred on a typical sensor's 0.1 % of full field), negligible against the likelihood
  (whose curvature in log σ is ≈ 2(m − 9)).

`Prior.replace(bounds={key: (lo, hi)}, gaussian={key: (mean, sd)}, noise=(median, log_sd))`
overrides any of these, with the JSON keys and units (angles in degrees).

## Laplace

The mode in θ is found by two Newton steps on the log-posterior from the least-squares optimum
(with the noise sd at its residual estimate σ̂, `diagnostics.noise_sd_estimate`, m − 9
dof), and the covariance is −H⁻¹, H the JAX Hessian of the log-posterior in θ there. When
the noise sd is estimated, σ is then integrated out analytically as in the locally linear
model with a flat prior on log σ: θ is Student t with ν = m − 9 dof and scale √diag(−H⁻¹)
(reported sd = scale · √(ν/(ν − 2)); intervals from the t quantiles), and
σ² ~ ν σ̂² / χ²_ν. (A plain joint Gaussian would be ≈ 30 % too narrow for 21 positions.)
With a fixed noise sd the approximation is the Gaussian N(mode, −H⁻¹). `laplace_batch`
is the same computation vmapped over units.

## Sampler

emcee's `EnsembleSampler` with `vectorize=True`: walkers start in a ball of
`init_scale` × the Laplace sd around the least-squares optimum (`jaxcal.calibrate`, LM);
the seed fixes the ball and, through `emcee.State(random_state=...)`, the moves. The
integrated autocorrelation time τ is estimated on the whole chain; a chain shorter than
50 τ gives a `RuntimeWarning` with the numbers. Burn-in is 3 τ_max (at most half the
chain), thinning τ_min / 2; `n_effective` = walkers × (steps − burn-in) / τ_max. A
warning is raised when any posterior sd differs from the Laplace sd by more than 25 %.

## Samples file (`--samples OUT.npz`)

`np.load(path)` gives: `format` ("jaxcal.posterior.samples"), `version` (1), `sensor`,
`units` ("" when unknown), `reference`, `method` ("mcmc" or "laplace"), `keys` (the nine
`PARAM_KEYS` then "noise_sd") and `samples` (S, 10) float64 in the calibration JSON's
units (angles in degrees). MCMC: the chain after burn-in and thinning, flattened; Laplace:
draws from the approximation (seeded).

## Heading

`heading_uncertainty(acc, mag, acc_samples, mag_samples)` pairs posterior draws of the two
sensors' SEMs, computes the heading of each row of raw readings for every pair, and reports
per row the circular sd and the 95 % interval (endpoints in [0, 360); q025 > q975 means the
interval contains north). Only the calibration uncertainty is propagated, not the noise of
the rows themselves.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core import diagnostics as dg
from ..core import model
from ..errors import InputError
from ..core.model import PARAM_KEYS

POSTERIOR_FORMAT = "jaxcal.posterior"
POSTERIOR_VERSION = 1
SAMPLES_FORMAT = "jaxcal.posterior.samples"
SAMPLES_VERSION = 1
#: Columns of `Posterior.samples` and of the NPZ `samples` array.
SAMPLE_KEYS = PARAM_KEYS + ("noise_sd",)
METHODS = ("mcmc", "laplace")
#: emcee's rule: trust τ (and the chain) only when it is at least this many τ long.
MIN_TAU_MULTIPLE = 50
#: Warn when an MCMC sd and the Laplace sd differ by more than this (relative).
SD_TOLERANCE = 0.25
#: Runs estimated to take longer than this (seconds) get a progress bar (when tqdm is there).
PROGRESS_AFTER_S = 3.0

_DEG = math.pi / 180.0
_LOG_2PI = math.log(2.0 * math.pi)
# Model units → JSON units: angles rad → deg.
_TO_JSON = np.array([1 / _DEG] * 3 + [1.0] * 6)


# --- priors ------------------------------------------------------------------------------

class Prior(NamedTuple):
    """Priors of the nine parameters (model units: radians, –, input units) and of the noise.

    `lower`/`upper` (9,): flat-prior bounds (−inf log-prior outside); `mean`/`inv_sd`
    (9,): independent Gaussians (`inv_sd` 0: none); `noise_log_mean`/`noise_log_sd`: the
    Normal prior of log σ. A pytree of arrays: it passes through jit and vmap."""

    lower: jax.Array
    upper: jax.Array
    mean: jax.Array
    inv_sd: jax.Array
    noise_log_mean: jax.Array
    noise_log_sd: jax.Array

    @classmethod
    def flat(cls, reference, *, angle_deg=30.0, sf=(0.2, 5.0), bias=2.0, noise_median=None,
             noise_log_sd=3.0) -> "Prior":
        """Flat within ±`angle_deg`, `sf` = (lo, hi), ±`bias`·|y|; log σ ~ N(log(`noise_median`
        or 1e-3 |y|), `noise_log_sd`²). Traceable (vmap it over references)."""
        r = jnp.asarray(reference, dtype=float)
        a = angle_deg * _DEG
        lower = jnp.concatenate([jnp.full(3, -a), jnp.full(3, float(sf[0])), -bias * r * jnp.ones(3)])
        upper = jnp.concatenate([jnp.full(3, a), jnp.full(3, float(sf[1])), bias * r * jnp.ones(3)])
        med = 1e-3 * r if noise_median is None else jnp.asarray(noise_median, dtype=float)
        return cls(lower, upper, jnp.zeros(9), jnp.zeros(9), jnp.log(med), jnp.asarray(noise_log_sd, dtype=float))

    @classmethod
    def datasheet(cls, sensor: str, reference, *, unit_scale: float = 1.0, widen: float = 1.0, **flat) -> "Prior":
        """The flat bounds plus Gaussians from the ADIS16405 data sheet for `sensor` ('acc'
        or 'mag'): angles N(0, non-orthogonality), scale factors N(mid, half-range) of the
        actual/nominal sensitivity, biases N(0, bias 1σ · `unit_scale`) (the data sheet's
        mg / mG times `unit_scale` gives the data's units); every sd times `widen`."""
        from ..sim.simulator import DATASHEET

        if sensor not in DATASHEET:
            raise ValueError(f"no data-sheet prior for sensor {sensor!r}; use acc or mag")
        if not widen > 0 or not unit_scale > 0:
            raise ValueError("widen and unit_scale must be positive")
        ds = DATASHEET[sensor]
        lo, nom, hi = ds["sens"]
        sf_mid, sf_half = 0.5 * (lo + hi) / nom, 0.5 * (hi - lo) / nom
        mean = np.array([0.0] * 3 + [sf_mid] * 3 + [0.0] * 3)
        sd = np.array([ds["nonorth_deg"] * _DEG] * 3 + [sf_half] * 3 + [ds["bias_sd"] * unit_scale] * 3) * widen
        return cls.flat(reference, **flat)._replace(mean=jnp.asarray(mean), inv_sd=jnp.asarray(1.0 / sd))

    def replace(self, *, bounds: dict | None = None, gaussian: dict | None = None, noise=None) -> "Prior":
        """Override priors with the JSON keys and units (angles in degrees):
        `bounds={"b_x": (-50, 50)}`, `gaussian={"sf_x": (1.0, 0.01)}` (sd `None` or inf
        removes a Gaussian), `noise=(median, log_sd)`."""
        lower, upper = np.array(self.lower, dtype=float), np.array(self.upper, dtype=float)
        mean, inv_sd = np.array(self.mean, dtype=float), np.array(self.inv_sd, dtype=float)
        for key, (a, b) in (bounds or {}).items():
            i = _key_index(key)
            if not a < b:
                raise ValueError(f"prior bounds for {key} must have lo < hi, got ({a}, {b})")
            lower[i], upper[i] = a / _TO_JSON[i], b / _TO_JSON[i]
        for key, (mu, sd) in (gaussian or {}).items():
            i = _key_index(key)
            if sd is None or sd == math.inf:
                inv_sd[i] = 0.0
                continue
            if not sd > 0:
                raise ValueError(f"prior sd for {key} must be positive, got {sd}")
            mean[i], inv_sd[i] = mu / _TO_JSON[i], _TO_JSON[i] / sd
        out = self._replace(lower=jnp.asarray(lower), upper=jnp.asarray(upper), mean=jnp.asarray(mean),
                            inv_sd=jnp.asarray(inv_sd))
        if noise is not None:
            med, lsd = noise
            if not (med > 0 and lsd > 0):
                raise ValueError(f"noise prior (median, log sd) must be positive, got {noise}")
            out = out._replace(noise_log_mean=jnp.asarray(math.log(med)), noise_log_sd=jnp.asarray(float(lsd)))
        return out


def _key_index(key):
    if key not in PARAM_KEYS:
        raise ValueError(f"unknown parameter {key!r}; use {', '.join(PARAM_KEYS)}")
    return PARAM_KEYS.index(key)


# --- the log-posterior (pure JAX) ----------------------------------------------------------

def log_likelihood(vector, noise_sd, y, reference):
    """Gaussian log-likelihood of the residuals, sd `noise_sd · 2|Mᵀŷ_i|` (see the module)."""
    r = model.residuals(model.from_vector(vector), y, reference)
    s = noise_sd * dg.residual_sd_factor(vector, y)
    z = r / s
    return -0.5 * jnp.sum(z * z) - jnp.sum(jnp.log(s)) - 0.5 * y.shape[-2] * _LOG_2PI


def log_prior_params(vector, prior: Prior):
    """Log-prior of the nine parameters (up to a constant): −inf outside the bounds."""
    inside = jnp.all((vector >= prior.lower) & (vector <= prior.upper))
    z = (vector - prior.mean) * prior.inv_sd
    return jnp.where(inside, -0.5 * jnp.sum(z * z), -jnp.inf)


def log_prior_noise(log_noise_sd, prior: Prior):
    z = (log_noise_sd - prior.noise_log_mean) / prior.noise_log_sd
    return -0.5 * z * z


def log_posterior(x, y, reference, prior: Prior, noise_sd=None):
    """Log-posterior (up to a constant) of `x`: the nine parameters (model units) followed by
    log σ (10,), or the nine alone (9,) with `noise_sd` fixed. −inf (never NaN) where the
    density is zero or undefined."""
    theta = x[:9]
    if x.shape[-1] == 10:
        log_sd = x[9]
        lp = log_likelihood(theta, jnp.exp(log_sd), y, reference) + log_prior_noise(log_sd, prior)
    elif x.shape[-1] == 9:
        if noise_sd is None:
            raise ValueError("a 9-parameter x needs a fixed noise_sd (or pass log sigma as the 10th entry)")
        lp = log_likelihood(theta, noise_sd, y, reference)
    else:
        raise ValueError(f"x must have 9 or 10 entries, got {x.shape[-1]}")
    lp = lp + log_prior_params(theta, prior)
    return jnp.where(jnp.isnan(lp), -jnp.inf, lp)


#: emcee's `vectorize=True` form: (n, ndim) → (n,). Compiles once per (n, ndim, m).
log_posterior_batch = jax.jit(jax.vmap(log_posterior, in_axes=(0, None, None, None, None)))


# --- distributions for the analytic noise marginal ----------------------------------------

@jax.jit
def _t_ppf(p, nu):
    """Student-t quantile for p > 0.5 (bisection on the regularised incomplete beta)."""
    target = 2.0 * (1.0 - p)  # I_x(ν/2, 1/2) with x = ν / (ν + t²)

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = jax.scipy.special.betainc(nu / 2.0, 0.5, mid) < target
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 200, body, (jnp.zeros_like(p), jnp.ones_like(p)))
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
    lo, hi = jax.lax.fori_loop(0, 200, body, (lo0, hi0))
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


def _min_positions_check(m, noise_fixed):
    if not noise_fixed and m - 9 < 3:
        raise InputError(
            f"{m} positions leave {m - 9} degree(s) of freedom: estimating the noise sd needs at least 12 "
            "positions (m − 9 ≥ 3); add positions or give noise_sd (--noise-sd)"
        )


def _check_noise_sd(noise_sd):
    if noise_sd is None:
        return None
    try:
        v = float(noise_sd)
    except (TypeError, ValueError):
        raise ValueError(f"noise_sd must be a positive number, got {noise_sd!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"noise_sd must be a positive number (the per-axis sd of one position), got {noise_sd}")
    return v


def laplace(positions, reference, vector, *, noise_sd=None, prior: Prior | None = None) -> Laplace:
    """The Laplace approximation of one unit around `vector` (9,) (the least-squares
    optimum, model units). See the module docstring."""
    y = jnp.asarray(positions, dtype=float)
    m = y.shape[0]
    noise_sd = _check_noise_sd(noise_sd)
    fixed = noise_sd is not None
    _min_positions_check(m, fixed)
    prior = Prior.flat(reference) if prior is None else prior
    v0 = jnp.asarray(vector, dtype=float)
    sd_in = jnp.asarray(noise_sd if fixed else jnp.nan, dtype=float)
    mode, cov, scale, sd, ok = _laplace_one(v0, y, jnp.asarray(float(reference)), prior, sd_in, fixed=fixed)
    msd, q025, q975 = _marginals(mode, scale, m - 9, fixed)
    return Laplace(mode, cov, scale, msd, q025, q975, sd, m - 9, fixed, ok)


@jax.jit
def _batch_fit(y, reference):
    from ..core.solvers import solve

    out = jax.vmap(lambda yy, rr: solve(yy, rr, method="lm"))(y, reference)
    return out.vector, out.status


def laplace_batch(y, reference, *, noise_sd=None, vectors=None, prior: Prior | None = None) -> Laplace:
    """The Laplace approximation of many units at once, vmapped.

    **Arguments:**
    - `y`: (n, m, 3) positions of n units (same m); `reference`: scalar or (n,).
    - `noise_sd`: per-axis sd of one position, scalar or (n,); default: estimated per unit
      (m ≥ 12).
    - `vectors`: (n, 9) least-squares optima (model units); default: fitted here with the
      vmapped LM engine (`solvers.solve`).
    - `prior`: one `Prior` for all units, or a `Prior` with leading axis n; default
      `Prior.flat` of each unit's reference.

    **Returns:** a `Laplace` with a leading unit axis (`ok` False marks units whose fit or
    Hessian failed). No per-unit Python: the whole batch is one jitted call (two with the
    fits).
    """
    y = jnp.asarray(y, dtype=float)
    if y.ndim != 3 or y.shape[-1] != 3:
        raise ValueError(f"y must be an (n, m, 3) array of n units, got shape {y.shape}")
    n, m, _ = y.shape
    if not bool(jnp.all(jnp.isfinite(y))):
        raise InputError("y has NaN or infinite values; remove those positions (or those units) first")
    ref = jnp.broadcast_to(jnp.asarray(reference, dtype=float), (n,))
    if not (bool(jnp.all(ref > 0)) and bool(jnp.all(jnp.isfinite(ref)))):
        raise InputError("every reference magnitude must be a positive number")
    if m < 9:
        raise InputError(f"{m} positions: the nine-parameter model needs at least 9")
    fixed = noise_sd is not None
    if fixed:
        sd_arr = jnp.broadcast_to(jnp.asarray(noise_sd, dtype=float), (n,))
        if not (bool(jnp.all(sd_arr > 0)) and bool(jnp.all(jnp.isfinite(sd_arr)))):
            raise ValueError("noise_sd must be positive (the per-axis sd of one position)")
    else:
        sd_arr = jnp.full(n, jnp.nan)
    _min_positions_check(m, fixed)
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


# --- the sampler -----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Posterior:
    """The result of `posterior`.

    `samples` (S, 10): columns `SAMPLE_KEYS` (the nine `PARAM_KEYS`, then `noise_sd`), in
    the calibration JSON's units (angles in degrees) — the MCMC chain after burn-in and
    thinning, or draws from the Laplace approximation. `summary`: the `jaxcal.apps.posterior`
    JSON dict. `chain` (steps, walkers, ndim): the raw emcee chain in model units with log σ
    as the 10th column (None for Laplace). `laplace`: the `Laplace` approximation.
    `calibration`: the least-squares `Calibration` the walkers started from."""

    samples: np.ndarray
    summary: dict
    laplace: Laplace
    calibration: object
    chain: np.ndarray | None = None
    burn_in: int | None = None
    thin: int | None = None
    keys: tuple = SAMPLE_KEYS

    def save_npz(self, path) -> None:
        """Write the samples file (see the module docstring for its keys)."""
        s = self.summary
        with open(path, "wb") as f:  # np.savez would append .npz to a path without it
            self._savez(f, s)

    def _savez(self, f, s):
        np.savez(
            f, format=np.array(SAMPLES_FORMAT), version=np.array(SAMPLES_VERSION),
            sensor=np.array(s["sensor"] or ""), units=np.array(s["units"] or ""),
            reference=np.array(float(s["reference"])), method=np.array(s["method"]),
            keys=np.array(self.keys), samples=np.asarray(self.samples, dtype=float),
        )


def _to_json_units(theta):
    return np.asarray(theta)[..., :9] * _TO_JSON


def _stats(col):
    q = np.quantile(col, [0.025, 0.5, 0.975])
    return {"mean": float(np.mean(col)), "sd": float(np.std(col, ddof=1)),
            "q025": float(q[0]), "q500": float(q[1]), "q975": float(q[2])}


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _record(*, sensor, units, reference, method, params, noise, laplace_sd, acceptance, tau, n_eff,
            walkers, steps, seed):
    return _clean({
        "format": POSTERIOR_FORMAT, "version": POSTERIOR_VERSION, "sensor": sensor, "units": units,
        "reference": float(reference), "method": method, "params": params, "noise_sd": noise,
        "laplace_sd": laplace_sd, "acceptance_fraction": acceptance, "autocorr_time": tau,
        "n_effective": n_eff, "walkers": walkers, "steps": steps, "seed": seed,
    })


def _laplace_summary(lap: Laplace):
    mode = _to_json_units(lap.mode)
    sd, lo, hi = (_to_json_units(a) for a in (lap.sd, lap.q025, lap.q975))
    params = {k: {"mean": float(mode[i]), "sd": float(sd[i]), "q025": float(lo[i]), "q500": float(mode[i]),
                  "q975": float(hi[i])} for i, k in enumerate(PARAM_KEYS)}
    if lap.noise_fixed:
        v = float(lap.noise_sd)
        noise = {"mean": v, "sd": 0.0, "q025": v, "q500": v, "q975": v}
    else:
        mean, sd_, q025, q500, q975 = (float(a) for a in _noise_marginal(lap.noise_sd, float(lap.dof)))
        noise = {"mean": mean, "sd": sd_, "q025": q025, "q500": q500, "q975": q975}
    return params, noise


def _want_progress(progress, est_seconds):
    if progress is None:
        if est_seconds < PROGRESS_AFTER_S:
            return False
        import importlib.util

        return importlib.util.find_spec("tqdm") is not None
    if progress:
        import importlib.util

        if importlib.util.find_spec("tqdm") is None:
            raise ImportError("the progress bar needs tqdm: pip install 'jaxcal[progress]' (or pass progress=False)")
    return bool(progress)


def _hdf5_backend(path, walkers, ndim):
    import importlib.util

    if importlib.util.find_spec("h5py") is None:
        raise ImportError("the HDF5 backend needs h5py: pip install 'jaxcal[hdf5]'")
    import emcee

    b = emcee.backends.HDFBackend(os.fspath(path), name="jaxcal")
    b.reset(walkers, ndim)
    return b


def _moves(moves):
    import emcee

    if moves is None or moves == "de":
        return emcee.moves.DEMove()
    if moves == "stretch":
        return emcee.moves.StretchMove()
    if isinstance(moves, str):
        raise ValueError(f"unknown moves {moves!r}; use 'de', 'stretch' or emcee move objects")
    return moves


def run_sampler(y, reference, centre, lap: Laplace, *, noise_sd=None, prior: Prior, walkers: int = 32,
                steps: int = 5000, seed: int = 0, init_scale: float = 0.1, moves="de", progress=None,
                backend=None, warn: bool = True):
    """emcee on `log_posterior_batch` with walkers in a ball around `centre` (9,) (model
    units). Returns (sampler, chain (steps, walkers, ndim), τ (ndim,), burn-in, thin).
    See `posterior` for the arguments."""
    import emcee

    fixed = noise_sd is not None
    ndim = 9 if fixed else 10
    yj, rj = jnp.asarray(y, dtype=float), jnp.asarray(float(reference))
    sdj = jnp.asarray(noise_sd) if fixed else None

    def log_prob(x):  # emcee's (n, ndim) float64 arrays go in as they are (jnp.asarray costs ~15 µs)
        return np.asarray(log_posterior_batch(x, yj, rj, prior, sdj))

    rng = np.random.default_rng(seed)
    x0 = np.asarray(centre, dtype=float)
    width = init_scale * np.asarray(lap.scale)
    if not fixed:
        x0 = np.append(x0, math.log(float(lap.noise_sd)))
        width = np.append(width, init_scale / math.sqrt(2.0 * lap.dof))
    if not np.all(np.isfinite(width)) or np.any(width <= 0):
        raise InputError("the Laplace approximation at the least-squares optimum is not finite: the data do not "
                         "determine the nine parameters well enough to start the sampler")
    p0 = x0[None, :] + width[None, :] * rng.standard_normal((walkers, ndim))
    lp0 = log_prob(p0)
    if not np.all(np.isfinite(lp0)):
        raise ValueError(f"{int(np.sum(~np.isfinite(lp0)))} starting walker(s) have zero posterior density "
                         "(outside the prior bounds?); widen the prior or reduce init_scale")
    # Time the two shapes emcee uses (compiling them first), to decide on a progress bar.
    half = p0[: walkers // 2]
    log_prob(half)
    t0 = time.perf_counter()
    for _ in range(5):
        log_prob(half)
    per_call = (time.perf_counter() - t0) / 5
    est = steps * (2 * per_call + 1.5e-4)  # + emcee's own work per step
    show = _want_progress(progress, est)
    be = None if backend is None else _hdf5_backend(backend, walkers, ndim)
    sampler = emcee.EnsembleSampler(walkers, ndim, log_prob, vectorize=True, backend=be, moves=_moves(moves))
    state = emcee.State(p0, log_prob=lp0, random_state=np.random.RandomState(seed).get_state())
    sampler.run_mcmc(state, steps, progress=show)
    chain = sampler.get_chain()
    tau = sampler.get_autocorr_time(tol=0)
    tau_max = float(np.max(tau))
    if warn and not steps >= MIN_TAU_MULTIPLE * tau_max:
        worst = (SAMPLE_KEYS if ndim == 10 else PARAM_KEYS)[int(np.argmax(tau))]
        warnings.warn(
            f"the chain of {steps} steps is only {steps / tau_max:.1f} autocorrelation times long "
            f"(tau up to {tau_max:.0f} steps, for {worst}); emcee's estimate needs at least "
            f"{MIN_TAU_MULTIPLE} tau: run at least {math.ceil(MIN_TAU_MULTIPLE * tau_max)} steps",
            RuntimeWarning, stacklevel=3,
        )
    burn = int(min(math.ceil(3 * tau_max), steps // 2)) if np.isfinite(tau_max) else steps // 2
    thin = max(1, int(np.min(tau) / 2)) if np.all(np.isfinite(tau)) else 1
    return sampler, chain, tau, burn, thin


def posterior(positions, reference, *, method: str = "mcmc", noise_sd: float | None = None, walkers: int = 32,
              steps: int = 5000, seed: int = 0, prior: Prior | str | None = None, sensor: str | None = None,
              units: str | None = None, init_scale: float = 0.1, moves="de", progress: bool | None = None,
              backend=None, laplace_draws: int = 4000, warn: bool = True) -> Posterior:
    """The posterior of the nine SEM parameters (and the noise sd) of one unit.

    **Arguments:**
    - `positions`: (m, 3) raw readings; `reference`: |y| in the same units (> 0).
    - `method`: `mcmc` (emcee, the default) or `laplace` (the Laplace approximation only;
      the sampler fields of the summary are None).
    - `noise_sd`: the per-axis sd of one position, fixed; default: a parameter (log σ).
    - `walkers` (≥ 2 · ndim, ndim = 10, or 9 with `noise_sd`), `steps`, `seed`: the
      sampler; the seed fixes the starting ball, the moves and the Laplace draws.
    - `prior`: a `Prior`, `"flat"` (default) or `"datasheet"` (needs `sensor`; data in mg / mG).
    - `sensor`, `units`: recorded in the summary (and pick the data-sheet prior).
    - `init_scale`: the starting ball's size as a fraction of the Laplace sd.
    - `moves`: `"de"` (emcee's differential-evolution move, the default), `"stretch"`
      (emcee's default move) or any emcee moves specification.
    - `progress`: a tqdm progress bar; default: only for runs estimated > 3 s.
    - `backend`: a path: store the chain in an HDF5 file (`jaxcal[hdf5]`).
    - `laplace_draws`: samples drawn from the approximation for `method="laplace"`.
    - `warn`: issue the `RuntimeWarning`s (short chain, MCMC vs Laplace, calibration notes).

    **Returns:** a `Posterior` (`samples`, `summary`, `laplace`, `calibration`, `chain`).
    Bad data raise `InputError` (NaN rows, non-positive reference, too few positions),
    bad settings `ValueError`.
    """
    from .calibration import calibrate

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    noise_sd = _check_noise_sd(noise_sd)
    ndim = 9 if noise_sd is not None else 10
    if method == "mcmc":
        if not isinstance(walkers, (int, np.integer)) or walkers < 2 * ndim:
            raise ValueError(
                f"walkers={walkers} is too few for {ndim} parameters: emcee's ensemble moves need at least "
                f"2 · ndim = {2 * ndim} walkers (32 is a good default)"
            )
        if not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not init_scale > 0:
        raise ValueError(f"init_scale must be positive, got {init_scale}")
    y = dg.check_inputs(positions, reference)
    reference = float(reference)
    _min_positions_check(len(y), noise_sd is not None)
    if prior is None or prior == "flat":
        prior = Prior.flat(reference)
    elif prior == "datasheet":
        if sensor is None:
            raise ValueError("the data-sheet prior needs sensor='acc' or 'mag'")
        prior = Prior.datasheet(sensor, reference)
    elif not isinstance(prior, Prior):
        raise ValueError(f"prior must be a Prior, 'flat' or 'datasheet', got {prior!r}")

    cal = calibrate(y, reference, method="lm", noise_sd=noise_sd, warn=warn)
    centre = model.to_vector(cal.params)
    lap = laplace(y, reference, centre, noise_sd=noise_sd, prior=prior)
    if not bool(lap.ok):
        msg = "the Hessian of the log-posterior at the optimum is not negative definite: the parameters are not determined"
        if method == "laplace":
            raise InputError(msg)
        if warn:
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
    lap_sd_json = _to_json_units(lap.sd)
    laplace_sd = dict(zip(PARAM_KEYS, (float(x) for x in lap_sd_json)))

    if method == "laplace":
        params, noise = _laplace_summary(lap)
        samples = _laplace_draws(lap, laplace_draws, np.random.default_rng(seed))
        samples = np.column_stack([_to_json_units(samples), samples[:, 9]])
        summary = _record(sensor=sensor, units=units, reference=reference, method=method, params=params,
                          noise=noise, laplace_sd=laplace_sd, acceptance=None, tau=None, n_eff=None,
                          walkers=None, steps=None, seed=None)
        return Posterior(samples, summary, lap, cal)

    sampler, chain, tau, burn, thin = run_sampler(
        y, reference, centre, lap, noise_sd=noise_sd, prior=prior, walkers=int(walkers), steps=int(steps),
        seed=seed, init_scale=init_scale, moves=moves, progress=progress, backend=backend, warn=warn)
    flat = chain[burn::thin].reshape(-1, chain.shape[-1])
    sigma = np.full(len(flat), noise_sd) if noise_sd is not None else np.exp(flat[:, 9])
    samples = np.column_stack([_to_json_units(flat), sigma])
    params = {k: _stats(samples[:, i]) for i, k in enumerate(PARAM_KEYS)}
    if noise_sd is not None:
        noise = {"mean": noise_sd, "sd": 0.0, "q025": noise_sd, "q500": noise_sd, "q975": noise_sd}
    else:
        noise = _stats(samples[:, 9])
    acc = float(np.mean(sampler.acceptance_fraction))
    tau_max = float(np.max(tau))
    n_eff = int(walkers * (steps - burn) / tau_max) if tau_max > 0 and np.isfinite(tau_max) else None
    if warn:
        if not 0.1 < acc < 0.9:
            warnings.warn(f"mean acceptance fraction {acc:.3f} is outside (0.1, 0.9): the chain may not have mixed",
                          RuntimeWarning, stacklevel=2)
        off = {k: params[k]["sd"] / laplace_sd[k] - 1.0 for k in PARAM_KEYS if laplace_sd[k] > 0}
        bad = {k: v for k, v in off.items() if abs(v) > SD_TOLERANCE}
        if bad:
            txt = ", ".join(f"{k} {v:+.0%}" for k, v in bad.items())
            warnings.warn(f"MCMC and Laplace sd differ by more than {SD_TOLERANCE:.0%} ({txt}): the posterior is "
                          "not close to Gaussian, or the chain is too short", RuntimeWarning, stacklevel=2)
    summary = _record(
        sensor=sensor, units=units, reference=reference, method=method, params=params, noise=noise,
        laplace_sd=laplace_sd, acceptance=acc, tau=dict(zip(PARAM_KEYS, (float(t) for t in tau[:9]))),
        n_eff=n_eff, walkers=int(walkers), steps=int(steps), seed=int(seed))
    return Posterior(samples, summary, lap, cal, chain=chain, burn_in=burn, thin=thin)


# --- samples files -----------------------------------------------------------------------------

def load_samples(path, sensor: str | None = None) -> dict:
    """Read a samples NPZ (`Posterior.save_npz`, `jaxcal posterior --samples`); checks the
    format and, with `sensor`, that it is that sensor's. Returns a dict of its entries
    (`samples` (S, 10) in JSON units)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (ValueError, OSError) as e:
        raise InputError(f"{path}: not a posterior samples file (.npz) ({e})") from None
    if "format" not in d or str(d["format"]) != SAMPLES_FORMAT:
        raise InputError(f"{path}: not a {SAMPLES_FORMAT} file (write one with jaxcal posterior --samples)")
    if int(d.get("version", -1)) != SAMPLES_VERSION:
        raise InputError(f"{path}: samples version {d.get('version')} is not supported (this jaxcal reads {SAMPLES_VERSION})")
    keys = tuple(str(k) for k in d["keys"])
    if keys[:9] != PARAM_KEYS:
        raise InputError(f"{path}: its columns are {', '.join(keys)}, expected {', '.join(PARAM_KEYS)} first")
    s = np.asarray(d["samples"], dtype=float)
    if s.ndim != 2 or s.shape[1] != len(keys) or len(s) == 0:
        raise InputError(f"{path}: samples must be a non-empty (S, {len(keys)}) array, got {s.shape}")
    file_sensor = str(d["sensor"]) or None
    if sensor is not None and file_sensor not in (None, sensor):
        raise InputError(f"{path}: holds the posterior of sensor {file_sensor!r}, but it was given for {sensor}")
    out = {"samples": s, "keys": keys, "sensor": file_sensor, "units": str(d["units"]) or None,
           "reference": float(d["reference"]), "method": str(d["method"])}
    return out


# --- heading uncertainty ------------------------------------------------------------------------

@jax.jit
def _headings(va, vm, acc, mag, A, decl):
    from .heading import attitude_vector

    def one(a, m):
        ac = model.apply(model.from_vector(a), acc) @ A.T
        mc = model.apply(model.from_vector(m), mag) @ A.T
        return attitude_vector(ac, mc, decl)[2]

    return jax.vmap(one)(va, vm)


def _vectors_of(samples, sensor):
    if isinstance(samples, Posterior):
        s = samples.samples
    elif isinstance(samples, (str, os.PathLike)):
        s = load_samples(samples, sensor)["samples"]
    else:
        s = np.asarray(samples, dtype=float)
    if s.ndim != 2 or s.shape[1] < 9 or len(s) == 0:
        raise ValueError(f"{sensor} samples must be an (S, 9+) array in JSON units, got shape {s.shape}")
    return s[:, :9] / _TO_JSON


def heading_samples(acc, mag, acc_samples, mag_samples, *, axes: str | None = None, convention: str = "ned",
                    declination_deg: float = 0.0, draws: int = 2000, seed: int = 0) -> np.ndarray:
    """Headings (K, n) in degrees of raw readings `acc`, `mag` (n, 3) under K paired
    posterior draws (K = min(`draws`, S_acc, S_mag), drawn without replacement with `seed`).
    Samples: a `Posterior`, a samples NPZ path, or an (S, 9+) array in JSON units."""
    from .heading import resolve_axes

    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3 or mag.shape != acc.shape:
        raise ValueError(f"acc and mag must both be (n, 3) arrays of one shape, got {acc.shape} and {mag.shape}")
    A = jnp.asarray(resolve_axes(axes, convention))
    va, vm = _vectors_of(acc_samples, "acc"), _vectors_of(mag_samples, "mag")
    if draws < 1:
        raise ValueError(f"draws must be positive, got {draws}")
    k = min(int(draws), len(va), len(vm))
    rng = np.random.default_rng(seed)
    va = va[rng.choice(len(va), k, replace=False)]
    vm = vm[rng.choice(len(vm), k, replace=False)]
    return np.asarray(_headings(jnp.asarray(va), jnp.asarray(vm), jnp.asarray(acc), jnp.asarray(mag), A,
                                float(declination_deg)))


def heading_uncertainty(acc, mag, acc_samples, mag_samples, **kw) -> dict[str, np.ndarray]:
    """Per row of raw readings: `heading_sd_deg` (circular: the sd of the headings' offsets
    from their circular mean), `heading_q025_deg`, `heading_q975_deg` (95 % interval,
    endpoints in [0, 360)). NaN where the heading is undefined. Arguments as
    `heading_samples`."""
    psi = heading_samples(acc, mag, acc_samples, mag_samples, **kw)
    rad = np.radians(psi)
    centre = np.degrees(np.arctan2(np.mean(np.sin(rad), axis=0), np.mean(np.cos(rad), axis=0)))
    d = np.mod(psi - centre[None, :] + 180.0, 360.0) - 180.0
    sd = np.std(d, axis=0, ddof=1) if len(d) > 1 else np.zeros(d.shape[1])
    q = np.quantile(d, [0.025, 0.975], axis=0)
    wrap = lambda a: np.where(np.mod(a, 360.0) >= 360.0, 0.0, np.mod(a, 360.0))
    return {"heading_sd_deg": sd, "heading_q025_deg": wrap(centre + q[0]), "heading_q975_deg": wrap(centre + q[1])}


def heading_columns(args, acc, mag, declination_deg: float | None = None) -> dict[str, np.ndarray]:
    """The extra columns of `jaxcal heading --acc-posterior A.npz --mag-posterior M.npz`
    for the raw readings `acc`, `mag` ({} when neither option is given). `declination_deg`:
    the one the heading column used (default `args.declination` or 0)."""
    a, m = getattr(args, "acc_posterior", None), getattr(args, "mag_posterior", None)
    if not a and not m:
        return {}
    if not (a and m):
        raise InputError("give both --acc-posterior A.npz and --mag-posterior M.npz for the heading uncertainty")
    axes = getattr(args, "axes", None)
    conv = getattr(args, "convention", "ned") if axes is None else "ned"
    if declination_deg is None:
        declination_deg = getattr(args, "declination", None) or 0.0
    return heading_uncertainty(acc, mag, load_samples(a, "acc")["samples"], load_samples(m, "mag")["samples"],
                               axes=axes, convention=conv, declination_deg=declination_deg)


# --- corner plot -----------------------------------------------------------------------------

def corner_plot(samples, path, *, keys=SAMPLE_KEYS, truths=None, bins: int = 30, title: str | None = None):
    """A corner plot of `samples` (S, k) (histograms on the diagonal, 2-D histograms below)
    written to `path`. Columns with no spread (a fixed noise sd) are left out. Needs
    matplotlib (`jaxcal[plot]`)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator
    except ImportError:
        raise ImportError("the corner plot needs matplotlib: pip install 'jaxcal[plot]'") from None
    s = np.asarray(samples, dtype=float)
    use = [i for i in range(s.shape[1]) if np.ptp(s[:, i]) > 0]
    k = len(use)
    fig, axs = plt.subplots(k, k, figsize=(1.6 * k + 1, 1.6 * k + 1), squeeze=False)
    for r, i in enumerate(use):
        for c, j in enumerate(use):
            ax = axs[r, c]
            if c > r:
                ax.set_visible(False)
                continue
            if r == c:
                ax.hist(s[:, i], bins=bins, histtype="step", color="k")
                ax.set_yticks([])
                if truths is not None and i < len(truths) and truths[i] is not None:
                    ax.axvline(truths[i], color="tab:blue")
            else:
                ax.hist2d(s[:, j], s[:, i], bins=bins, cmap="Greys")
                if truths is not None and max(i, j) < len(truths) and None not in (truths[i], truths[j]):
                    ax.plot(truths[j], truths[i], "s", color="tab:blue", ms=3)
            if r == k - 1:
                ax.set_xlabel(keys[j], fontsize=7)
            else:
                ax.set_xticklabels([])
            if c == 0 and r > 0:
                ax.set_ylabel(keys[i], fontsize=7)
            elif c != r:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=5)
            ax.xaxis.set_major_locator(MaxNLocator(3))
            if c != r:
                ax.yaxis.set_major_locator(MaxNLocator(3))
            for lab in ax.get_xticklabels():
                lab.set_rotation(45)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
