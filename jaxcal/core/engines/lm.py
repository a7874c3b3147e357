"""`LM`: Levenberg–Marquardt, the default engine. Its solver, `LevenbergMarquardt` (an
optimistix solver written for the batch: its damping rule and stopping tests), is in
`lm_solver`."""

from __future__ import annotations

import jax.numpy as jnp

from ._base import Solved
from .optimistix import _Builtin, least_squares


class LM(_Builtin):
    """Levenberg–Marquardt (`LevenbergMarquardt`) from the ellipsoid or sphere start. It
    applies MINPACK's gradient test at every step, so no test is needed after the solve."""

    name = "lm"

    def solver(self):
        from .lm_solver import LevenbergMarquardt

        return LevenbergMarquardt(rtol=self.rtol, atol=self.atol)

    def run(self, y, problem, init, intervals) -> Solved:
        return least_squares(self.solver(), y, problem, init, max_steps=self.max_steps,
                             options={"n_residuals": jnp.sum(problem.mask)}, gradient_test=False)
