"""`NormalCholesky`: the lineax linear solver of the `GaussNewton` and `Dogleg` engines (its
own module so that making an engine does not import lineax; their `solver()` imports it)."""

from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import lineax as lx

from .. import _linalg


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
