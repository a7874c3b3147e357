"""`fit_compass_batch`: the compass fit of many units at once, one compiled, vmapped solve.

    res = fit_compass_batch(acc, mag, gravity=1000.0, field=481.25, run=labels, noise_sd=NOISE)
    res.heading_sd_rms          # (units,) predicted heading sd, degrees
    res.rows()                  # one dict per unit (the batch CSV's columns)

Every unit has the same positions structure: `acc`, `mag` (units, m, 3), the same run labels
and the same rows of known azimuths (their values may differ per unit); the magnetometer's
mounting is given (`mag_axes`, a 90° mapping; `fit_compass` can detect it, the batch flags a
unit it does not fit, `mounting`). The field, the noise sds and the azimuths may differ per
unit; `field="auto"` and `noise_sd=None` take each unit's own, as `fit_compass` does. The stages are those of `fit_compass` — the rotation
and dip with the SEMs held, then everything else with the SEMs held (two-step), then all at
once (joint) — written as one pure function and vmapped, so a batch compiles once.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..core import compass as cm
from ..core import compass_fit
from ..core import compass_problem as cp
from ..errors import InputError
from . import checks, compass_report, compass_setup
from . import compass as app

#: Units whose predicted heading sd (max over the grid, degrees) exceeds this are flagged.
HEADING_SD_LIMIT_DEG = 0.5
BATCH_COLUMNS = ("unit", "converged", "heading_sd_rms_deg", "heading_sd_max_deg", "chi2_dof", "dip_deg",
                 "mag_to_acc_rx_deg", "mag_to_acc_ry_deg", "mag_to_acc_rz_deg", "body_ry_deg", "body_rz_deg", "flags")
#: The flags of `BatchCompass.flags`, in the order they are listed.
FLAGS = ("not_converged", "not_identifiable", "mounting", "heading_sd", "chi2")
#: Units per compiled call (results do not depend on it).
CHUNK_SIZE = 64


@dataclasses.dataclass(frozen=True)
class BatchCompass:
    """Per-unit results (leading axis: units). Angles in degrees. `cov` is the normalised
    covariance of `theta`; `dip_spread_deg` the sd of the dip seen with the per-sensor SEMs
    and the given mounting (before the rotation is fitted, as `compass_setup.check_mounting`)."""

    theta: np.ndarray
    sd: np.ndarray
    names: list
    converged: np.ndarray
    chi2_dof: np.ndarray
    heading_sd_grid: np.ndarray
    layout: cp.Layout
    compass: cm.Compass
    per_sensor: dict
    cov: np.ndarray = None
    steps: np.ndarray = None
    noise_sd: np.ndarray = None
    dip_spread_deg: np.ndarray = None
    setup: dict = dataclasses.field(default_factory=dict)

    @property
    def heading_sd_rms(self):
        return np.sqrt(np.mean(self.heading_sd_grid**2, axis=1))

    @property
    def heading_sd_max(self):
        return np.max(self.heading_sd_grid, axis=1)

    def identifiable(self) -> np.ndarray:
        """Per unit, whether the data determine every free parameter (finite sds) and the body
        alignment and heading offset to `compass.BODY_SD_LIMIT_DEG`: what `fit_compass` refuses."""
        sd = app.parameter_sd
        ok = np.all(np.isfinite(self.sd), axis=1)
        for i in np.flatnonzero(ok):
            d = sd(self.names, self.sd[i], jax.tree_util.tree_map(lambda x: x[i], self.compass))
            ok[i] = all(d.get(n, 0.0) <= app.BODY_SD_LIMIT_DEG for n in ("body.ry", "body.rz", "heading_offset"))
        return ok

    def flags(self, heading_sd_limit_deg: float = HEADING_SD_LIMIT_DEG, chi2_limit: float = app.CHI2_LIMIT):
        """Per unit, the QA flags (`FLAGS`, ';'-joined): not converged, parameters the data do
        not determine, a mounting that does not make the dip constant, a heading sd over the
        limit, residuals over their noise."""
        ident = self.identifiable()
        spread = self.dip_spread_deg if self.dip_spread_deg is not None else np.zeros(len(self.converged))
        out = []
        for i in range(len(self.converged)):
            f = []
            if not self.converged[i]:
                f.append("not_converged")
            if not ident[i]:
                f.append("not_identifiable")
            if not spread[i] <= compass_setup.MOUNT_LIMIT_DEG:
                f.append("mounting")
            if not self.heading_sd_max[i] <= heading_sd_limit_deg:
                f.append("heading_sd")
            if not self.chi2_dof[i] <= chi2_limit:
                f.append("chi2")
            out.append(";".join(f))
        return out

    def rows(self, unit=None, **qa) -> list[dict]:
        """One row per unit, keys `BATCH_COLUMNS` (`unit`: names; default the index)."""
        flags = self.flags(**qa)
        deg = np.degrees
        rot = deg(np.asarray(self.compass.mag_rotation))
        body = deg(np.asarray(self.compass.body_rotation))
        out = []
        for i in range(len(self.converged)):
            out.append(dict(zip(BATCH_COLUMNS, (
                i if unit is None else unit[i], bool(self.converged[i]), float(self.heading_sd_rms[i]),
                float(self.heading_sd_max[i]), float(self.chi2_dof[i]), float(deg(self.compass.dip[i])),
                *map(float, rot[i]), float(body[i, 1]), float(body[i, 2]), flags[i]))))
        return out

    def unit_fit(self, i, acc, mag) -> app.CompassFit:
        """Unit i as the `CompassFit` that `fit_compass` returns (for its JSON, `to_json`),
        from its batch result and raw readings (m, 3); `InputError` where `fit_compass`
        would refuse it (`identifiable`)."""
        from .compass_report import assess

        s = self.setup
        c = jax.tree_util.tree_map(lambda x: x[i], self.compass)
        lay = self.layout
        acc, mag = np.asarray(acc, float), np.asarray(mag, float)
        noise = {"acc": float(self.noise_sd[i, 0]), "mag": float(self.noise_sd[i, 1])}
        data = s["data0"]._replace(acc=jnp.asarray(acc), mag=jnp.asarray(mag), noise=jnp.asarray(self.noise_sd[i]),
                                   azimuth=jnp.asarray(s["azimuth"][i]))
        th = jnp.asarray(self.theta[i])
        every = {b for b, _ in lay.blocks()} - ({"dip"} if s["dip_mode"] == "fixed" else set())
        args = (c, lay, data, app._whitening(th, c, lay, data), cp.free_mask(lay, every), th)
        runs = np.asarray(cp.unpack(th, c, lay)[1])
        A, P = s["A"], s["P"]
        mounting = {"mag_to_acc_axes": compass_setup.axes_text(P), "mag_axes": compass_setup.axes_text(A @ P),
                    "dip_spread_deg": float(self.dip_spread_deg[i]), "detected": False,
                    "acc_axes": compass_setup.axes_text(A)}
        return assess(c, lay, s["dip_mode"], self.theta[i], self.cov[i], args, s["run"], runs, bool(self.converged[i]),
                      s["method"], s["strategy"], int(self.steps[i]), noise, s["field_source"], mounting,
                      {"acc": self.per_sensor["acc"][i], "mag": self.per_sensor["mag"][i]}, False)


def _unit(acc, mag, noise, field, azimuth, data0, layout, strategy, solver, max_steps, gravity, dip0, A, P):
    """One unit's fit (`core.compass_fit.fit_unit`) and what the batch reports of it."""
    sol = compass_fit.fit_unit(acc, mag, noise, field, azimuth, data0, layout, strategy, solver, max_steps, gravity,
                               dip0, A, P)
    c, th = sol.compass, sol.theta
    every = {b for b, _ in layout.blocks()} - ({"dip"} if dip0 is not None else set())
    data = data0._replace(acc=acc, mag=mag, noise=sol.noise, azimuth=azimuth, kinds=jnp.asarray(cp.KINDS_ALL))
    W = cp.whitening(th, c, layout, data)
    free = cp.free_mask(layout, every)
    args = (c, layout, data, W, free, th)
    cov = cp.covariance(th, args)
    r = cp.residuals(th, args)
    _, use = cp.row_residuals(th, c, layout, data)
    chi2 = jnp.sum(r * r) / (jnp.sum(use) - jnp.sum(free))
    lay0 = dataclasses.replace(layout, n_runs=0)
    k = lay0.size
    ga, gm = cm.readings(c, compass_report.grid_rotations())
    grid = cp.heading_sd(th[:k], c, lay0, cov[:k, :k], ga, gm)
    return dict(theta=th, cov=cov, ok=sol.converged, chi2=chi2, grid=grid, va=sol.acc_alone, vm=sol.mag_alone,
                compass=c, steps=sol.steps, noise=sol.noise, spread=sol.dip_spread_deg)


@eqx.filter_jit
def _batch(acc, mag, noise, field, azimuth, data0, layout, strategy, solver, max_steps, gravity, dip0, A, P):
    f = lambda x: _unit(*x, data0, layout, strategy, solver, max_steps, gravity, dip0, A, P)
    # A loop over the chunk's units (`lax.map`), not `vmap`: under vmap every unit's solver
    # loop runs until the chunk's slowest unit stops, and XLA's CPU code for the unit-batched
    # Jacobians (small batched matrix products) was 1.7x slower than the unbatched one.
    return jax.lax.map(f, (acc, mag, noise, field, azimuth))


def _per_unit(x, U, name):
    x = np.asarray(x, float)
    if x.ndim == 0:
        return np.full(U, float(x))
    if x.shape != (U,):
        raise InputError(f"{name} must be a number or one per unit ({U}), got shape {x.shape}")
    return x


class _Structure(NamedTuple):
    layout: cp.Layout
    data0: cp.Data
    A: np.ndarray
    P: np.ndarray
    solver: object
    method: str
    dip0: float | None
    run: np.ndarray


def _structure(m, run, has_az, acc_axes, mag_axes, dip, nonlinear, body, azimuth_sd_deg, strategy, solver) -> _Structure:
    """What every unit of a compass fit shares (static: the compiled program's shape): the
    layout, the positions structure (`Data` without readings), the axis matrices, the
    solver and the dip, from the arguments of `fit_compass_batch` / `fit_compass_traced`."""
    from .heading import parse_axes

    if strategy not in app.STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {', '.join(app.STRATEGIES)}")
    if not (dip == "free" or (isinstance(dip, (int, float)) and not isinstance(dip, bool))):
        raise ValueError(f"dip must be 'free' or an inclination in degrees, got {dip!r}")
    run_idx = np.full(m, -1) if run is None else compass_setup.run_labels(run)
    if len(run_idx) != m:
        raise InputError(f"run must have one label per position ({m}), got {len(run_idx)}")
    n_runs = int(run_idx.max()) + 1
    body = (n_runs > 0 or has_az.any()) if body is None else bool(body)
    if body and n_runs == 0 and not has_az.any():
        raise InputError("the body alignment needs pointer runs or known azimuths")
    layout = cp.Layout(fit_body=body, fit_offset=bool(has_az.any()), nonlinear=nonlinear, n_runs=n_runs)
    A = parse_axes(acc_axes)
    P = np.eye(3) if mag_axes is None else A.T @ parse_axes(mag_axes)
    data0 = cp.Data(jnp.zeros((m, 3)), jnp.zeros((m, 3)), jnp.asarray(run_idx, jnp.int32), jnp.zeros(m),
                    jnp.asarray(has_az), jnp.zeros(2), jnp.asarray(math.radians(azimuth_sd_deg)), jnp.asarray([0.0, 0.0]),
                    jnp.asarray(cp.KINDS_ALL))
    solver, method = app.solver_of(solver)
    dip0 = None if dip == "free" else math.radians(float(dip))
    return _Structure(layout, data0, A, P, solver, method, dip0, run_idx)


def fit_compass_batch(acc, mag, *, gravity: float = 1000.0, field, run=None, azimuth_deg=None, noise_sd=None,
                      acc_axes: str = "+X+Y+Z", mag_axes: str | None = None, dip="free", nonlinear: bool = False,
                      body: bool | None = None, azimuth_sd_deg: float = 0.05, strategy: str = "joint", solver=None,
                      max_steps: int = 256, chunk_size: int | None = None) -> BatchCompass:
    """Fit the compass of many units with one structure (see the module docstring).

    - `field`: |B| in mag units, one number or one per unit, or `"auto"` (each unit's median
      raw magnitude, as `fit_compass`).
    - `run`: run labels (m,), shared by every unit; `azimuth_deg`: (m,) or (units, m), NaN
      where a row has no known azimuth (the same rows for every unit).
    - `noise_sd`: {"acc": sd, "mag": sd}, scalars or (units,) arrays; None: estimated per
      unit from its per-sensor fits (as `fit_compass`).
    - `dip`: "free" or degrees; `chunk_size`: units per compiled call (default `CHUNK_SIZE`).
    Other arguments as `fit_compass`."""
    checks.host_only("jaxcal.fit_compass_batch", "jax.vmap over jaxcal.fit_compass_traced", acc, mag, field, noise_sd)
    acc, mag = np.asarray(acc, float), np.asarray(mag, float)
    if acc.ndim != 3 or acc.shape[2] != 3 or mag.shape != acc.shape:
        raise InputError(f"acc and mag must both be (units, m, 3) arrays, got {acc.shape} and {mag.shape}")
    if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(mag))):
        raise InputError("acc or mag has NaN or infinite values")
    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    U, m, _ = acc.shape
    if U == 0:
        raise InputError("no units to fit")
    az = np.full((U, m), np.nan) if azimuth_deg is None else np.broadcast_to(np.asarray(azimuth_deg, float), (U, m))
    has_az = np.isfinite(az)
    if not (has_az == has_az[:1]).all():
        raise InputError("the units have known azimuths at different rows: the batch needs one positions structure")
    s = _structure(m, run, has_az[0], acc_axes, mag_axes, dip, nonlinear, body, azimuth_sd_deg, strategy, solver)
    layout, data0, A, P, solver, method, dip0 = s.layout, s.data0, s.A, s.P, s.solver, s.method, s.dip0
    if isinstance(field, str) and field == "auto":
        F, field_source = np.median(np.linalg.norm(mag, axis=2), axis=1), "auto (median raw magnitude)"
    else:
        F, field_source = _per_unit(field, U, "field"), "given"
    if noise_sd is None:
        noise = np.full((U, 2), np.nan)
    else:
        noise = np.stack([_per_unit(noise_sd["acc"], U, "noise_sd['acc']"), _per_unit(noise_sd["mag"], U, "noise_sd['mag']")], -1)
        if not np.all(noise > 0):
            raise InputError("noise sds must be positive numbers")
    az_rad = np.where(has_az[0], np.radians(np.nan_to_num(az)), 0.0)
    chunk = min(chunk_size or CHUNK_SIZE, U)
    parts = []
    for start in range(0, U, chunk):
        idx = np.minimum(np.arange(start, start + chunk), U - 1)  # the last chunk padded with its last unit
        out = _batch(jnp.asarray(acc[idx]), jnp.asarray(mag[idx]), jnp.asarray(noise[idx]), jnp.asarray(F[idx]),
                     jnp.asarray(az_rad[idx]), data0, layout, strategy, solver, max_steps, float(gravity), dip0,
                     jnp.asarray(A), jnp.asarray(P))
        n = min(chunk, U - start)
        parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], out))
    out = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *parts)
    sd = np.sqrt(np.diagonal(out["cov"], axis1=1, axis2=2))
    setup = {"data0": data0, "azimuth": az_rad, "run": s.run, "A": A, "P": P, "method": method, "strategy": strategy,
             "dip_mode": "free" if dip0 is None else "fixed", "field_source": field_source}
    return BatchCompass(theta=out["theta"], sd=sd, names=layout.names(), converged=out["ok"], chi2_dof=out["chi2"],
                        heading_sd_grid=out["grid"], layout=layout, compass=out["compass"],
                        per_sensor={"acc": out["va"], "mag": out["vm"]}, cov=out["cov"], steps=out["steps"],
                        noise_sd=out["noise"], dip_spread_deg=out["spread"], setup=setup)


_fit_unit = eqx.filter_jit(compass_fit.fit_unit)


def fit_compass_traced(acc, mag, *, gravity=1000.0, field, run=None, azimuth_deg=None, noise_sd=None,
                       acc_axes: str = "+X+Y+Z", mag_axes: str | None = None, dip="free", nonlinear: bool = False,
                       body: bool | None = None, azimuth_sd_deg: float = 0.05, strategy: str = "joint", solver=None,
                       max_steps: int = 256) -> compass_fit.CompassSolved:
    """One unit's compass fit as a traced function: the compass counterpart of `jaxcal.fit`,
    which `jax.jit`, `jax.vmap` and `jax.grad` see through (`core.compass_fit`: each stage's
    derivative is the implicit-function derivative of its optimum; NaN where a stage did not
    converge).

        sol = fit_compass_traced(acc, mag, gravity=1000.0, field=481.25, run=labels)
        jax.grad(lambda m: cm.attitude(fit_compass_traced(acc, m, ...).compass, a, b)[2])(mag)

    `acc`, `mag` (m, 3), `gravity`, `field` (a number or `"auto"`: the median raw
    magnitude) and the `noise_sd` values {"acc": sd, "mag": sd} may be traced; what sets the
    program's shape is given concretely: `run` (m,) labels, `azimuth_deg` (m,) (NaN: no
    known azimuth at that row), the axes, `dip` ("free" or degrees), `nonlinear`, `body`,
    `strategy`, `solver`, `max_steps` (as `fit_compass`). The magnetometer's mounting is
    given (`mag_axes`), not detected; data are assumed checked (`fit_compass` is the checked
    host call, and says what a result means).

    **Returns:** `core.compass_fit.CompassSolved` (`compass`, `runs`, `theta`, `converged`,
    `steps`, `noise`, the per-sensor fits, `dip_spread_deg`)."""
    acc, mag = jnp.asarray(acc, dtype=float), jnp.asarray(mag, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3 or mag.shape != acc.shape:
        raise ValueError(f"acc and mag must both be (m, 3) arrays of one shape, got {acc.shape} and {mag.shape}")
    m = acc.shape[0]
    if azimuth_deg is None:
        az = np.full(m, np.nan)
    elif isinstance(azimuth_deg, jax.core.Tracer):
        raise TypeError("azimuth_deg says which rows have a known azimuth (the program's shape): give it as a "
                        "concrete array, not a traced one")
    else:
        az = np.asarray(azimuth_deg, float)
        if az.shape != (m,):
            raise ValueError(f"azimuth_deg must have one value per row ({m}), got shape {az.shape}")
    has_az = np.isfinite(az)
    s = _structure(m, run, has_az, acc_axes, mag_axes, dip, nonlinear, body, azimuth_sd_deg, strategy, solver)
    if isinstance(field, str):
        if field != "auto":
            raise ValueError(f"field must be a number or 'auto', got {field!r}")
        field = jnp.median(jnp.linalg.norm(mag, axis=1))
    noise = jnp.full(2, jnp.nan) if noise_sd is None else jnp.stack(
        [jnp.asarray(noise_sd["acc"], float), jnp.asarray(noise_sd["mag"], float)])
    return _fit_unit(acc, mag, noise, jnp.asarray(field, float), jnp.asarray(np.where(has_az, np.radians(np.nan_to_num(az)), 0.0)),
                     s.data0, s.layout, strategy, s.solver, max_steps, jnp.asarray(gravity, float), s.dip0,
                     jnp.asarray(s.A), jnp.asarray(s.P))
