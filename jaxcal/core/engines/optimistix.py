"""Any optimistix solver as a jaxcal engine: `Optimistix(optx.IndirectLevenbergMarquardt(
rtol=1e-8, atol=1e-10))`, `Optimistix(optx.BFGS(...))`, `Optimistix(optx.NelderMead(...))`,
an `optx.OptaxMinimiser`. Least-squares solvers and minimisers both go through
`optx.least_squares` (which minimises ½ Σ r² with a minimiser), on the compressed problem in
normalised parameters (`jaxcal.core.problem`), from the default start.

The built-in `GaussNewton`, `Dogleg` and `BFGS` engines are this engine with a fixed solver
(and `NormalCholesky`, a LAPACK-free linear solve, where the solver takes one).

optimistix is imported where a solve is traced or a solver checked, not when this module
is: making an engine (the registry, the CLI's start-up) does not load it."""

from __future__ import annotations

import jax.numpy as jnp

from .. import problem as pb
from .. import status as st
from ._base import AbstractEngine, Solved


def least_squares(solver, y, problem: pb.Problem, init, *, max_steps: int, options=None,
                  gradient_test: bool = True) -> Solved:
    """Run an optimistix least-squares solver or minimiser on the compressed problem.

    optimistix's trust regions can go on rejecting steps at the optimum once rounding makes
    every step look uphill, and then report the step limit from the right answer; with
    `gradient_test`, MINPACK's gradient test (`problem.GTOL`) settles it: at a least-squares
    optimum the residual is orthogonal to every Jacobian column. A "successful" solve that
    ended on non-finite numbers is not a calibration."""
    import optimistix as optx

    v0 = pb.initial_vector(y, problem.reference, problem.mask, problem) if init is None else init
    u0 = pb.normalise(v0, problem.reference)
    sol = optx.least_squares(pb.compressed_residuals, solver, u0, problem, max_steps=max_steps, throw=False,
                             options=options)
    v = pb.denormalise(sol.value, problem.reference)
    status = st.from_optimistix(sol.result)
    if gradient_test:
        at_optimum = pb.gradient_cosine(sol.value, problem) <= pb.GTOL
        status = st.Status.where((status == st.Status.max_steps) & at_optimum, st.Status.converged, status)
    status = st.Status.where(jnp.all(jnp.isfinite(v)) | (status != st.Status.converged), status, st.Status.nonfinite)
    return Solved(v, st.code(status), sol.stats["num_steps"], jnp.asarray(-1))


class Optimistix(AbstractEngine):
    """Any optimistix least-squares solver or minimiser instance, with a step limit."""

    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser
    max_steps: int = 256
    # An unknown solver may call LAPACK (lineax's LU or QR): run it on one CPU device.
    uses_lapack = True

    def __check_init__(self):
        import optimistix as optx

        if not isinstance(self.solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
            raise ValueError(f"Optimistix(solver): solver must be an optimistix least-squares solver or minimiser "
                             f"instance (e.g. optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10)), got "
                             f"{type(self.solver).__name__}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise ValueError(f"max_steps must be a positive integer, got {self.max_steps!r}")

    @property
    def name(self) -> str:
        return f"optimistix.{type(self.solver).__name__}"

    def run(self, y, problem, init, intervals) -> Solved:
        return least_squares(self.solver, y, problem, init, max_steps=self.max_steps)


class _Builtin(AbstractEngine):
    """A built-in engine that is one optimistix solver with jaxcal's tolerances."""

    rtol: float = 1e-8
    atol: float = 1e-10
    max_steps: int = 256

    def __check_init__(self):
        for k in ("rtol", "atol"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"{type(self).__name__}: {k} must be a non-negative number, got {v!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise ValueError(f"{type(self).__name__}: max_steps must be a positive integer, got {self.max_steps!r}")

    def solver(self):
        raise NotImplementedError

    def run(self, y, problem, init, intervals) -> Solved:
        return least_squares(self.solver(), y, problem, init, max_steps=self.max_steps)
