"""The calibration engines as pure JAX functions of (positions, reference, mask).

Every engine consumes `model.residuals` / `model.sigma`; none re-derives the model.
`solve(...)` is the one jitted entry point; it vmaps over units (the batch engine does
exactly that) and returns `Solved(vector, status, iterations, evaluations)`.

Methods:

* `ellipsoid` — a closed-form algebraic fit of a general quadric, converted exactly to the
  lower-triangular factor M = T · SF (any lower-triangular matrix with a positive diagonal
  *is* a nine-parameter SEM), so no approximation is made in the conversion; it minimises
  an algebraic distance, not σ.
* `lm`, `gn`, `dogleg` — `optimistix.least_squares` with Levenberg–Marquardt, Gauss–Newton
  and Dogleg; `bfgs` — `optimistix.minimise` with BFGS on ½ Σ r². All start from the
  ellipsoid fit (or a data-based guess when it fails) and run with `throw=False`.
* `thinshell` — the paper's search (`jaxcal.thinshell`), `default` or `faithful` mode.

The iterative solvers work on normalised parameters (angles, scale factors, bias / |y|)
and residuals divided by |y|², so that one tolerance fits every unit system; σ and all
reported numbers are in the data's units.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optimistix as optx

from . import model, thinshell

METHODS = ("lm", "gn", "dogleg", "bfgs", "thinshell", "ellipsoid")
THINSHELL_MODES = ("default", "faithful")

#: Status codes carried out of the jitted solve, and what they mean.
STATUS = ("converged", "max_steps", "singular", "diverged", "nonfinite", "other")


@dataclasses.dataclass(frozen=True)
class Settings:
    """Static solver settings (hashable: part of the jit cache key).

    `rtol`/`atol` are optimistix's tolerances on the normalised problem. Thin-Shell:
    `faithful_sweeps` sweeps of the printed search (both modes), then in `default` mode
    `rounds` re-opened rounds of `sweeps` sweeps, widths × `shrink` per round."""

    rtol: float = 1e-8
    atol: float = 1e-10
    max_steps: int = 256
    thinshell_mode: str = "default"
    rounds: int = 8
    sweeps: int = 30
    shrink: float = 0.5
    faithful_sweeps: int = 60

    def __post_init__(self):
        if self.thinshell_mode not in THINSHELL_MODES:
            raise ValueError(f"unknown thinshell mode {self.thinshell_mode!r}; choose default or faithful")
        if not (0 < self.shrink < 1):
            raise ValueError(f"shrink must be in (0, 1), got {self.shrink}")
        if self.rounds < 1 or self.sweeps < 1 or self.max_steps < 1:
            raise ValueError("rounds, sweeps and max_steps must be positive")


class Solved(NamedTuple):
    vector: jax.Array  # (9,) model units, see model.to_vector
    status: jax.Array  # int index into STATUS
    iterations: jax.Array  # solver steps (Thin-Shell: sweeps)
    evaluations: jax.Array  # σ evaluations (Thin-Shell), residual evaluations otherwise (-1: not counted)


def _normalise(v, reference):
    return jnp.concatenate([v[:6], v[6:] / reference])


def _denormalise(u, reference):
    return jnp.concatenate([u[:6], u[6:] * reference])


def _mask_or_ones(y, mask):
    return jnp.ones(y.shape[0], bool) if mask is None else mask


def scaled_residuals(u, args):
    """Residuals |ŷ|² − |y|² divided by |y|², of normalised parameters `u` (masked rows 0)."""
    y, reference, mask = args
    r = model.residuals(model.from_vector(_denormalise(u, reference)), y, reference) / reference**2
    return jnp.where(mask, r, 0.0)


def ellipsoid_fit(y, reference, mask=None):
    """Closed-form algebraic ellipsoid fit → nine-parameter vector (NaN when the data do not
    define an ellipsoid)."""
    mask = _mask_or_ones(y, mask)
    w = mask.astype(y.dtype)
    n = jnp.sum(w)
    c0 = jnp.sum(y * w[:, None], axis=0) / n
    s0 = jnp.sqrt(jnp.sum(jnp.sum((y - c0) ** 2, axis=1) * w) / n)
    x = (y - c0) / s0  # centred and scaled, for a well-conditioned design matrix
    a, b, c = x[:, 0], x[:, 1], x[:, 2]
    D = jnp.stack([a * a, b * b, c * c, 2 * a * b, 2 * a * c, 2 * b * c, 2 * a, 2 * b, 2 * c], axis=1)
    D = D * w[:, None]
    coef, *_ = jnp.linalg.lstsq(D, w)
    A = jnp.array([[coef[0], coef[3], coef[4]], [coef[3], coef[1], coef[5]], [coef[4], coef[5], coef[2]]])
    g = coef[6:]
    centre = -jnp.linalg.solve(A, g)
    k = 1.0 + centre @ A @ centre
    S = (reference / s0) ** 2 * A / k  # (x − centre)ᵀ S (x − centre) s0² = |y|²  in raw units
    # M with Mᵀ M = S and M lower-triangular: reverse the axes, take the ordinary Cholesky
    # factor L (S' = L Lᵀ), reverse back.
    P = jnp.eye(3)[::-1]
    L = jnp.linalg.cholesky(P @ S @ P)
    M = P @ L.T @ P
    sf = jnp.diag(M)
    alpha = jnp.array([M[1, 0] / sf[0], M[2, 0] / sf[0], M[2, 1] / sf[1]])
    bias = c0 + s0 * centre
    return jnp.concatenate([alpha, sf, bias])


def data_guess(y, reference, mask=None):
    """A start from the data alone: no angles, the centre and radius of a sphere fit."""
    centre, radius = thinshell.sphere_fit(y, mask)
    return jnp.concatenate([jnp.zeros(3), jnp.full(3, reference / radius), centre])


def initial_vector(y, reference, mask=None):
    """The default start of the iterative methods: the ellipsoid fit or the sphere fit,
    whichever has the lower σ (the ellipsoid fit is poor, or not an ellipsoid, when the
    positions cover the sphere badly)."""
    mask = _mask_or_ones(y, mask)
    cands = jnp.stack([ellipsoid_fit(y, reference, mask), data_guess(y, reference, mask)])
    s = jax.vmap(lambda v: model.sigma(model.from_vector(v), y, reference, mask))(cands)
    ok = jnp.all(jnp.isfinite(cands), axis=1) & jnp.all(cands[:, 3:6] > 0, axis=1) & jnp.isfinite(s)
    s = jnp.where(ok, s, jnp.inf)
    return cands[jnp.argmin(s)]


#: MINPACK's gradient test: the largest cosine between the residual vector and a column of
#: the Jacobian at an optimum (measured 1e-8 to 2e-7 there, ≈ 1e-5 at the ellipsoid start).
GTOL = 1e-6


def gradient_cosine(u, args):
    """max_j |J_jᵀ r| / (|J_j| |r|) of the scaled residuals at normalised parameters `u`."""
    r = scaled_residuals(u, args)
    J = jax.jacfwd(scaled_residuals)(u, args)
    den = jnp.linalg.norm(J, axis=0) * jnp.linalg.norm(r)
    return jnp.max(jnp.abs(J.T @ r) / jnp.where(den > 0, den, 1.0))


def _status_of(result):
    R = optx.RESULTS
    conds = [
        result == R.successful,
        (result == R.max_steps_reached) | (result == R.nonlinear_max_steps_reached),
        (result == R.singular) | (result == R.breakdown) | (result == R.conlim),
        result == R.nonlinear_divergence,
        (result == R.nonfinite) | (result == R.nonfinite_input),
    ]
    return jnp.select(conds, jnp.arange(len(conds)), default=STATUS.index("other"))


def _optimistix(method, y, reference, mask, v0, s: Settings):
    args = (y, reference, mask)
    u0 = _normalise(v0, reference)
    if method == "bfgs":
        fn = lambda u, a: 0.5 * jnp.sum(scaled_residuals(u, a) ** 2)
        sol = optx.minimise(fn, optx.BFGS(rtol=s.rtol, atol=s.atol), u0, args, max_steps=s.max_steps, throw=False)
    else:
        solver = {
            "lm": optx.LevenbergMarquardt,
            "gn": optx.GaussNewton,
            "dogleg": optx.Dogleg,
        }[method](rtol=s.rtol, atol=s.atol)
        sol = optx.least_squares(scaled_residuals, solver, u0, args, max_steps=s.max_steps, throw=False)
    v = _denormalise(sol.value, reference)
    status = _status_of(sol.result)
    # optimistix's trust region can go on rejecting steps at the optimum once rounding makes
    # every step look uphill, and then reports the step limit from the right answer (seen
    # under vmap, where batched LAPACK rounds differently). MINPACK's gradient test settles
    # it: at a least-squares optimum the residual is orthogonal to every Jacobian column.
    at_optimum = gradient_cosine(sol.value, args) <= GTOL
    status = jnp.where((status == STATUS.index("max_steps")) & at_optimum, 0, status)
    # A "successful" solve that ended on non-finite numbers is not a calibration.
    status = jnp.where(jnp.all(jnp.isfinite(v)) | (status != 0), status, STATUS.index("nonfinite"))
    steps = sol.stats["num_steps"]
    return Solved(v, status, steps, jnp.asarray(-1))


@functools.partial(jax.jit, static_argnames=("method", "settings"))
def solve(y, reference, mask=None, init=None, lo=None, hi=None, *, method: str = "lm",
          settings: Settings = Settings()) -> Solved:
    """Fit one unit: positions `y` (m, 3), `reference` |y|, optional `mask` (m,) of valid
    rows, optional start `init` (9,) for the iterative methods, optional Thin-Shell
    intervals `lo`, `hi` (9,). Pure and jitted; vmap it over units."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    y = jnp.asarray(y, dtype=float)
    reference = jnp.asarray(reference, dtype=float)
    mask = _mask_or_ones(y, mask)
    if method == "ellipsoid":
        v = ellipsoid_fit(y, reference, mask)
        ok = jnp.all(jnp.isfinite(v)) & jnp.all(v[3:6] > 0)
        return Solved(v, jnp.where(ok, 0, STATUS.index("nonfinite")), jnp.asarray(1), jnp.asarray(1))
    if method == "thinshell":
        if lo is None or hi is None:
            lo0, hi0 = thinshell.initial_intervals(y, reference, mask)
            lo = lo0 if lo is None else lo
            hi = hi0 if hi is None else hi
        if settings.thinshell_mode == "faithful":
            v, ok, ev = thinshell.faithful(y, reference, lo, hi, mask, sweeps=settings.faithful_sweeps)
            it = settings.faithful_sweeps
        else:
            v, ok, it, ev = thinshell.search(y, reference, lo, hi, mask, rounds=settings.rounds, sweeps=settings.sweeps,
                                             shrink=settings.shrink, faithful_sweeps=settings.faithful_sweeps)
        status = jnp.where(ok, 0, jnp.where(jnp.all(jnp.isfinite(v)), STATUS.index("max_steps"), STATUS.index("nonfinite")))
        return Solved(v, status, jnp.asarray(it), jnp.asarray(ev))
    v0 = initial_vector(y, reference, mask) if init is None else jnp.asarray(init, dtype=float)
    return _optimistix(method, y, reference, mask, v0, settings)
