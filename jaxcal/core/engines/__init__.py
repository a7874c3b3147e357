"""The calibration engines, and `solve`, the one call that runs any of them.

    from jaxcal.core.engines import LM, ThinShell, Optimistix, solve
    sol = solve(LM(), positions, reference)                       # Solved(vector, status, ...)
    sol = solve(ThinShell(mode="faithful"), positions, reference)
    sol = solve(Optimistix(optx.BFGS(rtol=1e-8, atol=1e-10)), positions, reference)

Each engine is an `eqx.Module` that owns its settings and checks them when it is built
(`_base.AbstractEngine`); every engine consumes the model (`jaxcal.core.model`) and the
problem (`jaxcal.core.problem`), and none re-derives them:

* `LM` — Levenberg–Marquardt (`LevenbergMarquardt`, an optimistix solver written here for
  the batch); `GaussNewton`, `Dogleg`, `BFGS` — optimistix's solvers; `Optimistix(solver)`
  — any optimistix least-squares solver or minimiser you bring. All on the compressed
  problem in normalised parameters, from the ellipsoid fit (or a sphere fit when that has
  the lower σ).
* `ThinShell` — the paper's search (`default` or `faithful` mode), on σ of the full
  residuals.
* `Ellipsoid` — a closed-form algebraic fit.
* `Robust(inner=LM(), loss="cauchy")` — IRLS around an engine on the compressed problem,
  for data with outlier positions (not in the registry: it modifies an engine).

`ENGINES` is the registry: name → default engine. The CLI's `--method` choices, `jaxcal
compare`, the batch's device rule and the tests' tables all come from it, so a new engine
is one module here and one line below.
"""

from __future__ import annotations

from ._base import AbstractEngine as AbstractEngine
from ._base import Solved as Solved
from ._base import solve as solve
from .bfgs import BFGS as BFGS
from .dogleg import Dogleg as Dogleg
from .ellipsoid import Ellipsoid as Ellipsoid
from .gauss_newton import GaussNewton as GaussNewton
from .lm import LM as LM
from .optimistix import Optimistix as Optimistix
from .robust import Robust as Robust
from .thinshell import ThinShell as ThinShell

#: name → default engine.
ENGINES: dict[str, AbstractEngine] = {e.name: e for e in (
    LM(),
    GaussNewton(),
    Dogleg(),
    BFGS(),
    ThinShell(),
    Ellipsoid(),
)}


#: The solver classes jaxcal writes (optimistix/lineax subclasses), loaded on first access so
#: that importing the engines (the CLI's start-up) does not import optimistix.
_SOLVER_CLASSES = {"LevenbergMarquardt": "lm_solver", "NormalCholesky": "normal_cholesky"}


def __getattr__(name):
    if name in _SOLVER_CLASSES:
        import importlib

        return getattr(importlib.import_module(f".{_SOLVER_CLASSES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def get(method) -> AbstractEngine:
    """An engine from a name of `ENGINES` or an engine object (returned as is)."""
    if isinstance(method, AbstractEngine):
        return method
    if isinstance(method, str) and method in ENGINES:
        return ENGINES[method]
    raise ValueError(f"unknown method {method!r}; choose one of {', '.join(ENGINES)}, or pass an engine "
                     "object (jaxcal.engines.Optimistix(solver) wraps any optimistix solver)")
