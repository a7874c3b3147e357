"""Heading uncertainty from posterior draws of the two sensors' SEMs."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from ...core import model
from ...core.model import JSON_SCALE
from .samples import load_samples
from .sampler import Posterior


@jax.jit
def _headings(va, vm, acc, mag, A, decl):
    from ..heading import attitude_vector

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
    return s[:, :9] / JSON_SCALE


def heading_samples(acc, mag, acc_samples, mag_samples, *, axes: str | None = None, convention: str = "ned",
                    declination_deg: float = 0.0, draws: int = 2000, seed: int = 0) -> np.ndarray:
    """Headings (K, n) in degrees of raw readings `acc`, `mag` (n, 3) under K paired
    posterior draws (K = min(`draws`, S_acc, S_mag), drawn without replacement with `seed`).
    Samples: a `Posterior`, a samples NPZ path, or an (S, 9+) array in JSON units."""
    from ..heading import resolve_axes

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
