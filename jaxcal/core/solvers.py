"""The calibration engines as pure JAX functions of (positions, reference, mask).

Every engine consumes the model (`model.residuals`, `model.sigma`, and `model.quadric`,
the same residuals written as a quadric in the data); none re-derives it. `solve(...)` is
the one jitted entry point; it vmaps over units (the batch engine does exactly that) and
returns `Solved(vector, status, iterations, evaluations)`.

The iterative methods work on the **compressed problem** (`Problem`, `compress`): the
residuals are linear in the ten quadric coefficients, so the m residuals of a unit can be
replaced by ten with the same sum of squares, Gauss–Newton matrix and gradient (Lᵀ q(θ),
with L the Cholesky factor of the features' Gram matrix). Their cost per step no longer
grows with m, and all small linear algebra is written out (`jaxcal.core._linalg`), so that under
vmap a step is a few fused loops over the units, with no LAPACK call per unit.

Methods:

* `ellipsoid` — a closed-form algebraic fit of a general quadric (read off the same
  Cholesky factor), converted exactly to the lower-triangular factor M = T · SF (any
  lower-triangular matrix with a positive diagonal *is* a nine-parameter SEM), so no
  approximation is made in the conversion; it minimises an algebraic distance, not σ.
* `lm` — Levenberg–Marquardt (`LevenbergMarquardt`, an optimistix least-squares solver
  written here for the batch: Nielsen's damping update, MINPACK-style stopping); `gn`,
  `dogleg` — optimistix's `GaussNewton` and `Dogleg` (linear solves by `NormalCholesky`);
  `bfgs` — optimistix's `BFGS` on ½ Σ r². All run through `optx.least_squares` /
  `optx.minimise` with `throw=False`, from the ellipsoid fit (or a sphere fit when that has
  the lower σ).
* `thinshell` — the paper's search (`jaxcal.core.thinshell`), `default` or `faithful` mode, on
  σ of the full residuals.

The iterative solvers work on normalised parameters (angles, scale factors, bias / |y|)
and residuals divided by |y|², so that one tolerance fits every unit system; σ and all
reported numbers are computed from the full residuals, in the data's units.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from . import _linalg, model, thinshell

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
    rounds: int = 30
    sweeps: int = 8
    shrink: float = 0.8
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


# --- the compressed problem -----------------------------------------------------------------

class Problem(NamedTuple):
    """One unit's least-squares problem, compressed. The scaled residuals are linear in the
    coefficients of `model.quadric`, rᵢ/|y|² = φ(xᵢ)·q(θ) with xᵢ = (yᵢ − centre)/scale, so
    Σ rᵢ² = qᵀ G q with G = Σ φ(xᵢ)φ(xᵢ)ᵀ = L Lᵀ, and the 10 numbers Lᵀ q(θ) are residuals
    with exactly the same sum of squares, Gauss–Newton matrix JᵀJ and gradient Jᵀr as the m
    original ones. The iterative solvers work on those: their cost no longer grows with m."""

    reference: jax.Array
    mask: jax.Array  # (m,) bool, the positions behind the ten residuals
    centre: jax.Array  # (3,) mean of the valid positions
    scale: jax.Array  # rms distance of the valid positions from the centre
    L: jax.Array  # (10, 10) lower-triangular, L Lᵀ = G


def compress(y, reference, mask=None) -> Problem:
    """The compressed problem of positions `y` (m, 3) (valid rows `mask`)."""
    mask = _mask_or_ones(y, mask)
    w = mask.astype(y.dtype)
    n = jnp.sum(w)
    ys = jnp.where(mask[:, None], y, 0.0)
    centre = jnp.sum(ys, axis=0) / n
    scale = jnp.sqrt(jnp.sum(jnp.sum((ys - centre) ** 2, axis=1) * w) / n)
    F = quadric_rows(y, mask, centre, scale)
    return Problem(reference, mask, centre, scale, _linalg.cholesky(_linalg.gram(F)))


def quadric_rows(y, mask, centre, scale):
    """φ((yᵢ − centre)/scale) (m, 10) of `model.quadric_features`, masked rows zero (they
    may hold NaN)."""
    x = jnp.where(mask[:, None], (y - centre) / scale, 0.0)
    return jnp.where(mask[:, None], model.quadric_features(x), 0.0)


def compressed_residuals(u, problem: Problem):
    """Lᵀ q(θ) (10,) at normalised parameters `u`: see `Problem`."""
    p = model.from_vector(_denormalise(u, problem.reference))
    q = model.quadric(p, problem.reference, problem.centre, problem.scale)
    return jnp.sum(problem.L * q[:, None], axis=0)  # Lᵀ q, element-wise: see _linalg.matmul


def ellipsoid_fit(problem: Problem):
    """Closed-form algebraic ellipsoid fit → nine-parameter vector (NaN when the data do not
    define an ellipsoid). The general quadric xᵀAx + 2gᵀx = 1 in the centred, scaled
    coordinates of `problem` is the least-squares regression of the constant feature on the
    other nine, read off the Cholesky factor: a = L₁₁⁻ᵀ l₂₁."""
    L = problem.L
    a = _linalg.solve_upper(L[:9, :9].T, L[9, :9])
    A = jnp.array([[a[0], a[3], a[4]], [a[3], a[1], a[5]], [a[4], a[5], a[2]]])
    adj, det = _linalg.adjugate3(A)
    centre = -(adj @ a[6:9]) / det  # NaN or ∞ when A is singular
    k = 1.0 + centre @ A @ centre
    S = (problem.reference / problem.scale) ** 2 * A / k  # (y − b)ᵀ S (y − b) = |y|²  in raw units
    # M with Mᵀ M = S and M lower-triangular: reverse the axes, take the ordinary Cholesky
    # factor L (S' = L Lᵀ), reverse back.
    P = jnp.eye(3)[::-1]
    C = _linalg.cholesky(P @ S @ P)
    M = P @ C.T @ P
    sf = jnp.diag(M)
    ok = jnp.all(sf > 0)
    sf = jnp.where(ok, sf, jnp.nan)
    alpha = jnp.array([M[1, 0] / sf[0], M[2, 0] / sf[0], M[2, 1] / sf[1]])
    bias = problem.centre + problem.scale * centre
    return jnp.concatenate([alpha, sf, bias])


def data_guess(y, reference, mask=None):
    """A start from the data alone: no angles, the centre and radius of a sphere fit."""
    centre, radius = thinshell.sphere_fit(y, mask)
    return jnp.concatenate([jnp.zeros(3), jnp.full(3, reference / radius), centre])


def initial_vector(y, reference, mask=None, problem: Problem | None = None):
    """The default start of the iterative methods: the ellipsoid fit or the sphere fit,
    whichever has the lower σ (the ellipsoid fit is poor, or not an ellipsoid, when the
    positions cover the sphere badly)."""
    mask = _mask_or_ones(y, mask)
    problem = compress(y, reference, mask) if problem is None else problem
    cands = jnp.stack([ellipsoid_fit(problem), data_guess(y, reference, mask)])
    s = jax.vmap(lambda v: model.sigma(model.from_vector(v), y, reference, mask))(cands)
    ok = jnp.all(jnp.isfinite(cands), axis=1) & jnp.all(cands[:, 3:6] > 0, axis=1) & jnp.isfinite(s)
    s = jnp.where(ok, s, jnp.inf)
    return cands[jnp.argmin(s)]


#: MINPACK's gradient test: the largest cosine between the residual vector and a column of
#: the Jacobian. At an optimum it is rounding (≤ 1e-9 measured); ≈ 1e-5 at the ellipsoid
#: start. No solve is called converged above it.
GTOL = 1e-6


def _cosine(g, colsq, f):
    """max_j |J_jᵀ r| / (|J_j| |r|) from the gradient g = Jᵀr, the squared column norms
    (the diagonal of JᵀJ) and f = |r|²."""
    den = jnp.sqrt(colsq * f)
    return jnp.max(jnp.abs(g) / jnp.where(den > 0, den, 1.0))


def gradient_cosine(u, problem: Problem):
    """max_j |J_jᵀ r| / (|J_j| |r|) of the scaled residuals at normalised parameters `u`
    (computed on the compressed residuals, which have the same JᵀJ, Jᵀr and |r|)."""
    r = compressed_residuals(u, problem)
    J = jax.jacfwd(compressed_residuals)(u, problem)
    return _cosine(J.T @ r, jnp.sum(J * J, axis=0), jnp.sum(r * r))


# --- Levenberg–Marquardt ----------------------------------------------------------------------

class _LMState(eqx.Module):
    r: jax.Array  # the residuals at y
    f: jax.Array  # Σ r² at y
    lam: jax.Array  # damping, relative to diag(JᵀJ)
    nu: jax.Array  # growth factor of lam after a rejected step
    done: jax.Array


class LevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg–Marquardt for small, dense least-squares problems, as an optimistix solver
    (`optx.least_squares(fn, LevenbergMarquardt(), y0, ...)`), built for the batch.

    Each step solves (JᵀJ + λ diag JᵀJ) δ = −Jᵀr by a Cholesky factorisation written out
    element by element (`_linalg`: under vmap a few fused loops, no LAPACK call), updates λ
    by the gain ratio (Nielsen's rule), and stops when

    * an accepted step is below `atol + rtol · max|y|` (max norm), or the predicted
      reduction of Σ r² is at rounding level (no step can improve the fit; that last step
      is taken without the gain test, whose ratio is then noise), **and**
    * MINPACK's gradient test holds (`GTOL`), or the residuals are at rounding level (an
      exact fit; pass `options={"n_residuals": m}` when the residuals are compressed ones of
      m): a stop away from an optimum is never called converged; it runs on to `max_steps`.

    Why not `optx.LevenbergMarquardt`: at the optimum its trust region goes on rejecting
    steps whose gain is rounding noise, and its termination needs two accepted steps after
    the optimum is reached; under vmap every unit waits for the slowest, so it took 4–19
    steps where this takes 1–3 (benchmarks/batch.py compares both)."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        r, _ = fn(y, args)
        return _LMState(r=r, f=jnp.sum(r * r), lam=jnp.asarray(1e-3), nu=jnp.asarray(2.0), done=jnp.asarray(False))

    def step(self, fn, y, args, options, state, tags):
        res = lambda u: fn(u, args)[0]
        r, J = state.r, jax.jacfwd(res)(y)
        H = _linalg.gram(J)
        g = J.T @ r
        colsq = jnp.diagonal(H)
        d = jnp.maximum(colsq, 1e-12 * jnp.max(colsq))
        delta = -_linalg.spd_solve(H + jnp.diag(state.lam * d), g)
        y2 = y + delta
        r2 = res(y2)
        f, f2 = state.f, jnp.sum(r2 * r2)
        pred = -(2 * jnp.sum(g * delta) + jnp.sum(delta * (H @ delta)))
        rho = (f - f2) / jnp.where(pred > 0, pred, 1.0)
        eps = jnp.finfo(f.dtype).eps
        floor = pred <= 4 * eps * f
        # At the floor the gain ratio is rounding noise: the step is taken on the model's
        # word (it comes from the gradient, which rounding enters only linearly), so that
        # the last step does not depend on which way a comparison of noise fell.
        accept = jnp.isfinite(f2) & (pred > 0) & ((rho > 1e-4) | floor)
        lam = jnp.where(accept, state.lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), state.lam * state.nu)
        nu = jnp.where(accept, 2.0, 2 * state.nu)
        small = jnp.max(jnp.abs(delta)) <= self.atol + self.rtol * jnp.max(jnp.abs(y))
        # Residuals at rounding level (data on an exact ellipsoid): the gradient test means
        # nothing there, the fit is exact. The scale is the number of residuals behind the
        # compressed ones, or of the residuals themselves.
        exact = f <= options.get("n_residuals", r.size) * (64 * eps) ** 2
        done = ((small & accept) | floor) & ((_cosine(g, colsq, f) <= GTOL) | exact)
        y = jnp.where(accept, y2, y)
        return y, _LMState(r=jnp.where(accept, r2, r), f=jnp.where(accept, f2, f), lam=lam, nu=nu, done=done), None

    def terminate(self, fn, y, args, options, state, tags):
        return state.done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


class NormalCholesky(lx.AbstractLinearSolver):
    """A lineax solver for the small least-squares systems of optimistix's Gauss–Newton and
    Dogleg: the normal equations by the written-out Cholesky of `_linalg` (no LAPACK call
    per unit under vmap). The Jacobian is already compressed (`Problem`), well scaled, and
    at most 10 × 9 here."""

    def init(self, operator, options):
        return operator.as_matrix()

    def compute(self, state, vector, options):
        A = state
        b, _ = jax.flatten_util.ravel_pytree(vector)
        x = _linalg.spd_solve(_linalg.gram(A), A.T @ b)
        ok = jnp.all(jnp.isfinite(x))
        return x, lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.singular), {}

    def transpose(self, state, options):
        return state.T, options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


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


def _optimistix(method, problem: Problem, v0, s: Settings):
    reference = problem.reference
    u0 = _normalise(v0, reference)
    if method == "bfgs":
        fn = lambda u, p: 0.5 * jnp.sum(compressed_residuals(u, p) ** 2)
        sol = optx.minimise(fn, optx.BFGS(rtol=s.rtol, atol=s.atol), u0, problem, max_steps=s.max_steps, throw=False)
    else:
        solver = {
            "lm": lambda: LevenbergMarquardt(rtol=s.rtol, atol=s.atol),
            "gn": lambda: optx.GaussNewton(rtol=s.rtol, atol=s.atol, linear_solver=NormalCholesky()),
            "dogleg": lambda: optx.Dogleg(rtol=s.rtol, atol=s.atol, linear_solver=NormalCholesky()),
        }[method]()
        sol = optx.least_squares(compressed_residuals, solver, u0, problem, max_steps=s.max_steps, throw=False,
                                 options={"n_residuals": jnp.sum(problem.mask)} if method == "lm" else None)
    v = _denormalise(sol.value, reference)
    status = _status_of(sol.result)
    # optimistix's trust regions can go on rejecting steps at the optimum once rounding
    # makes every step look uphill, and then report the step limit from the right answer.
    # MINPACK's gradient test settles it: at a least-squares optimum the residual is
    # orthogonal to every Jacobian column. (`LevenbergMarquardt` applies that test at every
    # step and so stops at once at an optimum: not needed, and not paid for, there.)
    if method != "lm":
        at_optimum = gradient_cosine(sol.value, problem) <= GTOL
        status = jnp.where((status == STATUS.index("max_steps")) & at_optimum, 0, status)
    # A "successful" solve that ended on non-finite numbers is not a calibration.
    status = jnp.where(jnp.all(jnp.isfinite(v)) | (status != 0), status, STATUS.index("nonfinite"))
    steps = sol.stats["num_steps"]
    return Solved(v, status, steps, jnp.asarray(-1))


@functools.partial(jax.jit, static_argnames=("method", "settings"))
def solve(y, reference, mask=None, init=None, lo=None, hi=None, problem=None, *, method: str = "lm",
          settings: Settings = Settings()) -> Solved:
    """Fit one unit: positions `y` (m, 3), `reference` |y|, optional `mask` (m,) of valid
    rows, optional start `init` (9,) for the iterative methods, optional Thin-Shell
    intervals `lo`, `hi` (9,), optional `problem` (`compress(y, reference, mask)`, if the
    caller has it). Pure and jitted; vmap it over units."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    y = jnp.asarray(y, dtype=float)
    reference = jnp.asarray(reference, dtype=float)
    mask = _mask_or_ones(y, mask)
    if problem is None:  # (unused by faithful Thin-Shell: jit drops it there)
        problem = compress(y, reference, mask)
    if method == "ellipsoid":
        v = ellipsoid_fit(problem)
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
            # Held to the gradient test, as every solver here is: rounds whose widths ran
            # out before the estimate arrived also stop lowering σ, and pass their own test.
            ok = ok & (gradient_cosine(_normalise(v, reference), problem) <= GTOL)
        status = jnp.where(ok, 0, jnp.where(jnp.all(jnp.isfinite(v)), STATUS.index("max_steps"), STATUS.index("nonfinite")))
        return Solved(v, status, jnp.asarray(it), jnp.asarray(ev))
    v0 = initial_vector(y, reference, mask, problem) if init is None else jnp.asarray(init, dtype=float)
    return _optimistix(method, problem, v0, settings)
