"""The log-posterior, pure JAX: the likelihood of the shared residuals and the priors."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ...core import diagnostics as dg
from ...core import model
from .prior import Prior

_LOG_2PI = math.log(2.0 * math.pi)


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
