"""`LevenbergMarquardt`: the optimistix solver behind the `LM` engine, written here for the
batch. Its own module so that making an engine (the registry, the CLI's start-up) does not
import optimistix: `LM.solver()` imports it when a solve is traced."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from .. import _linalg
from .. import problem as pb

#: Nielsen's damping update (H. B. Nielsen, "Damping parameter in Marquardt's method",
#: IMM-REP-1999-05): start at λ = τ = 1e-3 relative to diag(JᵀJ); after a rejected step
#: multiply λ by ν, starting at 2 and doubling on each further rejection; after an accepted
#: step with gain ratio ρ multiply λ by max(1/3, 1 − (2ρ − 1)³) and reset ν to 2.
LAMBDA0, NU0 = 1e-3, 2.0
#: A step is accepted when its gain ratio (actual over predicted decrease of Σ r²) exceeds
#: this: any real decrease, with a margin above a ratio that rounding alone can give.
MIN_GAIN = 1e-4
#: Residuals at rounding level: Σ r² ≤ n (64 ε)², 64 ε being a generous rounding of one
#: scaled residual |ŷ|²/|y|² − 1 computed from O(1) terms.
EXACT_ULPS = 64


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
    * MINPACK's gradient test holds (`problem.GTOL`), or the residuals are at rounding level
      (an exact fit; pass `options={"n_residuals": m}` when the residuals are compressed
      ones of m): a stop away from an optimum is never called converged; it runs on to
      `max_steps`.

    `lambda0` (default `LAMBDA0`): a start known to be close to the optimum can begin
    nearly Gauss–Newton (the compass stages, `apps.compass.solver_of`).

    Why not `optx.LevenbergMarquardt`: at the optimum its trust region goes on rejecting
    steps whose gain is rounding noise, and its termination needs two accepted steps after
    the optimum is reached; under vmap every unit waits for the slowest, so it took 4–19
    steps where this takes 1–3 (benchmarks/batch.py compares both)."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    lambda0: float = LAMBDA0  # the first step's damping, relative to diag(JᵀJ)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        r, _ = fn(y, args)
        return _LMState(r=r, f=jnp.sum(r * r), lam=jnp.asarray(self.lambda0), nu=jnp.asarray(NU0),
                        done=jnp.asarray(False))

    def step(self, fn, y, args, options, state, tags):
        res = lambda u: fn(u, args)[0]
        r, J = state.r, jax.jacfwd(res)(y)
        H = _linalg.gram(J)
        g = J.T @ r
        colsq = jnp.diagonal(H)
        d = jnp.maximum(colsq, 1e-12 * jnp.max(colsq))  # a column the data do not move stays damped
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
        accept = jnp.isfinite(f2) & (pred > 0) & ((rho > MIN_GAIN) | floor)
        lam = jnp.where(accept, state.lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), state.lam * state.nu)
        nu = jnp.where(accept, NU0, 2 * state.nu)
        small = jnp.max(jnp.abs(delta)) <= self.atol + self.rtol * jnp.max(jnp.abs(y))
        # Residuals at rounding level (data on an exact ellipsoid): the gradient test means
        # nothing there, the fit is exact. The scale is the number of residuals behind the
        # compressed ones, or of the residuals themselves.
        exact = f <= options.get("n_residuals", r.size) * (EXACT_ULPS * eps) ** 2
        done = ((small & accept) | floor) & ((pb.cosine(g, colsq, f) <= pb.GTOL) | exact)
        y = jnp.where(accept, y2, y)
        return y, _LMState(r=jnp.where(accept, r2, r), f=jnp.where(accept, f2, f), lam=lam, nu=nu, done=done), None

    def terminate(self, fn, y, args, options, state, tags):
        return state.done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}
