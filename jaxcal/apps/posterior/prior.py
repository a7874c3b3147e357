"""Priors of the posterior (`Prior`): flat bounds, the data sheet's Gaussians, the noise sd's prior."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...core.model import JSON_SCALE, PARAM_KEYS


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
        a = math.radians(angle_deg)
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
        from ...sim.simulator import DATASHEET

        if sensor not in DATASHEET:
            raise ValueError(f"no data-sheet prior for sensor {sensor!r}; use acc or mag")
        if not widen > 0 or not unit_scale > 0:
            raise ValueError("widen and unit_scale must be positive")
        ds = DATASHEET[sensor]
        lo, nom, hi = ds["sens"]
        sf_mid, sf_half = 0.5 * (lo + hi) / nom, 0.5 * (hi - lo) / nom
        mean = np.array([0.0] * 3 + [sf_mid] * 3 + [0.0] * 3)
        sd = np.array([math.radians(ds["nonorth_deg"])] * 3 + [sf_half] * 3 + [ds["bias_sd"] * unit_scale] * 3) * widen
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
            lower[i], upper[i] = a / JSON_SCALE[i], b / JSON_SCALE[i]
        for key, (mu, sd) in (gaussian or {}).items():
            i = _key_index(key)
            if sd is None or sd == math.inf:
                inv_sd[i] = 0.0
                continue
            if not sd > 0:
                raise ValueError(f"prior sd for {key} must be positive, got {sd}")
            mean[i], inv_sd[i] = mu / JSON_SCALE[i], JSON_SCALE[i] / sd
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
