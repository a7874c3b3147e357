"""What is reported about a compass fit: whether the data determined what was asked (refused
otherwise), the predicted heading error over a grid of attitudes and at each row, residuals
against their noise, disturbed positions, and the JSON record (`jaxcal.files.compass_json`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax.numpy as jnp
import numpy as np

from ..core import compass as cm
from ..core import model
from ..errors import InputError
from ..files.compass_json import compass_record
from ..files.io import calibration_record
from . import compass as app


def grid_rotations():
    """Body-to-navigation rotations of `GRID_HEADINGS` × `GRID_TILTS` (n, 3, 3)."""
    att = np.array([(h, p, r) for p, r in app.GRID_TILTS for h in app.GRID_HEADINGS])
    return cm.euler_rotation(att[:, 0], att[:, 1], att[:, 2])


def assess(c, lay, dip_mode, th, cov, args, run_idx, runs, converged, method, strategy, steps, noise, field_source,
           mounting, per_sensor, warn, notes=()):
    names = lay.names()
    sd_u = np.sqrt(np.diag(cov))
    free = np.asarray(args[4])
    if not np.all(np.isfinite(sd_u)):
        bad = [n for n, s in zip(names, sd_u) if not np.isfinite(s)]
        raise InputError(f"the data do not determine {', '.join(bad[:6])}: add positions (the fit is singular)")
    sd = app.parameter_sd(names, sd_u, c)
    for n in ("body.ry", "body.rz", "heading_offset"):
        if n in sd and sd[n] > app.BODY_SD_LIMIT_DEG:
            raise InputError(
                f"the data do not determine {n} (CRB sd {sd[n]:.3g} deg > {app.BODY_SD_LIMIT_DEG} deg): pointer runs need "
                "roll about the forward axis, known azimuths need tilted positions to separate the body alignment from "
                "the heading offset; add them, or fit without the body alignment")
    template, _, data, W, _, _ = args
    r, use = (np.asarray(x) for x in app._row_residuals(jnp.asarray(th), template, lay, data))
    Wn = np.asarray(W)
    rw = np.einsum("mij,mj->mi", Wn, r)
    n_res = int(use.sum()) + (1 if dip_mode == "prior" else 0)
    chi2_dof = float(np.sum(rw**2) / max(n_res - int(free.sum()), 1))
    z_dip = r[:, 2] * Wn[:, 2, 2]
    disturbed = [int(i) for i in np.flatnonzero(np.abs(z_dip) > app.DIP_OUTLIER_SD)]
    rms = lambda x: float(np.sqrt(np.mean(x**2))) if x.size else None
    in_run, has_az = use[:, 3], use[:, 5]
    residual_rms = {"acc_norm": rms(r[:, 0]), "mag_norm": rms(r[:, 1]), "dip_deg": rms(np.degrees(r[:, 2])),
                    "pointing_deg": rms(np.degrees(np.hypot(r[in_run, 3], r[in_run, 4]))),
                    "azimuth_deg": rms(np.degrees(r[has_az, 5]))}
    notes = list(notes)
    if not converged:
        notes.append("the compass fit did not converge (step limit or a singular system); the numbers are not a calibration")
    if disturbed:
        shown = ", ".join(str(i) for i in disturbed[:10]) + (" ..." if len(disturbed) > 10 else "")
        notes.append(f"{len(disturbed)} position(s) ({shown}) see a dip more than {app.DIP_OUTLIER_SD:g} sd from the rest: "
                     "a disturbed field (metal nearby) or a moving sensor; remove them and fit again")
    if chi2_dof > app.CHI2_LIMIT:
        notes.append(f"the residuals are {math.sqrt(chi2_dof):.2g} times their noise (chi2/dof {chi2_dof:.3g}): disturbed "
                     "positions, unmodelled errors (try nonlinear), or a noise sd that is too small")
    if warn:
        for n in notes:
            warnings.warn(n, RuntimeWarning, stacklevel=3)
    lay0 = dataclasses.replace(lay, n_runs=0)
    k = lay0.size
    th0, cov0 = jnp.asarray(th[:k]), jnp.asarray(cov[:k, :k])
    ga, gm = app._readings(c, grid_rotations())
    grid = np.asarray(app._heading_sd(th0, c, lay0, cov0, ga, gm))
    rows = np.asarray(app._heading_sd(th0, c, lay0, cov0, data.acc, data.mag))
    return app.CompassFit(
        compass=c, layout=lay, dip_mode=dip_mode, theta=np.asarray(th), cov=np.asarray(cov), names=names, run=np.asarray(run_idx),
        run_directions_deg=np.degrees(np.asarray(runs)), converged=bool(converged), method=method, strategy=strategy,
        steps=int(steps), n_positions=int(data.acc.shape[0]), noise_sd=noise, field_source=field_source,
        mounting=mounting, heading_sd_grid=grid, heading_sd_rows=rows, chi2_dof=chi2_dof, residual_rms=residual_rms,
        disturbed_positions=disturbed, per_sensor=per_sensor, warnings=notes, acc_raw=np.asarray(data.acc),
        mag_raw=np.asarray(data.mag))


def _sensor_record(sem, vector0, y, ref, sensor, units, method, converged, steps):
    ident = model.Params.identity()
    p0 = model.from_vector(vector0)
    f = lambda p, fn: float(fn(p, jnp.asarray(y), ref))
    return calibration_record(
        sensor=sensor, units=units, reference=ref, method=method, params=model.to_dict(sem),
        sigma_before=f(ident, model.sigma), sigma_after=f(sem, model.sigma),
        rmse_before=f(ident, model.norm_rmse), rmse_after=f(sem, model.norm_rmse), converged=converged,
        iterations=steps, n_positions=len(y), per_sensor_params=model.to_dict(p0), per_sensor_rmse=f(p0, model.norm_rmse))


def _rotation(v, P=None):
    R = np.asarray(cm.rotation_matrix(jnp.asarray(v)))
    return {"rotation_deg": [float(x) for x in np.degrees(np.asarray(v))],
            "matrix": (R if P is None else R @ np.asarray(P)).tolist()}


def to_json(fit, *, acc_units="mg", mag_units="mG", **extra) -> dict:
    """The compass JSON (`jaxcal.files.compass_json`) of a `CompassFit`."""
    c = fit.compass
    sd = fit.sd()
    k = dataclasses.replace(fit.layout, n_runs=0).size
    acc = _sensor_record(c.acc, fit.per_sensor["acc"], fit.acc_raw, float(c.gravity), "acc", acc_units, fit.method,
                         fit.converged, fit.steps)
    mag = _sensor_record(c.mag, fit.per_sensor["mag"], fit.mag_raw, float(c.field), "mag", mag_units, fit.method,
                         fit.converged, fit.steps)
    acc["crb_sd"] = {key: sd.get(f"acc.{n}") for key, n in zip(model.PARAM_KEYS, _SEM)}
    mag["crb_sd"] = {key: sd.get(f"mag.{n}") for key, n in zip(model.PARAM_KEYS, _SEM)}
    mag_to_acc = _rotation(c.mag_rotation, c.mag_mount)
    mag_to_acc.update({"mounting": fit.mounting["mag_to_acc_axes"], "mag_axes": fit.mounting["mag_axes"],
                       "sd_deg": [sd.get(f"mag_to_acc.r{a}") for a in "xyz"]})
    body = _rotation(c.body_rotation)
    body["matrix"] = np.asarray(cm.body_matrix(c)).tolist()
    body.update({"axes": fit.mounting["acc_axes"], "fitted": fit.layout.fit_body,
                 "observable": ["y", "z"] if fit.layout.fit_body else [],
                 "sd_deg": [None, sd.get("body.ry"), sd.get("body.rz")],
                 "heading_offset_deg": math.degrees(float(c.heading_offset)) if fit.layout.fit_offset else None,
                 "heading_offset_sd_deg": sd.get("heading_offset")})
    nonlinear = None
    if fit.layout.nonlinear:
        nonlinear = {"acc_cubic": np.asarray(c.acc_cubic).tolist(), "mag_cubic": np.asarray(c.mag_cubic).tolist(),
                     "form": "y + c * y**3 / reference**2, per axis, after the SEM"}
    diagnostics = {"chi2_dof": fit.chi2_dof, "residual_rms": fit.residual_rms, "noise_sd": fit.noise_sd,
                   "field_source": fit.field_source, "mounting": fit.mounting, "n_runs": fit.layout.n_runs,
                   "run_directions_deg": fit.run_directions_deg.tolist(), "dip_mode": fit.dip_mode,
                   "disturbed_positions": fit.disturbed_positions, "warnings": fit.warnings, "strategy": fit.strategy,
                   "steps": fit.steps, "sd": sd}
    return compass_record(
        acc=acc, mag=mag, mag_to_acc=mag_to_acc, body=body, dip_deg=math.degrees(float(c.dip)), field=float(c.field),
        nonlinear=nonlinear, heading_sd_deg={"rms": fit.heading_sd_rms, "max": fit.heading_sd_max,
                                             "p95_max": 1.96 * fit.heading_sd_max,
                                             "frame": "body" if fit.layout.fit_body else "accelerometer"},
        converged=fit.converged, method=fit.method, n_positions=fit.n_positions, diagnostics=diagnostics,
        covariance={"names": fit.names[:k], "matrix": np.asarray(fit.cov[:k, :k]).tolist(),
                    "units": "normalised: angles and rotations in rad, biases / reference"},
        gravity=float(c.gravity), **extra)


_SEM = ("alpha_yx", "alpha_zx", "alpha_zy", "sf_x", "sf_y", "sf_z", "b_x", "b_y", "b_z")
