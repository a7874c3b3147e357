"""`fit_compass_batch`: the compass fit of many units at once, one compiled, vmapped solve.

    res = fit_compass_batch(acc, mag, gravity=1000.0, field=481.25, run=labels, noise_sd=NOISE)
    res.heading_sd_rms          # (units,) predicted heading sd, degrees
    res.rows()                  # one dict per unit (the batch CSV's columns)

Every unit has the same positions structure: `acc`, `mag` (units, m, 3), the same run labels
and the same rows of known azimuths; the magnetometer's mounting is given (`mag_mount`, a
90° mapping; `fit_compass` detects it). The stages are those of `fit_compass` — the rotation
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
from ..core import engines, model
from ..errors import InputError
from . import compass as app
from . import compass_report, compass_setup

#: Units whose predicted heading sd (max over the grid, degrees) exceeds this are flagged.
HEADING_SD_LIMIT_DEG = 0.5
BATCH_COLUMNS = ("unit", "converged", "heading_sd_rms_deg", "heading_sd_max_deg", "chi2_dof", "dip_deg",
                 "mag_to_acc_rx_deg", "mag_to_acc_ry_deg", "mag_to_acc_rz_deg", "body_ry_deg", "body_rz_deg", "flags")


@dataclasses.dataclass(frozen=True)
class BatchCompass:
    """Per-unit results (leading axis: units). Angles in degrees."""

    theta: np.ndarray
    sd: np.ndarray
    names: list
    converged: np.ndarray
    chi2_dof: np.ndarray
    heading_sd_grid: np.ndarray
    layout: cp.Layout
    compass: cm.Compass
    per_sensor: dict

    @property
    def heading_sd_rms(self):
        return np.sqrt(np.mean(self.heading_sd_grid**2, axis=1))

    @property
    def heading_sd_max(self):
        return np.max(self.heading_sd_grid, axis=1)

    def flags(self, heading_sd_limit_deg: float = HEADING_SD_LIMIT_DEG, chi2_limit: float = app.CHI2_LIMIT):
        """Per unit, the QA flags: not converged, a heading sd over the limit, residuals over their noise."""
        out = []
        for i in range(len(self.converged)):
            f = []
            if not self.converged[i]:
                f.append("not_converged")
            if not self.heading_sd_max[i] <= heading_sd_limit_deg:
                f.append("heading_sd")
            if not self.chi2_dof[i] <= chi2_limit:
                f.append("chi2")
            out.append(";".join(f))
        return out

    def rows(self, **qa) -> list[dict]:
        """One row per unit, keys `BATCH_COLUMNS`."""
        flags = self.flags(**qa)
        deg = np.degrees
        rot = deg(np.asarray(self.compass.mag_rotation))
        body = deg(np.asarray(self.compass.body_rotation))
        out = []
        for i in range(len(self.converged)):
            out.append(dict(zip(BATCH_COLUMNS, (
                i, bool(self.converged[i]), float(self.heading_sd_rms[i]), float(self.heading_sd_max[i]),
                float(self.chi2_dof[i]), float(deg(self.compass.dip[i])), *map(float, rot[i]),
                float(body[i, 1]), float(body[i, 2]), flags[i]))))
        return out


def _stage(solver, max_steps, c0, runs0, layout, data, blocks, kinds):
    data = data._replace(kinds=jnp.asarray(kinds))
    th0 = cp.pack(c0, runs0, layout)
    W = cp.whitening(th0, c0, layout, data)
    sol = optx.least_squares(cp.residuals, solver, th0, (c0, layout, data, W, cp.free_mask(layout, blocks), th0),
                             max_steps=max_steps, throw=False)
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    c, runs = cp.unpack(sol.value, c0, layout)
    return c, runs, ok


def _circular_mean(x, w):
    return jnp.arctan2(jnp.sum(w * jnp.sin(x)), jnp.sum(w * jnp.cos(x)))


def _unit(acc, mag, noise, data0, layout, strategy, solver, max_steps, gravity, field, dip0, A, P):
    """One unit's fit, pure JAX: (θ, covariance, converged, chi²/dof, heading sd grid, per-sensor vectors)."""
    va = engines.solve("lm", acc, gravity).vector
    vm = engines.solve("lm", mag, field).vector
    pa, pm = model.from_vector(va), model.from_vector(vm)
    data = data0._replace(acc=acc, mag=mag, noise=noise)
    ok = jnp.all(jnp.isfinite(va)) & jnp.all(jnp.isfinite(vm))
    c = cm.Compass(pa, pm, field=field, gravity=gravity, acc_axes=A, mag_mount=P)
    fixed = dip0 is not None
    c = dataclasses.replace(c, dip=dip0 if fixed else jnp.mean(cm.dip_angles(c, acc, mag)))
    n = layout.n_runs
    dip_blocks = {"mag_rotation"} | (set() if fixed else {"dip"})
    every = {b for b, _ in layout.blocks()} - ({"dip"} if fixed else set())
    c, _, ok1 = _stage(solver, max_steps, c, jnp.zeros((n, 2)), layout, data, dip_blocks, cp.KINDS_DIP)
    pitch, _, head = cm.attitude(c, acc, mag)
    p, h = jnp.radians(pitch), jnp.radians(head)
    onehot = (data.run[None, :] == jnp.arange(n)[:, None]).astype(float)  # (n, m)
    runs0 = jnp.stack([onehot @ p / jnp.sum(onehot, 1), jax.vmap(lambda w: _circular_mean(h, w))(onehot)], -1) \
        if n else jnp.zeros((0, 2))
    if layout.fit_offset:
        c = dataclasses.replace(c, heading_offset=_circular_mean(data.azimuth - h, data.has_azimuth.astype(float)))
    c, runs, ok2 = _stage(solver, max_steps, c, runs0, layout, data, dip_blocks | {"body", "offset", "runs"},
                          cp.KINDS_ALL)
    ok = ok & ok1 & ok2
    if strategy == "joint":
        c, runs, ok3 = _stage(solver, max_steps, c, runs, layout, data, every, cp.KINDS_ALL)
        ok = ok & ok3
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
    return th, cov, ok, chi2, grid, va, vm, c


@eqx.filter_jit
def _batch(acc, mag, noise, data0, layout, strategy, solver, max_steps, gravity, field, dip0, A, P):
    f = lambda a, m, nz: _unit(a, m, nz, data0, layout, strategy, solver, max_steps, gravity, field, dip0, A, P)
    return jax.vmap(f)(acc, mag, noise)


def fit_compass_batch(acc, mag, *, gravity: float = 1000.0, field: float, run=None, azimuth_deg=None, noise_sd,
                      acc_axes: str = "+X+Y+Z", mag_axes: str | None = None, dip="free", nonlinear: bool = False,
                      body: bool | None = None, azimuth_sd_deg: float = 0.05, strategy: str = "joint", solver=None,
                      max_steps: int = 256) -> BatchCompass:
    """Fit the compass of many units with one structure (see the module docstring).

    `noise_sd`: {"acc": sd, "mag": sd}, scalars or (units,) arrays; other arguments as
    `fit_compass` (`field` must be given; `dip`: "free" or degrees; runs as labels)."""
    from .heading import parse_axes

    acc, mag = np.asarray(acc, float), np.asarray(mag, float)
    if acc.ndim != 3 or acc.shape[2] != 3 or mag.shape != acc.shape:
        raise InputError(f"acc and mag must both be (units, m, 3) arrays, got {acc.shape} and {mag.shape}")
    if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(mag))):
        raise InputError("acc or mag has NaN or infinite values")
    if strategy not in app.STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {', '.join(app.STRATEGIES)}")
    U, m, _ = acc.shape
    run_idx = np.full(m, -1) if run is None else compass_setup.run_labels(run)
    az = np.full(m, np.nan) if azimuth_deg is None else np.asarray(azimuth_deg, float)
    has_az = np.isfinite(az)
    n_runs = int(run_idx.max()) + 1
    body = (n_runs > 0 or has_az.any()) if body is None else bool(body)
    if body and n_runs == 0 and not has_az.any():
        raise InputError("the body alignment needs pointer runs or known azimuths")
    layout = cp.Layout(fit_body=body, fit_offset=bool(has_az.any()),
                       nonlinear=nonlinear, n_runs=n_runs)
    A = parse_axes(acc_axes)
    P = np.eye(3) if mag_axes is None else A.T @ parse_axes(mag_axes)
    noise = np.stack([np.broadcast_to(np.asarray(noise_sd["acc"], float), (U,)),
                      np.broadcast_to(np.asarray(noise_sd["mag"], float), (U,))], -1)
    data0 = cp.Data(jnp.zeros((m, 3)), jnp.zeros((m, 3)), jnp.asarray(run_idx, jnp.int32),
                    jnp.asarray(np.where(has_az, np.radians(np.nan_to_num(az)), 0.0)), jnp.asarray(has_az),
                    jnp.zeros(2), jnp.asarray(math.radians(azimuth_sd_deg)), jnp.asarray([0.0, 0.0]),
                    jnp.asarray(cp.KINDS_ALL))
    solver, _ = app.solver_of(solver)
    dip0 = None if dip == "free" else math.radians(float(dip))
    th, cov, ok, chi2, grid, va, vm, c = _batch(jnp.asarray(acc), jnp.asarray(mag), jnp.asarray(noise), data0, layout,
                                                strategy, solver, max_steps, gravity, field, dip0, jnp.asarray(A),
                                                jnp.asarray(P))
    sd = np.sqrt(np.diagonal(np.asarray(cov), axis1=1, axis2=2))
    return BatchCompass(theta=np.asarray(th), sd=sd, names=layout.names(), converged=np.asarray(ok),
                        chi2_dof=np.asarray(chi2), heading_sd_grid=np.asarray(grid), layout=layout, compass=c,
                        per_sensor={"acc": np.asarray(va), "mag": np.asarray(vm)})
