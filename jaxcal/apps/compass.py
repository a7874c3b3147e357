"""`fit_compass`: the accelerometer and the magnetometer calibrated as one compass (issue 15).

    fit = jaxcal.apps.compass.fit_compass(acc, mag, gravity=1000.0, field=481.25, run=runs)
    pitch, roll, heading = fit.attitude(acc, mag)
    fit.heading_sd_rms, fit.heading_sd_max          # predicted heading error (degrees)

Paired static positions (each row: acc and mag read at one attitude) determine, at once,
both nine-parameter SEMs, the rotation between the triads (the dip constraint), the dip,
and, from pointer runs or known azimuths, the body alignment and a heading offset. The model
and the residuals are `jaxcal.core.compass` and `jaxcal.core.compass_problem`; this module
validates on the host, finds starting values, calls the least-squares solver and reports.

Strategies: `joint` (default: every parameter at once, starting from the two-step answer)
and `two-step` (each SEM alone — the paper's calibration — then the rest with the SEMs held).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..core import compass as cm
from ..core import compass_fit
from ..core import compass_problem as cp
from ..core import diagnostics as dg
from ..core import engines, model
from ..core import status as st
from ..core.engines.lm_solver import LevenbergMarquardt
from . import checks
from ..errors import InputError
from . import compass_setup as setup
from .heading import parse_axes

STRATEGIES = ("joint", "two-step")
#: A body-alignment angle or heading offset with a CRB sd above this (degrees) is not
#: determined by the data: the fit is refused rather than written.
BODY_SD_LIMIT_DEG = 1.0
#: Whitened residual chi²/dof above this is flagged (disturbed positions, unmodelled error).
CHI2_LIMIT = 3.0
#: A run found automatically whose pointing residuals exceed this many of their sd (rms) is dropped.
RUN_MISFIT_LIMIT = 3.0
#: A position whose dip residual exceeds this many of its sd is flagged as disturbed.
DIP_OUTLIER_SD = 5.0
#: The attitudes of the headline heading error: every 22.5° of heading at pitch and roll
#: of −20, 0 and 20° (the paper's Table II tilts and their mirror images).
GRID_HEADINGS = np.arange(16) * 22.5
GRID_TILTS = [(p, r) for p in (-20.0, 0.0, 20.0) for r in (-20.0, 0.0, 20.0)]


#: The first damping of jaxcal's LM in the compass stages (relative to diag JᵀJ; the
#: engine's default is 1e-3). Each stage starts at the previous one's answer or at the
#: per-sensor fits, close to its optimum, where the default's damping only slows the
#: steps along the weakly determined directions: on benchmarks/compass.py's units the joint
#: stage took 3–9 steps (mean 4.6, 64 units) with 1e-3, mean 3.1 (256 units; the benchmark
#: prints it) with this, and the answers agree to 1e-9. A step that does not decrease the
#: cost still raises the damping.
STAGE_LAMBDA0 = 1e-6


def solver_of(method):
    """The optimistix solver of the joint fit, and its name for the JSON, from `method`: None
    or `"lm"` (jaxcal's Levenberg–Marquardt), a least-squares engine (`LM()`, `GaussNewton()`,
    `Optimistix(solver)`, …) or an optimistix solver instance. The joint compass residuals are
    not the SEM's, so Thin-Shell and the ellipsoid fit do not apply."""
    if method is None:
        method = "lm"
    if isinstance(method, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        return method, type(method).__name__
    engine = engines.get(method)
    solver = getattr(engine, "solver", None)
    if solver is None:
        raise ValueError(f"the compass fit needs a least-squares engine (lm, gn, dogleg, bfgs or Optimistix(solver)), "
                         f"not {engine.label}")
    solver = solver() if callable(solver) else solver
    if isinstance(solver, LevenbergMarquardt):
        solver = eqx.tree_at(lambda s: s.lambda0, solver, STAGE_LAMBDA0)
    return solver, engine.name


#: The one solver call of a stage (optimistix): (θ, converged, steps).
least_squares = eqx.filter_jit(compass_fit.least_squares)


_whitening = eqx.filter_jit(cp.whitening)
_covariance = eqx.filter_jit(cp.covariance)
_heading_sd = eqx.filter_jit(cp.heading_sd)
_row_residuals = eqx.filter_jit(cp.row_residuals)
_attitude = eqx.filter_jit(cm.attitude)
_readings = eqx.filter_jit(cm.readings)


@dataclasses.dataclass(frozen=True)
class CompassFit:
    """The result of `fit_compass`. Angles in degrees unless named otherwise; `theta`,
    `cov` and `names` are the normalised parameter vector of `compass_problem.Layout`."""

    compass: cm.Compass
    layout: cp.Layout
    dip_mode: str
    theta: np.ndarray
    cov: np.ndarray
    names: list
    run: np.ndarray
    run_directions_deg: np.ndarray
    converged: bool
    method: str
    strategy: str
    steps: int
    n_positions: int
    noise_sd: dict
    field_source: str
    mounting: dict
    heading_sd_grid: np.ndarray
    heading_sd_rows: np.ndarray
    chi2_dof: float
    residual_rms: dict
    disturbed_positions: list
    per_sensor: dict
    warnings: list
    acc_raw: np.ndarray
    mag_raw: np.ndarray

    @property
    def heading_sd_rms(self) -> float:
        return float(np.sqrt(np.mean(self.heading_sd_grid**2)))

    @property
    def heading_sd_max(self) -> float:
        return float(np.max(self.heading_sd_grid))

    def sd(self) -> dict:
        """CRB sd of every free parameter, model units (angles in degrees, biases in input units)."""
        return parameter_sd(self.names, np.sqrt(np.diag(self.cov)), self.compass)

    def attitude(self, acc_raw, mag_raw, declination_deg: float = 0.0):
        """Pitch, roll, heading (degrees, numpy) of raw readings (n, 3)."""
        out = _attitude(self.compass, jnp.asarray(acc_raw, float), jnp.asarray(mag_raw, float), declination_deg)
        return tuple(np.asarray(x) for x in out)

    def heading_sd(self, acc_raw, mag_raw) -> np.ndarray:
        """Predicted heading sd (degrees) from the calibration's uncertainty, per row."""
        lay = dataclasses.replace(self.layout, n_runs=0)
        k = lay.size
        return np.asarray(_heading_sd(jnp.asarray(self.theta[:k]), self.compass, lay, jnp.asarray(self.cov[:k, :k]),
                                      jnp.asarray(acc_raw, float), jnp.asarray(mag_raw, float)))

    def to_json(self, *, acc_units="mg", mag_units="mG", **extra) -> dict:
        from .compass_report import to_json

        return to_json(self, acc_units=acc_units, mag_units=mag_units, **extra)


def parameter_sd(names, sd_u, c: cm.Compass) -> dict:
    """Normalised sds → model units: angles and rotations in degrees, biases × reference."""
    out = {}
    for n, s in zip(names, np.asarray(sd_u, dtype=float)):
        if n.startswith("run"):
            continue
        if n.split(".")[-1] in ("b_x", "b_y", "b_z"):
            s = s * float(c.gravity if n.startswith("acc") else c.field)
        elif n.split(".")[-1].startswith("alpha") or n.startswith(("mag_to_acc", "body")) or n in ("dip", "heading_offset"):
            s = math.degrees(s)
        out[n] = float(s)
    return out


def _rows(x, name):
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"{name} must be an (m, 3) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputError(f"{name} has NaN or infinite values; remove those rows")
    return x


def _check_attitudes(acc):
    d = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    spread = np.degrees(np.arccos(np.clip(d @ d.mean(axis=0) / np.linalg.norm(d.mean(axis=0)), -1, 1))).max()
    if spread < 5.0:
        raise InputError(f"all {len(acc)} rows are at one attitude (gravity directions within {spread:.2g} deg): "
                         "a compass fit needs positions spread over the sphere (the paper uses 36)")


def _per_sensor(y, ref, name):
    checks.check_inputs(y, ref)
    s = engines.solve("lm", jnp.asarray(y), ref)
    if st.name(s.status) != "converged":
        raise InputError(f"the {name} calibration alone did not converge ({st.name(s.status)}): "
                         "check the positions cover the sphere")
    return np.asarray(s.vector)


def fit_compass(acc, mag, *, gravity: float = 1000.0, field="auto", acc_axes: str = "+X+Y+Z",
                mag_axes: str | None = None, run=None, azimuth_deg=None, dip="free", dip_prior=None,
                nonlinear: bool = False, body: bool | None = None, noise_sd: dict | None = None,
                azimuth_sd_deg: float = 0.05, strategy: str = "joint", solver=None, max_steps: int = 256,
                warn: bool = True) -> CompassFit:
    """Fit the compass model to paired static positions.

    **Arguments:**
    - `acc`, `mag`: (m, 3) raw readings at the same m attitudes; `gravity`: |g| in acc units.
    - `field`: |B| in mag units, or `"auto"` (the median raw magnitude: the field magnitude
      and the magnetometer's scale are not separately observable; heading needs only
      directions).
    - `acc_axes`: sensor-to-body mapping of the accelerometer (`--axes` text).
    - `mag_axes`: the magnetometer's sensor-to-body mapping; `None`: the accelerometer's
      (checked: a mapping that does not make the dip constant is refused, naming the one
      that does); `"auto"`: detected among the 24 proper 90° mappings.
    - `run`: per-row pointer-run labels (empty/NaN/negative: no run), or `"auto"` (found
      from consecutive rows whose forward direction agrees).
    - `azimuth_deg`: per-row known azimuth of the forward axis (NaN: none).
    - `dip`: `"free"` or a fixed inclination in degrees; `dip_prior`: (deg, sd deg), e.g.
      from the IGRF, instead.
    - `nonlinear`: fit per-axis cubic terms y + c·y³/|y|² of both sensors.
    - `body`: fit the body alignment (default: when there are runs or azimuths).
    - `noise_sd`: {"acc": sd, "mag": sd} per-axis noise of one position's reading; default:
      estimated from the per-sensor fits.
    - `strategy`: `joint` or `two-step`; `solver`: a least-squares engine or any optimistix
      solver (`solver_of`; default jaxcal's LM).

    **Returns:** a `CompassFit`. Data that cannot determine what is asked raise `InputError`.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")
    if not (dip == "free" or isinstance(dip, (int, float))):
        raise ValueError(f"dip must be 'free' or an inclination in degrees, got {dip!r}")
    checks.host_only("jaxcal.fit_compass", "jaxcal.fit_compass_traced(acc, mag, gravity=..., field=...)", acc, mag,
                     gravity, field, noise_sd)
    acc, mag = _rows(acc, "acc"), _rows(mag, "mag")
    if len(acc) != len(mag):
        raise InputError(f"acc has {len(acc)} rows but mag has {len(mag)}: the compass needs paired rows")
    _check_attitudes(acc)
    m = len(acc)
    gravity = float(gravity)
    field_source = "given" if field != "auto" else "auto (median raw magnitude)"
    F = float(np.median(np.linalg.norm(mag, axis=1))) if field == "auto" else float(field)
    va, vm = _per_sensor(acc, gravity, "accelerometer"), _per_sensor(mag, F, "magnetometer")
    pa, pm = model.from_vector(va), model.from_vector(vm)
    acc_p, mag_p = np.asarray(model.apply(pa, acc)), np.asarray(model.apply(pm, mag))

    A = parse_axes(acc_axes)
    if mag_axes == "auto":
        mounting = setup.detect_mounting(acc_p, mag_p)
    else:
        P = np.eye(3) if mag_axes is None else A.T @ parse_axes(mag_axes)
        mounting = setup.check_mounting(acc_p, mag_p, P)
    P = mounting["matrix"]
    mounting = {"mag_to_acc_axes": mounting["axes"], "mag_axes": setup.axes_text(A @ P),
                "dip_spread_deg": mounting["spread_deg"], "detected": mag_axes == "auto",
                "acc_axes": setup.axes_text(A)}

    if noise_sd is None:
        noise = {"acc": float(dg.noise_sd_estimate(jnp.asarray(va), jnp.asarray(acc), gravity)),
                 "mag": float(dg.noise_sd_estimate(jnp.asarray(vm), jnp.asarray(mag), F))}
    else:
        noise = {k: float(noise_sd[k]) for k in ("acc", "mag")}
    if azimuth_deg is not None:
        az = np.asarray(azimuth_deg, dtype=float)
        if az.shape != (m,):
            raise InputError(f"azimuth_deg must have one value per row ({m}), got shape {az.shape}")
        has_az = np.isfinite(az)
        az = np.where(has_az, np.radians(az), 0.0)
    else:
        az, has_az = np.zeros(m), np.zeros(m, bool)
    if dip_prior is not None:
        dip_mode, dip_value = "prior", math.radians(float(dip_prior[0]))
    elif dip == "free":
        dip_mode, dip_value = "free", float(np.radians(np.mean(setup.dip_angles_deg(acc_p, mag_p, P))))
    else:
        dip_mode, dip_value = "fixed", math.radians(float(dip))
    if dip_prior is not None and not float(dip_prior[1]) > 0:
        raise InputError(f"the dip prior's sd must be positive, got {dip_prior[1]}")
    prior = np.array([dip_value, 1.0 / math.radians(float(dip_prior[1])) if dip_prior is not None else 0.0])
    template = cm.Compass(pa, pm, dip=dip_value, field=F, gravity=gravity, acc_axes=A, mag_mount=P)

    def data_with(run_idx, kinds):
        return cp.Data(jnp.asarray(acc), jnp.asarray(mag), jnp.asarray(run_idx, dtype=jnp.int32), jnp.asarray(az),
                       jnp.asarray(has_az), jnp.asarray([noise["acc"], noise["mag"]]),
                       jnp.asarray(math.radians(azimuth_sd_deg)), jnp.asarray(prior), jnp.asarray(kinds))

    solver, method = solver_of(solver)
    steps, ok_all = 0, True

    def solve(layout, c0, runs0, run_idx, blocks, kinds=cp.KINDS_ALL):
        # Every stage solves the full layout with some parameters held (`free`): one compile.
        nonlocal steps, ok_all
        data = data_with(run_idx, kinds)
        th0 = cp.pack(c0, jnp.asarray(runs0), layout)
        W = _whitening(th0, c0, layout, data)
        free = cp.free_mask(layout, blocks)
        th, ok, n = least_squares(solver, th0, (c0, layout, data, W, free, th0), max_steps)
        steps += int(n)
        ok_all &= bool(ok)
        c, runs = cp.unpack(th, c0, layout)
        return c, np.asarray(runs)

    def layout_with(n_runs, body, fit_offset):
        return cp.Layout(fit_body=body, fit_offset=fit_offset, nonlinear=nonlinear, n_runs=n_runs)

    fit_offset = bool(has_az.any())
    no_runs = np.full(m, -1)
    if run is not None and not (isinstance(run, str) and run == "auto"):
        run_idx = setup.run_labels(run)
        if len(run_idx) != m:
            raise InputError(f"run must have one value per row ({m}), got {len(run_idx)}")
    else:
        run_idx = no_runs
    n_runs = int(run_idx.max()) + 1
    body_arg = body
    body = (n_runs > 0 or fit_offset or (isinstance(run, str) and run == "auto")) if body is None else bool(body)
    # Step A: the rotation between the triads (and the dip) from norms and dip alone, SEMs held.
    lay = layout_with(n_runs, body, fit_offset)
    dip_blocks = {"mag_rotation"} | ({"dip"} if dip_mode != "fixed" else set())
    c, _ = solve(lay, template, np.zeros((n_runs, 2)), no_runs, dip_blocks, cp.KINDS_DIP)

    pitch, roll, head = (np.asarray(x) for x in _attitude(c, jnp.asarray(acc), jnp.asarray(mag)))
    auto = isinstance(run, str) and run == "auto"
    if auto:
        run_idx = setup.detect_runs(pitch, roll, head)
        n_runs = int(run_idx.max()) + 1
        body = (n_runs > 0 or fit_offset) if body else False
        lay = layout_with(n_runs, body, fit_offset)
    c_a, notes = c, []

    def start_rest(run_idx, n_runs, body):
        if body and n_runs == 0 and not fit_offset:
            raise InputError("the body alignment needs pointer runs (a run column, or --run-column auto that finds "
                             "some) or known azimuths (an azimuth_deg column); none are in the data")
        for k in range(n_runs):
            rows = np.flatnonzero(run_idx == k)
            if body and (rows.size < setup.MIN_RUN_ROWS or setup._roll_span(roll[rows]) < setup.MIN_RUN_ROLL_SPAN_DEG):
                raise InputError(f"pointer run {k} has {rows.size} row(s) spanning {setup._roll_span(roll[rows]):.0f} deg of "
                                 f"roll: a run needs at least {setup.MIN_RUN_ROWS} rows rolled through "
                                 f"{setup.MIN_RUN_ROLL_SPAN_DEG:.0f} deg about the forward axis")
        runs0 = np.array([[np.radians(np.mean(pitch[run_idx == k])), setup.circular_mean(np.radians(head[run_idx == k]))]
                          for k in range(n_runs)]).reshape(n_runs, 2)
        c = c_a
        if fit_offset:
            c = dataclasses.replace(c, heading_offset=jnp.asarray(
                setup.circular_mean(az[has_az] - np.radians(head[has_az]))))
        return c, runs0

    c, runs0 = start_rest(run_idx, n_runs, body)
    if auto and n_runs:
        # Runs found automatically must hold the forward axis to the noise: consecutive
        # positions of a fixture turned about one axis (the paper's protocol, with its
        # placement errors) look like a run and are not one.
        data = data_with(run_idx, cp.KINDS_ALL)
        W = np.asarray(_whitening(cp.pack(c, jnp.asarray(runs0), lay), c, lay, data))
        misfit = setup.run_misfit(pitch, roll, head, run_idx, 1.0 / W[:, 3, 3], 1.0 / W[:, 4, 4])
        bad = [k for k, x in enumerate(misfit) if x > RUN_MISFIT_LIMIT]
        if bad:
            notes.append(f"{len(bad)} of {n_runs} run(s) found automatically were dropped: their forward direction "
                         f"varies up to {max(misfit[k] for k in bad):.3g} times its noise (rows turned about one axis, "
                         "not a pointer held fixed); give a run column to say which rows are runs")
            keep = [k for k in range(n_runs) if k not in bad]
            run_idx = np.array([keep.index(k) if k in keep else -1 for k in run_idx])
            n_runs = len(keep)
            body = (n_runs > 0 or fit_offset) if body_arg is None else body
            lay = layout_with(n_runs, body, fit_offset)
            c, runs0 = start_rest(run_idx, n_runs, body)

    # Step B: the rest (body, runs, offset) with the SEMs still held: the two-step answer.
    rest = dip_blocks | {"body", "offset", "runs"}
    every = {b for b, _ in lay.blocks()} - ({"dip"} if dip_mode == "fixed" else set())
    c, runs = solve(lay, c, runs0, run_idx, rest)
    if strategy == "joint":
        c, runs = solve(lay, c, runs, run_idx, every)
    data = data_with(run_idx, cp.KINDS_ALL)
    th = cp.pack(c, jnp.asarray(runs), lay)
    free = cp.free_mask(lay, every)
    args = (c, lay, data, _whitening(th, c, lay, data), free, th)
    th = np.asarray(th)
    cov = np.asarray(_covariance(jnp.asarray(th), args))
    from .compass_report import assess

    return assess(c, lay, dip_mode, th, cov, args, run_idx, runs, ok_all, method, strategy, steps, noise, field_source,
                  mounting, {"acc": va, "mag": vm}, warn, notes)



def compass_attitude(rec, acc_raw, mag_raw, *, declination_deg: float = 0.0, path="compass JSON"):
    """Pitch, roll, heading and the heading sd of the calibration (degrees, numpy) of raw
    readings (n, 3) with a loaded compass JSON record (`files.compass_json.load_compass`).
    Rows where the heading is undefined are NaN, with a `RuntimeWarning`."""
    from ..files.compass_json import compass_from_record

    c, theta, cov, lay = compass_from_record(rec, path)
    acc_raw, mag_raw = jnp.asarray(acc_raw, float), jnp.asarray(mag_raw, float)
    pitch, roll, psi = (np.asarray(x) for x in _attitude(c, acc_raw, mag_raw, declination_deg))
    if cov is None:
        sd = np.full(psi.shape, np.nan)
    else:
        sd = np.asarray(_heading_sd(jnp.asarray(theta), c, lay, jnp.asarray(cov), acc_raw, mag_raw))
    bad = np.isnan(psi)
    sd = np.where(bad, np.nan, sd)
    if bad.any():
        warnings.warn(f"heading undefined for {int(bad.sum())} row(s): a zero vector, a field parallel to gravity, "
                      "or the forward axis vertical; those rows are NaN", RuntimeWarning, stacklevel=2)
    return pitch, roll, psi, sd
