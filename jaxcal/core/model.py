"""The sensor error model (SEM) of Šipoš, Roháč & Nováček (2012), eq. 5, and σ (eq. 7).

This is the one place where the model lives. Every engine (Thin-Shell, the optimistix
solvers, the ellipsoid baseline, the emcee posterior, the batch engine) imports these
functions; none re-derives them.

    y_p = T · SF · (y_m − b),   T = [[1, 0, 0], [α_yx, 1, 0], [α_zx, α_zy, 1]],
    SF = diag(sf_x, sf_y, sf_z)

`y_m` is the raw reading (sensor frame, any units), `y_p` the compensated vector in the
orthogonal platform frame, in the same units. The angles are small angles in **radians**
inside `Params`; the JSON form carries them in degrees.

All functions are pure JAX and take the parameters of one unit, batched over positions
(any leading axes of `y`); `jax.vmap` them over units (a `Params` whose leaves carry a
leading unit axis). Calibration work needs float64:
importing `jaxcal` switches on `jax_enable_x64`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import _config  # noqa: F401  (float64 for all calibration work)

from .conventions import (ANGLES, BIASES, JSON_SCALE, MIN_POSITIONS, N_PARAMS, PARAM_KEYS,  # noqa: F401
                          SCALE_FACTORS, SENSOR_UNITS)


class Params(eqx.Module):
    """The nine SEM parameters: three non-orthogonality angles (radians), three scale
    factors and three biases (input units). A pytree: jit, vmap and grad see through it."""

    alpha_yx: Float[Array, "..."]
    alpha_zx: Float[Array, "..."]
    alpha_zy: Float[Array, "..."]
    sf: Float[Array, "... 3"]
    bias: Float[Array, "... 3"]

    def __init__(self, alpha_yx, alpha_zx, alpha_zy, sf, bias):
        self.alpha_yx = jnp.asarray(alpha_yx, dtype=float)
        self.alpha_zx = jnp.asarray(alpha_zx, dtype=float)
        self.alpha_zy = jnp.asarray(alpha_zy, dtype=float)
        self.sf = jnp.asarray(sf, dtype=float)
        self.bias = jnp.asarray(bias, dtype=float)

    @classmethod
    def identity(cls) -> "Params":
        """No correction: zero angles, unit scale factors, zero biases."""
        return cls(0.0, 0.0, 0.0, jnp.ones(3), jnp.zeros(3))


def to_vector(params: Params) -> Float[Array, "... 9"]:
    """Flatten to `[α_yx, α_zx, α_zy, sf_x, sf_y, sf_z, b_x, b_y, b_z]` (angles in radians)."""
    angles = jnp.stack([params.alpha_yx, params.alpha_zx, params.alpha_zy], axis=-1)
    return jnp.concatenate([angles, params.sf, params.bias], axis=-1)


def from_vector(v: Float[Array, "... 9"]) -> Params:
    """Inverse of `to_vector`."""
    # Host arrays are sliced on the host: eager JAX slicing would compile an op per call.
    v = np.asarray(v, dtype=float) if isinstance(v, (np.ndarray, list, tuple)) else jnp.asarray(v, dtype=float)
    return Params(v[..., 0], v[..., 1], v[..., 2], v[..., 3:6], v[..., 6:9])


def to_dict(params: Params) -> dict[str, float]:
    """The `params` object of the calibration JSON (angles in degrees), for one unit."""
    leaves = [np.asarray(params.alpha_yx), np.asarray(params.alpha_zx), np.asarray(params.alpha_zy),
              np.asarray(params.sf), np.asarray(params.bias)]
    v = [float(x) for x in np.concatenate([np.ravel(x) for x in leaves])]
    if len(v) != 9:
        raise ValueError("to_dict takes the parameters of one unit; index a batch first")
    v[:3] = [math.degrees(a) for a in v[:3]]
    return dict(zip(PARAM_KEYS, v))


def from_dict(d: dict) -> Params:
    """Build `Params` from the calibration JSON's `params` object (angles in degrees).
    Names every missing key."""
    missing = [k for k in PARAM_KEYS if k not in d]
    if missing:
        raise KeyError(f"calibration parameters lack {', '.join(missing)}")
    v = [float(d[k]) for k in PARAM_KEYS]
    v[:3] = [math.radians(a) for a in v[:3]]
    return from_vector(np.asarray(v))


def matrix(params: Params) -> Float[Array, "... 3 3"]:
    """M = T · SF, the lower-triangular matrix of eq. 5."""
    sx, sy, sz = params.sf[..., 0], params.sf[..., 1], params.sf[..., 2]
    zero = jnp.zeros_like(sx)
    rows = [
        jnp.stack([sx, zero, zero], axis=-1),
        jnp.stack([params.alpha_yx * sx, sy, zero], axis=-1),
        jnp.stack([params.alpha_zx * sx, params.alpha_zy * sy, sz], axis=-1),
    ]
    return jnp.stack(rows, axis=-2)


def apply(params: Params, y_m: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Eq. 5: the compensated platform vector of each raw reading `y_m`."""
    # M u written out over its six nonzero entries (those of `matrix`), broadcasting as the
    # einsum "...ij,...j->...i" would (no dot: under vmap on a CPU a batched 3 × 3 product is
    # one library call per unit, several times the cost of these products). Built from
    # `matrix(params)` instead — a broadcast product, or its lower triangle indexed — the
    # Thin-Shell search's σ ran 2× slower (`jaxcal compare --methods thinshell`).
    sx, sy, sz = params.sf[..., 0], params.sf[..., 1], params.sf[..., 2]
    u = y_m - params.bias
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    return jnp.stack([sx * u0, params.alpha_yx * sx * u0 + sy * u1,
                      params.alpha_zx * sx * u0 + params.alpha_zy * sy * u1 + sz * u2], axis=-1)


def invert(params: Params, y_p: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """The exact inverse of `apply`: the raw reading that maps onto platform vector `y_p`.
    (Forward substitution through the lower-triangular T · SF.)"""
    sx, sy, sz = params.sf[..., 0], params.sf[..., 1], params.sf[..., 2]
    ayx, azx, azy = params.alpha_yx, params.alpha_zx, params.alpha_zy
    p0, p1, p2 = y_p[..., 0], y_p[..., 1], y_p[..., 2]
    u0 = p0 / sx  # u = y_m − b, with M u = y_p
    u1 = (p1 - ayx * sx * u0) / sy
    u2 = (p2 - azx * sx * u0 - azy * sy * u1) / sz
    return jnp.stack([u0, u1, u2], axis=-1) + params.bias


def residuals(params: Params, y_m: Float[Array, "m 3"], reference) -> Float[Array, " m"]:
    """Thin-Shell residuals |ŷ_i|² − |y|², one per position (units²)."""
    y_p = apply(params, y_m)
    return jnp.sum(y_p * y_p, axis=-1) - jnp.asarray(reference) ** 2


def residuals_about(base: Params, delta: Params, y_m: Float[Array, "m 3"], reference) -> Float[Array, " m"]:
    """`residuals` at base + delta, with the change from base computed from `delta` itself.

    |ŷ|² − |y|² cancels two numbers of size |y|², so `residuals` carries rounding of
    ε|y|² (≈ 1e-13 of σ for a magnetometer), which changes from point to point like noise.
    Here r = r(base) + Δr, with Δŷ = ΔM (y − b) + M Δ(y − b) and Δr = Δŷ · (2ŷ + Δŷ) from
    the parameter differences: the rounding of r(base) is the same at every delta, and Δr
    is exact to ε|Δr|. So σ at nearby points can be compared to ε of σ, which is what an
    interval search on σ needs (`jaxcal.core.engines.thinshell`)."""
    a = [base.alpha_yx, base.alpha_zx, base.alpha_zy]
    da = [delta.alpha_yx, delta.alpha_zx, delta.alpha_zy]
    s = [base.sf[..., i] for i in range(3)]
    ds = [delta.sf[..., i] for i in range(3)]

    def d_product(x, dx, z, dz):  # Δ(x z) from x, z and their changes
        return x * dz + dx * z + dx * dz

    u = y_m - base.bias  # the data about the base point, the same at every delta
    du = -delta.bias
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    du0, du1, du2 = du[..., 0], du[..., 1], du[..., 2]
    # M = T · SF (lower-triangular, `matrix`) and its change ΔM.
    m10, m20, m21 = a[0] * s[0], a[1] * s[0], a[2] * s[1]
    d10, d20, d21 = d_product(a[0], da[0], s[0], ds[0]), d_product(a[1], da[1], s[0], ds[0]), d_product(a[2], da[2], s[1], ds[1])
    y0 = s[0] * u0
    y1 = m10 * u0 + s[1] * u1
    y2 = m20 * u0 + m21 * u1 + s[2] * u2
    # Δŷ = ΔM u + (M + ΔM) Δu
    dy0 = ds[0] * u0 + (s[0] + ds[0]) * du0
    dy1 = d10 * u0 + ds[1] * u1 + (m10 + d10) * du0 + (s[1] + ds[1]) * du1
    dy2 = (d20 * u0 + d21 * u1 + ds[2] * u2
           + (m20 + d20) * du0 + (m21 + d21) * du1 + (s[2] + ds[2]) * du2)
    r0 = y0 * y0 + y1 * y1 + y2 * y2 - jnp.asarray(reference) ** 2
    dr = dy0 * (2 * y0 + dy0) + dy1 * (2 * y1 + dy1) + dy2 * (2 * y2 + dy2)
    return r0 + dr


def _count(y_m, mask):
    if mask is None:
        return y_m.shape[-2]
    return jnp.sum(mask, axis=-1)


def sigma(params: Params, y_m: Float[Array, "m 3"], reference, mask=None) -> Float[Array, ""]:
    """σ of eq. 7: sqrt(Σ (|ŷ_i|² − |y|²)² / (m − 1)), in units².

    `mask` (m,) of 0/1 marks the positions that count (for padded batches)."""
    return _sigma(residuals(params, y_m, reference), y_m, mask)


def sigma_about(base: Params, delta: Params, y_m: Float[Array, "m 3"], reference, mask=None) -> Float[Array, ""]:
    """σ of eq. 7 at base + delta from `residuals_about`: equal to `sigma` to rounding, but
    its rounding is ε of σ rather than ε|y|²/σ of it, so nearby points compare reliably."""
    return _sigma(residuals_about(base, delta, y_m, reference), y_m, mask)


def _sigma(r, y_m, mask):
    if mask is not None:
        r = jnp.where(mask, r, 0.0)
    return jnp.sqrt(jnp.sum(r * r, axis=-1) / (_count(y_m, mask) - 1))


def norm_errors(params: Params, y_m: Float[Array, "m 3"], reference) -> Float[Array, " m"]:
    """|ŷ_i| − |y| per position (units): the deviations of the paper's Fig. 4 and 5."""
    return jnp.linalg.norm(apply(params, y_m), axis=-1) - jnp.asarray(reference)


def norm_rmse(params: Params, y_m: Float[Array, "m 3"], reference, mask=None) -> Float[Array, ""]:
    """sqrt(mean((|ŷ_i| − |y|)²)), in units: the quantity the paper's Table I calls RMSE."""
    e = norm_errors(params, y_m, reference)
    if mask is not None:
        e = jnp.where(mask, e, 0.0)
    return jnp.sqrt(jnp.sum(e * e, axis=-1) / _count(y_m, mask))


# --- the residuals as a quadric (for the solvers' compressed least-squares problem) -------

def quadric_features(x: Float[Array, "... 3"]) -> Float[Array, "... 10"]:
    """φ(x) = [x₀², x₁², x₂², 2x₀x₁, 2x₀x₂, 2x₁x₂, 2x₀, 2x₁, 2x₂, 1] of `quadric`."""
    a, b, c = x[..., 0], x[..., 1], x[..., 2]
    return jnp.stack([a * a, b * b, c * c, 2 * a * b, 2 * a * c, 2 * b * c, 2 * a, 2 * b, 2 * c,
                      jnp.ones_like(a)], axis=-1)


def quadric(params: Params, reference, centre=0.0, scale=1.0) -> Float[Array, "10"]:
    """The residual of eq. 7 as a quadric in the data: coefficients q (10,) with

        residuals(params, y, reference) / reference² = quadric_features((y − centre) / scale) · q

    for every reading y. It is `residuals` expanded: |M(y − b)|² = s²(x − β)ᵀ S (x − β) with
    S = MᵀM, x = (y − centre)/s, β = (b − centre)/s. Because the residuals are linear in q,
    Σ rᵢ² depends on the data only through the 10 × 10 Gram matrix of the features, which
    is what lets the solvers work on 10 numbers per unit instead of one per position.
    One unit (no leading axes); written in scalars so that its Jacobian is cheap."""
    M = matrix(params)
    m = [[M[i, j] for j in range(3)] for i in range(3)]
    S = [[sum(m[k][i] * m[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    centre = jnp.broadcast_to(jnp.asarray(centre, dtype=float), (3,))
    beta = [(params.bias[i] - centre[i]) / scale for i in range(3)]
    k = (jnp.asarray(scale) / jnp.asarray(reference)) ** 2
    Sb = [sum(S[i][j] * beta[j] for j in range(3)) for i in range(3)]
    return jnp.stack([k * S[0][0], k * S[1][1], k * S[2][2], k * S[0][1], k * S[0][2], k * S[1][2],
                      -k * Sb[0], -k * Sb[1], -k * Sb[2], k * sum(beta[i] * Sb[i] for i in range(3)) - 1.0])
