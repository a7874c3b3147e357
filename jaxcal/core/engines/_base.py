"""The shape every engine has: an `eqx.Module` that owns its static settings, checks them
when it is built, and answers `run`; and `solve`, the one jitted entry point."""

from __future__ import annotations

import abc
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import problem as pb
from .. import status as st


class Solved(NamedTuple):
    """The result of `solve`, for one unit (a leading unit axis under vmap)."""

    vector: jax.Array  # (9,) model units, see model.to_vector
    status: jax.Array  # int code of `status.Status`
    iterations: jax.Array  # solver steps (Thin-Shell: sweeps)
    evaluations: jax.Array  # σ evaluations (Thin-Shell), residual evaluations otherwise (-1: not counted)


class AbstractEngine(eqx.Module):
    """A calibration engine. Subclasses are frozen dataclasses whose fields are static
    settings (Python numbers and strings, part of the jit cache key), checked in
    `__check_init__` with a message that names the setting, and implement `run`.

    `name` is the method written into the calibration JSON; `uses_lapack` tells the batch
    whether the engine's program calls LAPACK (then it runs on one CPU device, see
    `jaxcal.apps.batch`)."""

    uses_lapack = False

    @property
    def name(self) -> str:
        raise NotImplementedError

    @property
    def label(self) -> str:
        """How the engine is named to a person (its settings that matter)."""
        return self.name

    @abc.abstractmethod
    def run(self, y, problem: pb.Problem, init, intervals) -> Solved:
        """Fit one unit: positions `y` (m, 3) (masked rows hold finite stand-ins or are
        ignored through `problem.mask`), its compressed `problem`, an optional start `init`
        (9,) and optional Thin-Shell `intervals` (lo, hi). Pure JAX; returns `Solved`."""

    def reason(self, status) -> str:
        """What a status (item or code) means for this engine, in words."""
        return st.message(status)


def _check_engine(engine) -> AbstractEngine:
    if isinstance(engine, str):
        from . import get

        return get(engine)
    if not isinstance(engine, AbstractEngine):
        from . import ENGINES

        raise TypeError(f"expected an engine (jaxcal.engines.LM(), ..., or Optimistix(solver)) or one of "
                        f"{', '.join(ENGINES)}; got {type(engine).__name__}")
    return engine


@eqx.filter_jit
def _solve(engine, y, reference, mask, init, problem, intervals) -> Solved:
    y = jnp.asarray(y, dtype=float)
    reference = jnp.asarray(reference, dtype=float)
    mask = pb.mask_or_ones(y, mask)
    if problem is None:  # (unused by faithful Thin-Shell: jit drops it there)
        problem = pb.compress(y, reference, mask)
    if init is not None:
        init = jnp.asarray(init, dtype=float)
    return engine.run(y, problem, init, intervals)


def solve(engine, positions, reference, *, mask=None, init=None, problem=None, intervals=None) -> Solved:
    """Fit one unit with `engine` (an engine object, or a name of `jaxcal.engines.ENGINES`):
    positions (m, 3), `reference` |y|, optional `mask` (m,) of valid rows (masked rows may
    hold NaN), optional start `init` (9,) for the iterative engines, optional `problem`
    (`problem.compress(positions, reference, mask)`, if the caller has it), optional
    Thin-Shell `intervals` (lo, hi), each (9,) in model units. Pure and jitted; vmap it over
    units. Data are assumed checked (`jaxcal.calibrate` checks them)."""
    engine = _check_engine(engine)
    return _solve(engine, positions, reference, mask, init, problem, intervals)
