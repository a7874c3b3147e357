"""The MAP fit of `calibrate(..., prior=...)` (issue 14): where the data do not determine
some parameters, the least-squares problem gets one residual per parameter from the prior's
Gaussians, and LM (`engines.LevenbergMarquardt`) finds the maximum a posteriori estimate.

The data residuals are rᵢ/|y|² (their sd ≈ 2 noise/|y| for a calibrated sensor, see
`diagnostics.residual_sd_factor`), so the prior residual of parameter j is
(2 noise/|y|) (θ_j − μ_j)/sd_j: the sum of squares is then −2 log posterior up to a
constant and a factor. A parameter is *prior-dominated* when the prior carries more
information on it than the data (its data-only Cramér–Rao sd at the MAP exceeds the prior sd).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..core import diagnostics as dg
from ..core import problem as pb
from ..core import status as st
from ..core.engines import LM, LevenbergMarquardt, Solved
from ..core.model import PARAM_KEYS

#: The engine a MAP fit reports (its name goes into the JSON's `method`, with `estimate`: map).
MAP_ENGINE = LM()


@jax.jit
def _map_core(y, reference, noise_sd, mean, inv_sd):
    problem = pb.compress(y, reference)
    v0 = pb.initial_vector(y, reference, None, problem)
    radius = pb.sphere_fit(y)[1]
    est = dg.noise_sd_estimate(v0, y, reference)
    noise = jnp.maximum(jnp.where(jnp.isfinite(noise_sd), noise_sd, est), dg.NOISE_FLOOR * radius)
    w = 2 * noise / reference

    def fn(u, _):
        v = pb.denormalise(u, reference)
        return jnp.concatenate([pb.compressed_residuals(u, problem), w * (v - mean) * inv_sd])

    sol = optx.least_squares(fn, LevenbergMarquardt(rtol=MAP_ENGINE.rtol, atol=MAP_ENGINE.atol),
                             pb.normalise(v0, reference), None, max_steps=MAP_ENGINE.max_steps, throw=False,
                             options={"n_residuals": y.shape[0] + 9})
    v = pb.denormalise(sol.value, reference)
    status = st.from_optimistix(sol.result)
    status = st.Status.where(jnp.all(jnp.isfinite(v)) | (status != st.Status.converged), status, st.Status.nonfinite)
    out = Solved(v, st.code(status), sol.stats["num_steps"], jnp.asarray(-1))
    sm = dg.summary(v, y, reference, None, noise, problem)
    return out, sm


def fit_map(y, reference: float, prior, noise_sd, sm_ls):
    """MAP estimate under `prior` (a `jaxcal.apps.posterior.Prior`; its Gaussians, `inv_sd`
    0 for none): (Solved, summary at the MAP, prior-dominated parameter keys). The noise sd
    is `noise_sd`, else the least-squares fit's estimate (`sm_ls`), else the start's, at least
    `diagnostics.NOISE_FLOOR` of the radius."""
    noise = noise_sd if noise_sd is not None else float(sm_ls["noise_sd"])
    out, sm = _map_core(jnp.asarray(y), jnp.asarray(float(reference)), jnp.asarray(float(noise)),
                        jnp.asarray(prior.mean), jnp.asarray(prior.inv_sd))
    out = Solved(*(np.asarray(x) for x in out))
    sm = {k: np.asarray(x) for k, x in sm.items()}
    data_sd = np.asarray(sm["crb_sd"], float)
    inv_sd = np.asarray(prior.inv_sd, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        dominated = (inv_sd > 0) & ~(data_sd * inv_sd <= 1.0)
    return out, sm, [k for k, d in zip(PARAM_KEYS, dominated) if d]
