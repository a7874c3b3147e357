"""`fit`: one unit's calibration as a traced function that jit, vmap and grad see through.

    sol = jaxcal.fit(positions, reference)                 # Solved(vector, status, ...)
    dsf = jax.jacrev(lambda y: jaxcal.fit(y, 1000.0).vector[3:6])(positions)

The value is `engines.solve`'s. The derivative is not the derivative of the solver's
iterations: it is the implicit-function derivative of the least-squares optimum. At the
optimum u*(y) of F(u, y) = ½ Σ rᵢ(u, y)² (normalised parameters u, scaled residuals; the
criterion every iterative engine minimises, `problem.scaled_residuals`), ∇ᵤF = 0, so

    du* = −H⁻¹ (∂∇ᵤF/∂y · dy + ∂∇ᵤF/∂|y| · d|y|),     H = ∇²ᵤF (the exact Hessian),

which is what a differentiable calibration needs (the sensitivity of the parameters to each
reading) and does not depend on how the solver got there. Rules:

* an engine that does not end at an optimum cannot have that derivative: the faithful
  Thin-Shell search (its intervals close where they close) and `Robust` (IRLS whose weights
  and rejections jump with the data; the optimum of a different criterion) raise at trace
  time;
* a solve that did not converge has no optimum to differentiate at: its derivative is NaN
  (never an optimum-style derivative at a point that is not an optimum);
* the closed-form `Ellipsoid` is an ordinary function of the data and is differentiated
  straight through;
* masked rows may hold NaN (padding): they are replaced before any arithmetic, so reverse
  mode stays finite.

Forward and reverse mode both work (`jax.custom_jvp`: the tangent rule is linear, so JAX
transposes it for `grad`/`jacrev`), and so do higher derivatives (`jax.hessian`, a gradient
of a sensitivity): the rule takes the optimum from `fit`'s own traced solve, so the next
derivative sees u* move with y through the same rule.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg
from . import problem as pb
from . import status as st
from .engines import AbstractEngine, Ellipsoid, Robust, Solved, ThinShell, get, solve


def _objective(u, y, reference, mask):
    r = pb.scaled_residuals(u, (y, reference, mask))
    return 0.5 * jnp.sum(r * r)


def _gradient(u, y, reference, mask):
    return jax.grad(_objective)(u, y, reference, mask)


def _check(engine) -> AbstractEngine:
    engine = get(engine)
    if isinstance(engine, ThinShell) and engine.mode == "faithful":
        raise ValueError("the faithful Thin-Shell search stops where its intervals close, not at a least-squares "
                         "optimum: it has no derivative to give. Use ThinShell() (default mode) or LM() with fit")
    if isinstance(engine, Robust):
        raise TypeError("a Robust fit is not the least-squares optimum (it re-weights and rejects positions by "
                         "thresholds on the data): fit has no derivative to give for it. Fit its inner engine on the "
                         "positions it kept (mask=...) to differentiate that fit")
    return engine


def fit(positions, reference, engine="lm", *, mask=None) -> Solved:
    """Fit one unit with `engine` (a name or an engine object), as a traced function.

    **Arguments:** `positions` (m, 3), `reference` |y| (may be traced too), `engine`, and an
    optional `mask` (m,) of valid rows (masked rows may hold NaN).

    **Returns:** `Solved(vector, status, iterations, evaluations)`, `vector` (9,) in model
    units. Its derivative with respect to the positions and the reference is the
    implicit-function derivative at the optimum (module docstring); NaN when the solve did
    not converge. Data are assumed checked (`jaxcal.calibrate` is the checked host call)."""
    engine = _check(engine)
    y = jnp.asarray(positions, dtype=float)
    reference = jnp.asarray(reference, dtype=float)
    mask = pb.mask_or_ones(y, mask)
    y = jnp.where(mask[:, None], y, 0.0)  # NaN padding never enters a derivative
    if isinstance(engine, Ellipsoid):
        return solve(engine, y, reference, mask=mask)
    return _implicit(engine, y, reference, mask)


def _implicit(engine, y, reference, mask) -> Solved:
    @jax.custom_jvp
    def optimum(y, reference, mask):
        return solve(engine, y, reference, mask=mask)

    @optimum.defjvp
    def _jvp(primals, tangents):
        y, reference, mask = primals
        dy, dref, _ = tangents  # the mask's tangent is float0
        # The optimum through `optimum` itself, not a bare solve: differentiated again (a
        # Hessian, a gradient of a sensitivity), u*(y) moves with y and this rule gives
        # that motion too; a bare solve here would be a constant to the next derivative,
        # and every second derivative wrong.
        sol = optimum(y, reference, mask)
        u = pb.normalise(sol.vector, reference)
        # ∂∇ᵤF/∂(y, |y|) · (dy, d|y|), and H = ∂∇ᵤF/∂u, both at the optimum.
        _, dg = jax.jvp(lambda yy, rr: _gradient(u, yy, rr, mask), (y, reference), (dy, dref))
        H = jax.hessian(_objective)(u, y, reference, mask)
        du = -_linalg.spd_solve(H, dg)
        ok = sol.status == st.code(st.Status.converged)
        # v = u · scale(|y|): the biases' scale moves with the reference too.
        dv = pb.denormalise(du, reference) + u * jax.jvp(pb.param_scale, (reference,), (dref,))[1]
        # NaN as a factor, not a constant: a tangent rule must stay linear, or reverse mode
        # (its transpose) would drop the NaN and give 0.
        counts = [np.zeros(jnp.shape(x), dtype=jax.dtypes.float0) for x in sol[1:]]
        return sol, Solved(dv * jnp.where(ok, 1.0, jnp.nan), *counts)

    return optimum(y, reference, mask)
