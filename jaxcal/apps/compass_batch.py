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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..core import compass as cm
from ..core import compass_problem as cp
from ..core import diagnostics as dg
from ..core import engines, model
from ..errors import InputError
from . import compass as app
from . import compass_report, compass_setup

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


def _stage_layout(layout, blocks):
    """The smallest layout that holds `blocks`: the stages with the SEMs held solve only for
    what is free (4 or 10 parameters, not 28), so each LM step's Jacobian pushes that many
    tangents. The iterates are those of the full layout with the rest held (its columns
    are zero there and its steps 0); `fit_compass` solves the full layout."""
    return dataclasses.replace(layout, fit_sems="acc" in blocks, nonlinear="acc_cubic" in blocks and layout.nonlinear,
                               fit_body="body" in blocks and layout.fit_body,
                               fit_offset="offset" in blocks and layout.fit_offset,
                               n_runs=layout.n_runs if "runs" in blocks else 0)


def _stage(solver, max_steps, c0, runs0, layout, data, blocks, kinds):
    data = data._replace(kinds=jnp.asarray(kinds))
    layout = _stage_layout(layout, blocks)
    if not layout.n_runs:
        runs0 = jnp.zeros((0, 2))
    th0 = cp.pack(c0, runs0, layout)
    W = cp.whitening(th0, c0, layout, data)
    sol = optx.least_squares(cp.residuals, solver, th0, (c0, layout, data, W, cp.free_mask(layout, blocks), th0),
                             max_steps=max_steps, throw=False)
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    c, runs = cp.unpack(sol.value, c0, layout)
    return c, runs, ok, sol.stats["num_steps"]


def _circular_mean(x, w):
    return jnp.arctan2(jnp.sum(w * jnp.sin(x)), jnp.sum(w * jnp.cos(x)))


def _unit(acc, mag, noise, field, azimuth, data0, layout, strategy, solver, max_steps, gravity, dip0, A, P):
    """One unit's fit, pure JAX. `noise` (2,) with NaN: estimated from the per-sensor fits."""
    va = engines.solve("lm", acc, gravity).vector
    vm = engines.solve("lm", mag, field).vector
    pa, pm = model.from_vector(va), model.from_vector(vm)
    noise = jnp.where(jnp.isnan(noise), jnp.stack([dg.noise_sd_estimate(va, acc, gravity),
                                                   dg.noise_sd_estimate(vm, mag, field)]), noise)
    data = data0._replace(acc=acc, mag=mag, noise=noise, azimuth=azimuth)
    ok = jnp.all(jnp.isfinite(va)) & jnp.all(jnp.isfinite(vm))
    c = cm.Compass(pa, pm, field=field, gravity=gravity, acc_axes=A, mag_mount=P)
    spread = jnp.std(jnp.degrees(cm.dip_angles(c, acc, mag)))
    fixed = dip0 is not None
    c = dataclasses.replace(c, dip=dip0 if fixed else jnp.mean(cm.dip_angles(c, acc, mag)))
    n = layout.n_runs
    dip_blocks = {"mag_rotation"} | (set() if fixed else {"dip"})
    every = {b for b, _ in layout.blocks()} - ({"dip"} if fixed else set())
    c, _, ok1, n1 = _stage(solver, max_steps, c, jnp.zeros((n, 2)), layout, data, dip_blocks, cp.KINDS_DIP)
    pitch, _, head = cm.attitude(c, acc, mag)
    p, h = jnp.radians(pitch), jnp.radians(head)
    onehot = (data.run[None, :] == jnp.arange(n)[:, None]).astype(float)  # (n, m)
    runs0 = jnp.stack([onehot @ p / jnp.sum(onehot, 1), jax.vmap(lambda w: _circular_mean(h, w))(onehot)], -1) \
        if n else jnp.zeros((0, 2))
    if layout.fit_offset:
        c = dataclasses.replace(c, heading_offset=_circular_mean(data.azimuth - h, data.has_azimuth.astype(float)))
    c, runs, ok2, n2 = _stage(solver, max_steps, c, runs0, layout, data, dip_blocks | {"body", "offset", "runs"},
                              cp.KINDS_ALL)
    ok = ok & ok1 & ok2
    steps = n1 + n2
    if strategy == "joint":
        c, runs, ok3, n3 = _stage(solver, max_steps, c, runs, layout, data, every, cp.KINDS_ALL)
        ok, steps = ok & ok3, steps + n3
    data = data._replace(kinds=jnp.asarray(cp.KINDS_ALL))
    th = cp.pack(c, runs, layout)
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
    return dict(theta=th, cov=cov, ok=ok, chi2=chi2, grid=grid, va=va, vm=vm, compass=c, steps=steps, noise=noise,
                spread=spread)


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
    from .heading import parse_axes

    acc, mag = np.asarray(acc, float), np.asarray(mag, float)
    if acc.ndim != 3 or acc.shape[2] != 3 or mag.shape != acc.shape:
        raise InputError(f"acc and mag must both be (units, m, 3) arrays, got {acc.shape} and {mag.shape}")
    if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(mag))):
        raise InputError("acc or mag has NaN or infinite values")
    if strategy not in app.STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {', '.join(app.STRATEGIES)}")
    if not (dip == "free" or (isinstance(dip, (int, float)) and not isinstance(dip, bool))):
        raise ValueError(f"dip must be 'free' or an inclination in degrees, got {dip!r}")
    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    U, m, _ = acc.shape
    if U == 0:
        raise InputError("no units to fit")
    run_idx = np.full(m, -1) if run is None else compass_setup.run_labels(run)
    if len(run_idx) != m:
        raise InputError(f"run must have one label per position ({m}), got {len(run_idx)}")
    az = np.full((U, m), np.nan) if azimuth_deg is None else np.broadcast_to(np.asarray(azimuth_deg, float), (U, m))
    has_az = np.isfinite(az)
    if not (has_az == has_az[:1]).all():
        raise InputError("the units have known azimuths at different rows: the batch needs one positions structure")
    has_az = has_az[0]
    n_runs = int(run_idx.max()) + 1
    body = (n_runs > 0 or has_az.any()) if body is None else bool(body)
    if body and n_runs == 0 and not has_az.any():
        raise InputError("the body alignment needs pointer runs or known azimuths")
    layout = cp.Layout(fit_body=body, fit_offset=bool(has_az.any()), nonlinear=nonlinear, n_runs=n_runs)
    A = parse_axes(acc_axes)
    P = np.eye(3) if mag_axes is None else A.T @ parse_axes(mag_axes)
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
    az_rad = np.where(has_az, np.radians(np.nan_to_num(az)), 0.0)
    data0 = cp.Data(jnp.zeros((m, 3)), jnp.zeros((m, 3)), jnp.asarray(run_idx, jnp.int32), jnp.zeros(m),
                    jnp.asarray(has_az), jnp.zeros(2), jnp.asarray(math.radians(azimuth_sd_deg)), jnp.asarray([0.0, 0.0]),
                    jnp.asarray(cp.KINDS_ALL))
    solver, method = app.solver_of(solver)
    dip0 = None if dip == "free" else math.radians(float(dip))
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
    setup = {"data0": data0, "azimuth": az_rad, "run": run_idx, "A": A, "P": P, "method": method, "strategy": strategy,
             "dip_mode": "free" if dip0 is None else "fixed", "field_source": field_source}
    return BatchCompass(theta=out["theta"], sd=sd, names=layout.names(), converged=out["ok"], chi2_dof=out["chi2"],
                        heading_sd_grid=out["grid"], layout=layout, compass=out["compass"],
                        per_sensor={"acc": out["va"], "mag": out["vm"]}, cov=out["cov"], steps=out["steps"],
                        noise_sd=out["noise"], dip_spread_deg=out["spread"], setup=setup)
