"""`jaxcal.calibrate`: one call for every method, one result type.

    result = jaxcal.calibrate(positions, reference, method="lm")

`positions` is an (m, 3) array in any units, `reference` the known magnitude |y| in the same
units (1000 for an accelerometer in mg; the local field for a magnetometer). The engines are
in `jaxcal.core.solvers` (pure, jitted); this module validates on the host, calls one of them and
adds σ/RMSE before and after, diagnostics and the Cramér–Rao bound.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ..core import diagnostics as dg
from ..core import model
from ..files.io import calibration_record
from .. import _aot
from ..core.solvers import METHODS, STATUS, Settings, Solved, compress, solve

_REASONS = {
    "converged": "converged",
    "max_steps": "not converged: the step limit was reached",
    "singular": "not converged: a singular linear system (parameters not determined by the data)",
    "diverged": "not converged: the solver diverged",
    "nonfinite": "not converged: non-finite values (NaN or inf) during the solve",
    "other": "not converged",
}
_THINSHELL_REASONS = {
    ("faithful", "converged"): "intervals closed (faithful search: not in general the least-squares optimum)",
    ("faithful", "max_steps"): "not converged: intervals still open after the sweeps",
    ("default", "max_steps"): "not converged: not at a least-squares optimum after the last round (sigma still falling, or the gradient test fails); add rounds",
}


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
            evaluations=self.evaluations, noise_sd=self.noise_sd, noise_sd_source=self.noise_sd_source,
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


def calibrate(positions, reference, *, method: str = "lm", thinshell_mode: str = "default",
              init: model.Params | None = None, intervals: dict | None = None, noise_sd: float | None = None,
              settings: Settings | None = None, warn: bool = True) -> Calibration:
    """Fit the nine-parameter SEM to static positions.

    **Arguments:**
    - `positions`: (m, 3) raw readings, any units; `reference`: |y| in the same units.
    - `method`: one of `lm` (default), `gn`, `dogleg`, `bfgs`, `thinshell`, `ellipsoid`.
    - `thinshell_mode`: `default` (re-opened intervals; reaches the least-squares optimum) or
      `faithful` (the paper's search as printed).
    - `init`: start of the iterative methods (default: the ellipsoid fit).
    - `intervals`: Thin-Shell intervals to override, {`"b_x"`: (lo, hi), ...}, JSON keys
      and units (angles in degrees).
    - `noise_sd`: per-axis reading noise sd of one position (input units) for the CRB;
      default: estimated from the residuals.
    - `settings`: `solvers.Settings` (tolerances, step limit, Thin-Shell schedule).

    **Returns:** a `Calibration`. Data that cannot determine the parameters raise
    `InputError`; an unconverged solve is returned with `converged=False` and a reason (and
    a `RuntimeWarning`).
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    y = dg.check_inputs(positions, reference)
    reference = float(reference)
    settings = settings or Settings()
    settings = dataclasses.replace(settings, thinshell_mode=thinshell_mode)
    lo = hi = None
    if method == "thinshell" and intervals:
        from ..core.thinshell import initial_intervals

        lo, hi = _intervals_from_dict(intervals, *initial_intervals(jnp.asarray(y), reference))
    if noise_sd is not None and not (noise_sd > 0 and math.isfinite(noise_sd)):
        raise ValueError(f"noise_sd must be a positive number, got {noise_sd}")
    init_v = None if init is None else np.asarray(model.to_vector(init))
    out, sm = _fit(y, reference, jnp.nan if noise_sd is None else float(noise_sd), init_v, lo, hi, method, settings)
    v = np.asarray(out.vector)
    status = STATUS[int(out.status)]
    if method == "thinshell":
        reason = _THINSHELL_REASONS.get((thinshell_mode, status), _REASONS[status])
    else:
        reason = _REASONS[status]
    converged = status == "converged"
    noise = float(sm["noise_sd"])
    crb = crb_dict(sm["crb_sd"])
    diagnostics = report(method, reason, converged, v, sm["coverage_before"], sm["coverage_after"],
                         sm["condition_number"], sm["planarity"])
    notes = diagnostics["warnings"]
    if warn:
        for n in notes:
            warnings.warn(n, RuntimeWarning, stacklevel=2)
    f = lambda k: float(sm[k])
    return Calibration(
        params=model.from_vector(v), method=method, converged=converged, reason=reason, iterations=int(out.iterations),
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
           planarity) -> dict:
    """The `diagnostics` object of the calibration JSON, with its `warnings` (weak coverage,
    poor conditioning, not converged), from one fit's numbers (shared with the batch)."""
    finite = bool(np.all(np.isfinite(np.asarray(vector))))
    cond = float(condition_number)
    ok_after, txt_after = dg.coverage_report(coverage_after if finite else coverage_before)
    notes = []
    if not ok_after:
        notes.append(f"weak coverage: fewer than {dg.MIN_PER_QUADRANT} positions in some quadrant per axis "
                     f"({txt_after}); add positions rotated about the axes with few")
    if not cond <= dg.CONDITION_LIMIT:
        notes.append(f"poorly determined: Jacobian condition number {cond:.3g}")
    if not converged:
        notes.append(f"{method}: {reason}")
    return {
        "coverage_before": np.asarray(coverage_before).tolist(),
        "coverage_after": np.asarray(coverage_after).tolist(),
        "coverage_ok": ok_after,
        "min_per_quadrant": dg.MIN_PER_QUADRANT,
        "condition_number": cond if math.isfinite(cond) else None,
        "planarity": float(planarity),
        "warnings": notes,
    }


@functools.lru_cache(maxsize=None)
def _core(method, settings, has_init, has_intervals):
    """solve + summary as one jitted program (one trace, one compile), returning a flat
    tuple of arrays (what `_aot` can export)."""

    def core(y, reference, noise_sd, *extra):
        it = iter(extra)
        i = next(it) if has_init else None
        lo, hi = (next(it), next(it)) if has_intervals else (None, None)
        problem = compress(y, reference)  # shared by the solve and the summary
        out = solve(y, reference, None, i, lo, hi, problem, method=method, settings=settings)
        sm = dg.summary(out.vector, y, reference, None, noise_sd, problem)
        return tuple(out) + tuple(sm[k] for k in dg.SUMMARY_KEYS)

    return jax.jit(core)


def _fit(y, reference, noise_sd, init, lo, hi, method, settings):
    """Run `_core`, through the CLI's export cache (`_aot`) when that is active. Returns
    (Solved, summary dict of numpy arrays)."""
    static = (method, settings, init is not None, lo is not None)
    extra = tuple(a for a in (init, lo, hi) if a is not None)
    args = (jnp.asarray(y), jnp.asarray(reference, dtype=float), jnp.asarray(noise_sd, dtype=float)) + extra
    leaves = [np.asarray(x) for x in _aot.call("calibrate", _core(*static), args, static=static)]
    n = len(Solved._fields)
    return Solved(*leaves[:n]), dict(zip(dg.SUMMARY_KEYS, leaves[n:]))
