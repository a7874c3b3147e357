"""`jaxcal.calibrate`: one call for every method, one result type.

    result = jaxcal.calibrate(positions, reference, method="lm")

`positions` is an (m, 3) array in any units, `reference` the known magnitude |y| in the same
units (1000 for an accelerometer in mg; the local field for a magnetometer). `method` is a
name of the registry (`jaxcal.core.engines.ENGINES`) or an engine object
(`jaxcal.engines.ThinShell(mode="faithful")`, `Optimistix(optx.BFGS(...))`). This module
checks the input once on the host (`jaxcal.apps.checks`), runs the engine and the summary
as one jitted program, and adds σ/RMSE before and after, diagnostics and the Cramér–Rao
bound.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .. import _aot
from ..core import diagnostics as dg
from ..core import engines, model
from ..core import problem as pb
from ..core import status as st
from ..core.engines import Solved, ThinShell
from ..files.io import calibration_record
from . import checks


@dataclasses.dataclass(frozen=True)
class Calibration:
    """The result of `calibrate`. σ in (units)², RMSE in units, `crb_sd` keyed as `params`
    (angles in degrees); `residuals` are |ŷ_i|² − |y|² per position after the fit."""

    params: model.Params
    method: str
    converged: bool
    reason: str
    iterations: int
    evaluations: int | None
    sigma_before: float
    sigma_after: float
    rmse_before: float
    rmse_after: float
    residuals: np.ndarray
    reference: float
    n_positions: int
    noise_sd: float
    noise_sd_source: str
    crb_sd: dict
    diagnostics: dict

    def to_json(self, *, sensor=None, units=None, **extra) -> dict:
        """The calibration JSON: the shared-model contract plus `diagnostics`, `crb_sd`, and
        the solve's `reason`, `evaluations`, `noise_sd`."""
        return calibration_record(
            sensor=sensor, units=units, reference=self.reference, method=self.method,
            params=model.to_dict(self.params), sigma_before=self.sigma_before, sigma_after=self.sigma_after,
            rmse_before=self.rmse_before, rmse_after=self.rmse_after, converged=self.converged,
            iterations=self.iterations, n_positions=self.n_positions, reason=self.reason,
            evaluations=self.evaluations, noise_sd=self.noise_sd if math.isfinite(self.noise_sd) else None,
            noise_sd_source=self.noise_sd_source,
            diagnostics=self.diagnostics, crb_sd=self.crb_sd, **extra,
        )


def _intervals_from_dict(intervals, lo, hi):
    """Override Thin-Shell intervals: {key: (lo, hi)} with JSON keys (angles in degrees)."""
    lo, hi = np.array(lo), np.array(hi)
    for key, (a, b) in intervals.items():
        if key not in model.PARAM_KEYS:
            raise ValueError(f"unknown parameter {key!r} in intervals; use {', '.join(model.PARAM_KEYS)}")
        if not a < b:
            raise ValueError(f"interval for {key} must have lo < hi, got ({a}, {b})")
        i = model.PARAM_KEYS.index(key)
        scale = math.pi / 180 if i < 3 else 1.0
        lo[i], hi[i] = a * scale, b * scale
    return jnp.asarray(lo), jnp.asarray(hi)


def calibrate(positions, reference, *, method="lm", init: model.Params | None = None,
              intervals: dict | None = None, noise_sd: float | None = None, warn: bool = True) -> Calibration:
    """Fit the nine-parameter SEM to static positions.

    **Arguments:**
    - `positions`: (m, 3) raw readings, any units; `reference`: |y| in the same units.
    - `method`: a name of `jaxcal.core.engines.ENGINES` (`lm`, the default, `gn`, `dogleg`,
      `bfgs`, `thinshell`, `ellipsoid`) or an engine object, which owns its settings
      (`ThinShell(mode="faithful")`, `LM(max_steps=50)`, `Optimistix(any optimistix solver)`).
    - `init`: start of the iterative engines (default: the ellipsoid fit).
    - `intervals`: Thin-Shell intervals to override, {`"b_x"`: (lo, hi), ...}, JSON keys
      and units (angles in degrees).
    - `noise_sd`: per-axis reading noise sd of one position (input units) for the CRB;
      default: estimated from the residuals.

    **Returns:** a `Calibration`. Data that cannot determine the parameters raise
    `InputError`; an unconverged solve is returned with `converged=False` and a reason (and
    a `RuntimeWarning`).
    """
    engine = engines.get(method)
    y = checks.check_inputs(positions, reference)
    reference = float(reference)
    lo = hi = None
    if intervals:
        if not isinstance(engine, ThinShell):
            raise ValueError(f"intervals are Thin-Shell's; {engine.label} takes none (use method='thinshell')")
        from ..core.engines.thinshell import initial_intervals

        lo, hi = _intervals_from_dict(intervals, *initial_intervals(jnp.asarray(y), reference))
    noise_sd = checks.check_noise_sd(noise_sd)
    init_v = None if init is None else np.asarray(model.to_vector(init))
    return fit_checked(y, reference, engine, noise_sd=noise_sd, init=init_v, intervals=(lo, hi), warn=warn)


def fit_checked(y, reference: float, engine, *, noise_sd=None, init=None, intervals=(None, None),
                warn: bool = True) -> Calibration:
    """`calibrate` on input already checked by the caller (`checks.check_inputs`, a float
    reference, `checks.check_noise_sd`): the posterior calls this, so that one call checks once."""
    lo, hi = intervals
    out, sm = _fit(y, reference, jnp.nan if noise_sd is None else float(noise_sd), init, lo, hi, engine)
    v = np.asarray(out.vector)
    reason = engine.reason(out.status)
    converged = st.name(out.status) == "converged"
    noise = float(sm["noise_sd"])
    crb = crb_dict(sm["crb_sd"])
    diagnostics = report(engine.label, reason, converged, v, sm["coverage_before"], sm["coverage_after"],
                         sm["condition_number"], sm["planarity"], n_positions=len(y), noise_given=noise_sd is not None)
    notes = diagnostics["warnings"]
    if warn:
        for n in notes:
            warnings.warn(n, RuntimeWarning, stacklevel=3)
    f = lambda k: float(sm[k])
    return Calibration(
        params=model.from_vector(v), method=engine.name, converged=converged, reason=reason, iterations=int(out.iterations),
        evaluations=None if int(out.evaluations) < 0 else int(out.evaluations),
        sigma_before=f("sigma_before"), sigma_after=f("sigma_after"),
        rmse_before=f("rmse_before"), rmse_after=f("rmse_after"),
        residuals=sm["residuals"], reference=reference, n_positions=len(y), noise_sd=noise,
        noise_sd_source="given" if noise_sd is not None else "residuals",
        crb_sd=crb, diagnostics=diagnostics,
    )



def crb_dict(sd) -> dict:
    """CRB sd (9,) in model units → the JSON keys (degrees), None where not finite."""
    return {k: (x if math.isfinite(x) else None) for k, x in dg.sd_to_dict(sd).items()}


def report(method, reason, converged, vector, coverage_before, coverage_after, condition_number,
           planarity, *, n_positions: int, noise_given: bool) -> dict:
    """The `diagnostics` object of the calibration JSON, with its `warnings` (weak coverage,
    poor conditioning, not converged, no residual degrees of freedom), from one fit's numbers
    (shared with the batch)."""
    finite = bool(np.all(np.isfinite(np.asarray(vector))))
    cond = float(condition_number)
    ok_after, txt_after = checks.coverage_report(coverage_after if finite else coverage_before)
    notes = []
    if not ok_after:
        notes.append(f"weak coverage: fewer than {dg.MIN_PER_QUADRANT} positions in some quadrant per axis "
                     f"({txt_after}); add positions rotated about the axes with few")
    if not cond <= dg.CONDITION_LIMIT:
        notes.append(f"poorly determined: Jacobian condition number {cond:.3g}")
    if not converged:
        notes.append(f"{method}: {reason}")
    dof = n_positions - model.N_PARAMS
    if dof <= 0:
        notes.append(f"{n_positions} positions leave no residual degrees of freedom: the nine parameters fit them "
                     "exactly whatever the noise, so sigma after says nothing about the calibration"
                     + ("" if noise_given else ", and the noise sd and the Cramer-Rao bound cannot be estimated "
                        "(crb_sd is null; give noise_sd / --noise-sd)")
                     + "; add positions (the paper uses 21 to 36)")
    return {
        "coverage_before": np.asarray(coverage_before).tolist(),
        "coverage_after": np.asarray(coverage_after).tolist(),
        "coverage_ok": ok_after,
        "min_per_quadrant": dg.MIN_PER_QUADRANT,
        "condition_number": cond if math.isfinite(cond) else None,
        "planarity": float(planarity),
        "residual_dof": int(dof),
        "warnings": notes,
    }


@functools.lru_cache(maxsize=None)
def _core(engine, has_init, has_intervals):
    """solve + summary as one jitted program (one trace, one compile), returning a flat
    tuple of arrays (what `_aot` can export)."""

    def core(y, reference, noise_sd, *extra):
        it = iter(extra)
        i = next(it) if has_init else None
        lo, hi = (next(it), next(it)) if has_intervals else (None, None)
        problem = pb.compress(y, reference)  # shared by the solve and the summary
        out = engines.solve(engine, y, reference, init=i, problem=problem,
                            intervals=None if lo is None else (lo, hi))
        sm = dg.summary(out.vector, y, reference, None, noise_sd, problem)
        return tuple(out) + tuple(sm[k] for k in dg.SUMMARY_KEYS)

    return jax.jit(core)


def _fit(y, reference, noise_sd, init, lo, hi, engine):
    """Run `_core`, through the CLI's export cache (`_aot`) when that is active. Returns
    (Solved, summary dict of numpy arrays)."""
    static = (engine, init is not None, lo is not None)
    extra = tuple(a for a in (init, lo, hi) if a is not None)
    args = (jnp.asarray(y), jnp.asarray(reference, dtype=float), jnp.asarray(noise_sd, dtype=float)) + extra
    leaves = [np.asarray(x) for x in _aot.call("calibrate", _core(*static), args, static=static)]
    n = len(Solved._fields)
    return Solved(*leaves[:n]), dict(zip(dg.SUMMARY_KEYS, leaves[n:]))
