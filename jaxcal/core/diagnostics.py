"""Diagnostics of a calibration problem: can the data determine the nine parameters, how
well, and how good the coverage is. The pure functions vmap over units (the batch engine
uses them). The host-side gate that refuses hopeless data is `jaxcal.apps.checks`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg, model
from . import problem as pb
from .model import PARAM_KEYS

#: The paper's coverage rule: at least this many positions per quadrant per axis.
MIN_PER_QUADRANT = 3
#: Below this ratio of the smallest to the largest singular value of the centred positions
#: they lie on one plane (a great circle) or on one cone (a small circle): refused.
PLANARITY_LIMIT = 0.02
#: Above this condition number of the Jacobian the parameters are not determined.
CONDITION_LIMIT = 1e10
#: A reference more than this far (relative) from the radius of the sphere fitted to the data
#: (`checks.sphere_fits`: any hard iron allowed) is refused.
REFERENCE_TOLERANCE = 0.20


def coverage(vectors, mask=None):
    """Positions per quadrant per axis: (3, 4) counts. For each axis k, a position's
    direction is projected onto the plane of the other two axes (a, b in cyclic order) and
    counted in the quadrant of that projection. The quadrants are centred on the axes
    (+a, +b, −a, −b, each ±45°), so the paper's 30°-step positions sit 15° from every
    boundary and a placement error does not move them across one: the paper's 36 positions
    give 3 per quadrant per axis from the rotations about that axis alone. Directions within
    ~11° of axis k (projection below 0.2 of the length) count nowhere, as they say nothing
    about rotation about k.

    Pass vectors centred on the sphere (calibrated, or raw minus the bias). Numpy in, numpy
    out (host code: nothing to compile); JAX arrays (inside jit/vmap) use jax.numpy."""
    xp = np if isinstance(vectors, np.ndarray) and not isinstance(mask, jax.Array) else jnp
    v = xp.asarray(vectors, dtype=float)
    ok = xp.ones(v.shape[:-1], bool) if mask is None else xp.asarray(mask)
    n = xp.linalg.norm(v, axis=-1)
    rows = []
    for k in range(3):
        a, b = v[..., (k + 1) % 3], v[..., (k + 2) % 3]
        use = ok & (a * a + b * b > 0.04 * n * n)
        # The quadrant of angle atan2(b, a) in [−45°, 45°), [45°, 135°), ... as comparisons
        # (no arctan: this runs for every unit of a batch).
        quadrants = [(a > 0) & (b < a) & (b >= -a), (b > 0) & (a <= b) & (a > -b),
                     (a < 0) & (b > a) & (b <= -a), (b < 0) & (a >= b) & (a < -b)]
        # int32 counts: summing booleans as int64 makes XLA convert every comparison first.
        rows.append(xp.stack([xp.sum(use & q, dtype=xp.int32) for q in quadrants]))
    return xp.stack(rows)


def planarity(y, mask=None):
    """Smallest over largest singular value of the centred positions (0: one plane): the
    square root of the extreme eigenvalues of their 3 × 3 scatter matrix (written out, no
    LAPACK call; exact to rounding for ratios above ~1e-7, which is all a threshold of 0.02
    needs)."""
    ok = jnp.ones(y.shape[0], bool) if mask is None else mask
    w = ok.astype(y.dtype)
    c = jnp.sum(jnp.where(ok[:, None], y, 0.0), axis=0) / jnp.sum(w)
    X = jnp.where(ok[:, None], y - c, 0.0)
    C = _linalg.gram(X)
    C = C / jnp.trace(C)
    big = _linalg.largest_eigenvalue(C)
    adj, det = _linalg.adjugate3(C)  # C⁻¹ = adj / det
    small = det / _linalg.largest_eigenvalue(adj)  # 1 / λ_max(C⁻¹)
    return jnp.sqrt(jnp.maximum(small, 0.0) / big)


def condition_number(vector, y, reference, mask=None, problem=None):
    """Condition number of the Jacobian of the residuals (normalised parameters: angles,
    scale factors, bias/|y|; residuals / |y|²) at `vector`. Computed on the compressed
    residuals (`problem.Problem`: the same singular values) without LAPACK
    (`_linalg.condition_number`: within 3e-4 of an SVD on calibration Jacobians)."""
    problem = pb.compress(y, reference, mask) if problem is None else problem
    J = jax.jacfwd(pb.compressed_residuals)(pb.normalise(vector, reference), problem)
    return _linalg.condition_number(J, rolled=True)


def residual_sd_factor(vector, y):
    """2 |Mᵀ ŷ_i| per position: the sd of residual i per unit of per-axis reading noise
    (first order: d(|ŷ|²)/dy_m = 2 Mᵀ ŷ)."""
    p = model.from_vector(vector)
    yp = model.apply(p, y)
    g = jnp.einsum("ji,mj->mi", model.matrix(p), yp)
    return 2.0 * jnp.linalg.norm(g, axis=-1)


def noise_sd_estimate(vector, y, reference, mask=None):
    """Per-axis reading noise sd implied by the residuals at the fit (m − 9 dof)."""
    ok = jnp.ones(y.shape[0], bool) if mask is None else mask
    r = model.residuals(model.from_vector(vector), y, reference) / residual_sd_factor(vector, y)
    r = jnp.where(ok, r, 0.0)
    return jnp.sqrt(jnp.sum(r * r) / (jnp.sum(ok) - 9))


def crb_information(vector, y, reference, noise_sd, mask=None, problem=None):
    """Fisher information of the nine parameters (model units: radians, –, input units)
    for a per-axis Gaussian reading noise of sd `noise_sd` on each position, the reference
    known exactly: Σ_i g_i g_iᵀ / var_i with g_i = ∂r_i/∂θ, var_i = noise_sd² (2|Mᵀŷ_i|)².

    Computed through `model.quadric` (r_i = |y|² φ(x_i)·q(θ)): the sum is
    |y|⁴ Q'ᵀ (Σ_i φ_i φ_iᵀ / var_i) Q' with Q' = ∂q/∂θ, a 10 × 9 Jacobian, instead of
    one gradient per position."""
    ok = jnp.ones(y.shape[0], bool) if mask is None else mask
    problem = pb.compress(y, reference, ok) if problem is None else problem
    sd = noise_sd * residual_sd_factor(vector, y)
    Fw = jnp.where(ok[:, None], pb.quadric_rows(y, ok, problem.centre, problem.scale) / sd[:, None], 0.0)
    Q = jax.jacfwd(lambda v: model.quadric(model.from_vector(v), reference, problem.centre, problem.scale))(vector)
    return jnp.asarray(reference) ** 4 * (Q.T @ _linalg.gram(Fw) @ Q)


def crb_covariance(vector, y, reference, noise_sd, mask=None):
    """Cramér–Rao bound (9, 9): the inverse of `crb_information`."""
    return jnp.linalg.inv(crb_information(vector, y, reference, noise_sd, mask))


def crb_sd(vector, y, reference, noise_sd, mask=None, problem=None):
    """CRB sd (9,) in model units (angles in radians): sqrt diag of `crb_covariance`,
    without forming the inverse (`_linalg.inverse_diagonal`, no LAPACK call)."""
    # The information matrix is badly scaled (radians against input units): scale it to a
    # unit diagonal before factorising, and back.
    F = crb_information(vector, y, reference, noise_sd, mask, problem)
    d = jnp.sqrt(jnp.diagonal(F))
    return jnp.sqrt(_linalg.inverse_diagonal(F / (d[:, None] * d[None, :]), rolled=True)) / d


# --- identifiability (issue 14) ------------------------------------------------------------

#: The plausible range of each parameter against which its Cramér–Rao sd is judged:
#: angles 1° (4 × the ADIS16405 data sheet's 0.2–0.25° non-orthogonality), scale factors
#: 5 % of their value (≈ 3 × the data sheet's sensitivity spread of 1.5–2 %), biases 5 % of
#: the data's fitted radius (the accelerometer's 50 mg of 1 g; a magnetometer's hard iron
#: is the board's, not the data sheet's). Relative, so that it holds in any units (counts).
PLAUSIBLE_ANGLE = math.radians(1.0)
PLAUSIBLE_SF = 0.05
PLAUSIBLE_BIAS = 0.05
#: Above this CRB sd / plausible range a parameter is *weakly determined* (a warning) ...
WEAK_LIMIT = 1.0
#: ... and above this it is *not determined*: refused (or fitted with a prior). Measured
#: (36 positions, ADIS16405 noise): the paper's protocol 0.02–0.04; pitch and roll within
#: ±40° 0.5–1.4 over ten seeds; a magnetometer turned about the vertical with 8° tilts
#: 0.6–1.2; within ±25° (accelerometer) 18–20 after the fit (3.8–4.6 at the start); with
#: 5° tilts (singular value ratio ≈ 0.1) 8–13 after (1.4–2.4 at the start).
IDENTIFY_LIMIT = 3.0
#: The noise sd behind the decision is at least this fraction of the radius: a fit that
#: overfits (σ far below the noise) must not make its own parameters look determined.
NOISE_FLOOR = 1e-4


#: A fitted parameter set outside these is not a calibration, whatever the solver says:
#: |angle| ≤ 30°, scale factors in [0.2, 5] and within a factor 3 of each other (the
#: posterior's flat prior), the bias within one fitted radius of the sphere fit's centre.
MAX_ANGLE_DEG, SF_RANGE, MAX_SF_RATIO = 30.0, (0.2, 5.0), 3.0


def plausible(vector, centre, radius):
    """Whether a fitted vector (model units, the reference's units) is physically
    plausible (see `MAX_ANGLE_DEG`); traceable. `jaxcal.apps.checks.implausible` says why not."""
    sf = vector[3:6]
    ok = jnp.all(jnp.isfinite(vector)) & jnp.all(jnp.abs(vector[:3]) <= math.radians(MAX_ANGLE_DEG))
    ok &= (jnp.min(sf) >= SF_RANGE[0]) & (jnp.max(sf) <= SF_RANGE[1]) & (jnp.max(sf) <= MAX_SF_RATIO * jnp.min(sf))
    d = jnp.sqrt(jnp.sum((vector[6:] - centre) ** 2))
    return ok & ~(d > radius)


def plausible_range(vector, radius):
    """(9,) model units: see `PLAUSIBLE_ANGLE`, `PLAUSIBLE_SF`, `PLAUSIBLE_BIAS`."""
    return jnp.concatenate([jnp.full(3, PLAUSIBLE_ANGLE), PLAUSIBLE_SF * jnp.abs(vector[3:6]),
                            jnp.full(3, PLAUSIBLE_BIAS * radius)])


def identifiability_noise(start, vector, y, reference, noise_sd, mask=None):
    """The noise sd behind the identifiability decision: `noise_sd` if given (not NaN),
    else the smaller residual estimate at the data's closed-form start and at the fit (an
    unconverged fit far from the optimum must not inflate it; `identifiability` floors it
    against an overfit)."""
    est = jnp.fmin(noise_sd_estimate(start, y, reference, mask), noise_sd_estimate(vector, y, reference, mask))
    return jnp.where(jnp.isnan(noise_sd), est, noise_sd)


def identifiability(vector, y, reference, noise_sd, mask=None, problem=None, radius=None):
    """CRB sd / plausible range (9,) at `vector`, with the noise sd `noise_sd` (NaN: the
    residual estimate at `vector`; `identifiability_noise`), floored at `NOISE_FLOOR` × the
    radius. Above `IDENTIFY_LIMIT` the data do not determine that parameter; NaN or inf:
    nothing does."""
    ok = jnp.ones(y.shape[0], bool) if mask is None else mask
    if radius is None:
        radius = pb.sphere_fit(y, ok)[1]
    est = noise_sd_estimate(vector, y, reference, ok)
    noise = jnp.where(jnp.isnan(noise_sd), est, noise_sd)
    # No residual degrees of freedom (nine positions): no estimate; the geometry alone decides.
    noise = jnp.maximum(jnp.where(jnp.isfinite(noise), noise, 0.0), NOISE_FLOOR * radius)
    rel = crb_sd(vector, y, reference, noise, ok, problem) / plausible_range(vector, radius)
    return jnp.where(jnp.isfinite(rel), rel, jnp.inf)


def sd_to_dict(sd) -> dict[str, float]:
    """Model-unit sds (9,) → the JSON keys (angles in degrees)."""
    sd = [float(x) for x in np.asarray(sd)]
    sd[:3] = [math.degrees(a) for a in sd[:3]]
    return dict(zip(PARAM_KEYS, sd))


# --- host-side checks ------------------------------------------------------------------

#: The keys of `summary`, in a fixed order.
SUMMARY_KEYS = ("sigma_before", "sigma_after", "rmse_before", "rmse_after", "residuals", "noise_sd_estimate",
                "noise_sd", "crb_sd", "condition_number", "coverage_before", "coverage_after", "planarity")


@jax.jit
def summary(vector, y, reference, mask=None, noise_sd=jnp.nan, problem=None):
    """Everything reported about one fit, in one jitted (and vmap-able) call: σ and RMSE
    before (identity) and after, residuals, the noise estimate, the CRB sd (with `noise_sd`,
    or the estimate when it is NaN), the condition number, coverage before (raw minus the
    data centre) and after, and planarity. NaN where the fit is not finite. `problem`: the
    solve's `problem.Problem` of the same data, if at hand (saves recomputing it)."""
    mask = jnp.ones(y.shape[0], bool) if mask is None else mask
    p = model.from_vector(vector)
    ident = model.Params.identity()
    est = noise_sd_estimate(vector, y, reference, mask)
    sd = jnp.where(jnp.isnan(noise_sd), est, noise_sd)
    centre = pb.data_centre_radius(y, mask)[0]
    return {
        "sigma_before": model.sigma(ident, y, reference, mask),
        "sigma_after": model.sigma(p, y, reference, mask),
        "rmse_before": model.norm_rmse(ident, y, reference, mask),
        "rmse_after": model.norm_rmse(p, y, reference, mask),
        "residuals": jnp.where(mask, model.residuals(p, y, reference), jnp.nan),
        "noise_sd_estimate": est,
        "noise_sd": sd,
        "crb_sd": crb_sd(vector, y, reference, sd, mask, problem),
        "condition_number": condition_number(vector, y, reference, mask, problem),
        "coverage_before": coverage(y - centre, mask),
        "coverage_after": coverage(model.apply(p, y), mask),
        "planarity": planarity(y, mask),
    }
