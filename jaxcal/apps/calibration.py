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
from ..core.engines import robust as _robust
from ..errors import InputError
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
    #: None: the readings are in the reference's units; 'counts': in other units, which
    #: the scale factors convert (sf in reference units per input unit, bias in input units).
    input_units: str | None = None
    #: The prior of a MAP fit ('datasheet'), None for the least-squares fit.
    prior: str | None = None

    def to_json(self, *, sensor=None, units=None, **extra) -> dict:
        """The calibration JSON: the shared-model contract plus `diagnostics`, `crb_sd`, and
        the solve's `reason`, `evaluations`, `noise_sd`; with `input_units` (counts) and
        `prior` (a MAP fit) when set. `units` are the calibrated output's (the reference's)."""
        if self.input_units is not None:
            extra = {"input_units": self.input_units, **extra}
        if self.prior is not None:
            extra = {"prior": self.prior, "estimate": "map", **extra}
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
              intervals: dict | None = None, noise_sd: float | None = None, warn: bool = True,
              input_units: str | None = None, prior=None, sensor: str | None = None,
              robust: str | None = None, position_sd: float | None = None, rows: int | None = None) -> Calibration:
    """Fit the nine-parameter SEM to static positions.

    **Arguments:**
    - `positions`: (m, 3) raw readings; `reference`: |y| in the same units (or, with
      `input_units`, in the physical units the calibration should give).
    - `method`: a name of `jaxcal.core.engines.ENGINES` (`lm`, the default, `gn`, `dogleg`,
      `bfgs`, `thinshell`, `ellipsoid`) or an engine object, which owns its settings
      (`ThinShell(mode="faithful")`, `LM(max_steps=50)`, `Optimistix(any optimistix solver)`).
    - `init`: start of the iterative engines (default: the ellipsoid fit).
    - `intervals`: Thin-Shell intervals to override, {`"b_x"`: (lo, hi), ...}, JSON keys
      and units (angles in degrees).
    - `noise_sd`: per-axis reading noise sd of one position (input units) for the CRB;
      default: estimated from the residuals.
    - `input_units`: `"counts"` for readings in other units than the reference (raw ADC
      counts, or any unit): the scale factors are free and carry the conversion (reference
      units per input unit), the biases are in input units, and `apply` gives the
      reference's units. Without it a reference far from the data's fitted radius is refused.
    - `prior`: `"datasheet"` (with `sensor` 'acc' or 'mag', data in mg / mG) or a
      `jaxcal.apps.posterior.Prior`: where the data do not determine a parameter, fit the
      MAP estimate under that prior instead of refusing, and mark the prior-dominated
      parameters in `diagnostics["prior_dominated"]`.

    - `robust`: `"huber"` or `"cauchy"`: an IRLS fit around `method`
      (`jaxcal.core.engines.Robust`) that outlier positions do not pull; on clean data it is
      the plain fit (in 99.0–99.7 % of clean 21-position units when the noise is estimated; with
      `noise_sd` given, its outlier test has a normal tail: 300 of 300 on
      benchmarks/robust.py). Outliers are listed in `diagnostics["outliers"]` either way.
    - `position_sd`: per-axis sd of one position's mean as measured from the samples within
      it (`jaxcal.files.io.Positions.mean_sd`, which the CLI passes): when `noise_sd` is not
      given, the floor under the robust fit's outlier test as a given `noise_sd` is, so that
      a clean position is judged with a normal tail; it does not enter the noise estimate or
      the CRB (white noise within a position understates the scatter of position means).
    - `rows`: compile the fit for at least this many positions (padded and masked, as above
      `EXACT_ROWS`), so that calls with different counts share one program (the
      segmentation's multiplier search calibrates a different count per multiplier).

    **Returns:** a `Calibration`. Data that cannot determine the parameters raise
    `InputError` (the message says which and what motion to add); an unconverged solve is
    returned with `converged=False` and a reason (and a `RuntimeWarning`).
    """
    checks.host_only("jaxcal.calibrate", "jaxcal.fit(positions, reference, engine)", positions, reference, noise_sd)
    engine = engines.get(method)
    if robust is not None:
        if robust not in _robust.LOSSES:
            raise InputError(f"robust must be one of {', '.join(_robust.LOSSES)}, got {robust!r}")
        try:
            engine = engines.Robust(inner=engine, loss=robust)
        except ValueError as e:
            raise InputError(str(e)) from None
    input_units = checks.check_input_units(input_units)
    y = checks.check_inputs(positions, reference, input_units=input_units)
    reference = float(reference)
    noise_sd = checks.check_noise_sd(noise_sd)
    position_sd = checks.check_noise_sd(position_sd, "position_sd")
    init_v = None if init is None else np.asarray(model.to_vector(init), dtype=float)
    k = 1.0
    if input_units is not None:
        # Counts: the data are scaled by one number k to the reference's radius, fitted as
        # data in the reference's units, and the parameters scaled back (sf·k, b/k): the
        # solver's normalisation (bias / |y|) and tolerances then hold as for mg data.
        if prior is not None:
            raise InputError("a prior (the data sheet's, in mg / mG) needs readings in the reference's units; "
                             "drop input_units or the prior")
        k = reference / float(checks.sphere_fits(y)[1])
        y = y * k
        noise_sd = None if noise_sd is None else noise_sd * k
        position_sd = None if position_sd is None else position_sd * k
        if init_v is not None:
            init_v = init_v * _count_scale(k) ** -1
    lo = hi = None
    if intervals:
        if not isinstance(engine, ThinShell):
            raise ValueError(f"intervals are Thin-Shell's; {engine.label} takes none (use method='thinshell')")
        from ..core.engines.thinshell import initial_intervals

        lo, hi = _intervals_from_dict(intervals, *initial_intervals(jnp.asarray(y), reference))
        if k != 1.0:
            lo, hi = (jnp.asarray(_intervals_scaled(x, k)) for x in (lo, hi))
    prior = _resolve_prior(prior, sensor, reference)
    cal = fit_checked(y, reference, engine, noise_sd=noise_sd, init=init_v, intervals=(lo, hi), warn=warn,
                      prior=prior, rows=rows, prior_possible=input_units is None, position_sd=position_sd)
    return cal if input_units is None else _to_input_units(cal, k, input_units)


def _count_scale(k):
    """Multiply a vector fitted to data scaled by k to get the vector of the unscaled data."""
    return np.array([1.0] * 3 + [k] * 3 + [1.0 / k] * 3)


def _intervals_scaled(x, k):
    """Thin-Shell interval ends given for the unscaled (count) data → the scaled data's."""
    return np.asarray(x, dtype=float) / _count_scale(k)


def _to_input_units(cal: Calibration, k: float, input_units: str) -> Calibration:
    """A calibration of data scaled by k → the calibration of the data as given."""
    v = np.asarray(model.to_vector(cal.params)) * _count_scale(k)
    crb = {key: (None if x is None else x * f) for (key, x), f in zip(cal.crb_sd.items(), _count_scale(k))}
    diagnostics = {**cal.diagnostics, "input_scale": k}
    if "position_sd" in diagnostics:  # in the readings' units, as noise_sd (and as the batch's)
        diagnostics["position_sd"] = diagnostics["position_sd"] / k
    return dataclasses.replace(cal, params=model.from_vector(v), noise_sd=cal.noise_sd / k, crb_sd=crb,
                               input_units=input_units, diagnostics=diagnostics)


def _resolve_prior(prior, sensor, reference):
    """None, or (name, `Prior`) from 'datasheet' + sensor or a `Prior`."""
    if prior is None:
        return None
    from .posterior.prior import Prior

    if isinstance(prior, Prior):
        return ("custom", prior)
    if prior == "datasheet":
        if sensor not in ("acc", "mag"):
            raise InputError("the data-sheet prior needs the sensor (sensor='acc' or 'mag', --sensor acc|mag): "
                             "its tolerances are the ADIS16405's accelerometer's or magnetometer's, in mg / mG")
        return ("datasheet", Prior.datasheet(sensor, reference))
    raise InputError(f"prior must be 'datasheet' or a jaxcal.apps.posterior.Prior, got {prior!r}")


def fit_checked(y, reference: float, engine, *, noise_sd=None, init=None, intervals=(None, None),
                warn: bool = True, prior=None, refuse: bool = True, rows: int | None = None,
                prior_possible: bool = True, position_sd: float | None = None) -> Calibration:
    """`calibrate` on input already checked by the caller (`checks.check_inputs`, a float
    reference, `checks.check_noise_sd`): the posterior calls this, so that one call checks once.
    Refuses (`InputError`) data that do not determine the parameters (`checks.check_identifiable`)
    unless `prior` = (name, `Prior`) is given: then the MAP estimate (`prior_fit`); the refusal
    suggests the prior unless not `prior_possible` (readings in counts: the data sheet's
    tolerances are in mg / mG). `position_sd` (checked): the robust outlier test's floor
    when `noise_sd` is not given (`calibrate`)."""
    lo, hi = intervals
    nan = lambda x: jnp.nan if x is None else float(x)
    out, sm, rel_before, rel_after, z = _fit(y, reference, nan(noise_sd), init, lo, hi, engine, rows,
                                             nan(position_sd))
    v = np.asarray(out.vector)
    centre, radius = checks.sphere_fits(y)
    ident = checks.identifiability_report(rel_before, rel_after)
    prior_name = None
    extra = {"identifiability": ident, "outliers": outlier_list(z, y, reference, v)}
    if prior is not None and (ident["not_determined"] or checks.implausible(v, centre, radius)):
        from . import prior_fit

        prior_name, pr = prior
        out, sm, dominated = prior_fit.fit_map(y, reference, pr, noise_sd, sm)
        v = np.asarray(out.vector)
        engine = prior_fit.MAP_ENGINE
        extra["prior_dominated"] = dominated
        wrong = checks.implausible(v, centre, radius)
        if wrong:
            raise InputError(f"even with the {prior_name} prior the fit ends at {'; '.join(wrong)}: no calibration "
                             f"from these data. {checks._motion_hint(ident['not_determined'] or ['sf_z']).capitalize()}")
    elif refuse:  # (the posterior refuses by its own density's mode, with its own cause: issue 18)
        checks.check_identifiable(ident, v, centre, radius, hint_prior=prior_possible)
    reason = engine.reason(out.status)
    converged = st.name(out.status) == "converged"
    noise = float(sm["noise_sd"])
    crb = crb_dict(sm["crb_sd"])
    diagnostics = report(engine.label, reason, converged, v, sm["coverage_before"], sm["coverage_after"],
                         sm["condition_number"], sm["planarity"], n_positions=len(y), noise_given=noise_sd is not None,
                         **extra)
    if position_sd is not None and isinstance(engine, _robust.Robust):
        diagnostics["position_sd"] = position_sd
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
        crb_sd=crb, diagnostics=diagnostics, prior=prior_name,
    )



#: A position whose residual is more than this many noise sds (the given noise sd, else the
#: robust one, `engines.robust.standardised_residuals`) from zero is listed as an outlier.
OUTLIER_K = 4.0
OUTLIER_NOTE = ("outliers are positions whose calibrated norm is off by more than "
                f"{OUTLIER_K:g} noise sd; motion within a position cannot be seen in averaged positions "
                "(check the per-sample spread of each position in the recording)")


def outlier_list(z, y, reference, vector) -> list[dict]:
    """[{"position": i, "z": ..., "reason": ...}] for |zᵢ| > `OUTLIER_K` (none when the fit
    is not finite)."""
    z = np.asarray(z, dtype=float)
    if not np.all(np.isfinite(np.asarray(vector))) or not np.all(np.isfinite(z)):
        return []
    out = []
    idx = np.flatnonzero(np.abs(z) > OUTLIER_K)
    if idx.size:
        norms = np.linalg.norm(np.asarray(model.apply(model.from_vector(jnp.asarray(vector)), jnp.asarray(y[idx]))), axis=1)
        for i, nrm in zip(idx, norms):
            out.append({"position": int(i), "z": float(z[i]),
                        "reason": f"norm {nrm:.6g} against {reference:.6g}: off by {abs(z[i]):.1f} noise sd"})
    return out


def crb_dict(sd) -> dict:
    """CRB sd (9,) in model units → the JSON keys (degrees), None where not finite."""
    return {k: (x if math.isfinite(x) else None) for k, x in dg.sd_to_dict(sd).items()}


def report(method, reason, converged, vector, coverage_before, coverage_after, condition_number,
           planarity, identifiability=None, prior_dominated=None, outliers=None, *, n_positions: int,
           noise_given: bool) -> dict:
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
    if identifiability and identifiability["weak"]:
        notes.append(f"weakly determined: {', '.join(identifiability['weak'])} (Cramér–Rao sd above its plausible "
                     "range); " + checks._motion_hint(identifiability["weak"]))
    if prior_dominated:
        notes.append(f"prior-dominated (MAP with the prior): {', '.join(prior_dominated)}; the data do not "
                     "determine these, the prior does")
    if outliers:
        notes.append(f"{len(outliers)} outlier position(s): " + "; ".join(f"{o['position']} ({o['reason']})"
                                                                        for o in outliers[:5])
                     + ("; ..." if len(outliers) > 5 else "")
                     + ("" if "robust" in method else " — consider robust='cauchy' (--robust cauchy)"))
    extra = {} if identifiability is None else {"identifiability": identifiability}
    if outliers is not None:
        extra["outliers"] = outliers
        extra["outlier_note"] = OUTLIER_NOTE
    if prior_dominated is not None:
        extra["prior_dominated"] = list(prior_dominated)
    return {
        "coverage_before": np.asarray(coverage_before).tolist(),
        "coverage_after": np.asarray(coverage_after).tolist(),
        "coverage_ok": ok_after,
        "min_per_quadrant": dg.MIN_PER_QUADRANT,
        "condition_number": cond if math.isfinite(cond) else None,
        "planarity": float(planarity),
        "residual_dof": int(dof),
        "warnings": notes,
        **extra,
    }


#: Row counts up to this are compiled as they are (the paper's 21–36 positions: exactly the
#: program they always had); above it the rows are padded, masked, to the next power of two,
#: so that files of different lengths share a compiled program (and the persistent and
#: export caches hit): a 12 000- and a 16 000-row log both run the 16 384-row program.
EXACT_ROWS = 64
#: Traces of `_core` (each is one compilation): the bucketing test counts them.
TRACES = [0]


def bucket_rows(m: int) -> int:
    """The row count `_core` is compiled for: m itself up to `EXACT_ROWS`, else the next
    power of two."""
    return m if m <= EXACT_ROWS else 1 << (m - 1).bit_length()


@functools.lru_cache(maxsize=None)
def _core(engine, has_init, has_intervals):
    """solve + summary as one jitted program (one trace, one compile), returning a flat
    tuple of arrays (what `_aot` can export). `mask` marks the real rows (the others pad
    to a bucket, `bucket_rows`)."""

    def core(y, mask, reference, noise_sd, position_sd, *extra):
        TRACES[0] += 1
        it = iter(extra)
        i = next(it) if has_init else None
        lo, hi = (next(it), next(it)) if has_intervals else (None, None)
        problem = pb.compress(y, reference, mask)  # shared by the solve and the summary
        out, sm = _robust.solve_and_summarise(engine, y, reference, mask, noise_sd, problem, i,
                                              None if lo is None else (lo, hi), position_sd)
        # Identifiability (issue 14) at the start and at the fit: CRB sd / plausible range.
        radius = pb.sphere_fit(y, mask)[1]
        v0 = pb.initial_vector(y, reference, mask, problem)
        noise = dg.identifiability_noise(v0, out.vector, y, reference, noise_sd, mask)
        # vmapped over the two points: one copy of the program, not two (start-up, issue 13)
        rel0, rel1 = jax.vmap(lambda v: dg.identifiability(v, y, reference, noise, mask, problem, radius))(
            jnp.stack([v0, out.vector]))
        # Outliers (issue 14): residuals in units of their noise (the given sd, else robust).
        z, s = _robust.standardised_residuals(out.vector, y, reference, mask)
        z = jnp.where(jnp.isnan(noise_sd), z, z * s / noise_sd)
        return tuple(out) + tuple(sm[k] for k in dg.SUMMARY_KEYS) + (rel0, rel1, z)

    return jax.jit(core)


def _fit(y, reference, noise_sd, init, lo, hi, engine, rows=None, position_sd=math.nan):
    """Run `_core` on the rows padded to their bucket (`bucket_rows`), through the CLI's
    export cache (`_aot`) when that is active. Returns (Solved, summary dict of numpy
    arrays, identifiability at the start, at the fit, standardised residuals), per real row."""
    static = (engine, init is not None, lo is not None)
    extra = tuple(a for a in (init, lo, hi) if a is not None)
    y = np.asarray(y, dtype=float)
    m = len(y)
    mb = bucket_rows(m) if rows is None else bucket_rows(max(m, int(rows)))
    mask = np.zeros(mb, bool)
    mask[:m] = True
    yp = np.concatenate([y, np.repeat(y[:1], mb - m, axis=0)])  # finite stand-ins, masked out
    # numpy, not jnp: jnp.asarray of a host array runs (and, in a fresh process, loads from
    # the compilation cache) a small program of its own, ≈ 25 ms each at the CLI's start-up
    args = (yp, mask, np.asarray(reference, dtype=float), np.asarray(noise_sd, dtype=float),
            np.asarray(position_sd, dtype=float)) + extra
    leaves = [np.asarray(x) for x in _aot.call("calibrate", _core(*static), args, static=static)]
    n = len(Solved._fields)
    sm = dict(zip(dg.SUMMARY_KEYS, leaves[n:-3]))
    sm["residuals"] = sm["residuals"][:m]
    return Solved(*leaves[:n]), sm, leaves[-3], leaves[-2], leaves[-1][:m]
