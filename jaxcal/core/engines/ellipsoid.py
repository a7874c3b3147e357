"""`Ellipsoid`: the closed-form algebraic fit (`problem.ellipsoid_vector`), converted
exactly to the nine parameters. One step, no iteration; it minimises an algebraic distance,
not σ, and is the start of the iterative engines."""

from __future__ import annotations

import jax.numpy as jnp

from .. import problem as pb
from .. import status as st
from ._base import AbstractEngine, Solved


class Ellipsoid(AbstractEngine):
    name = "ellipsoid"

    def run(self, y, problem, init, intervals) -> Solved:
        v = pb.ellipsoid_vector(problem)
        ok = jnp.all(jnp.isfinite(v)) & jnp.all(v[3:6] > 0)
        status = st.Status.where(ok, st.Status.converged, st.Status.nonfinite)
        return Solved(v, st.code(status), jnp.asarray(1), jnp.asarray(1))
