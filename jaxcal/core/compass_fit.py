"""The compass fit of one unit as a traced function: the compass counterpart of
`jaxcal.fit` (issue 19), and the pure body of the compass batch (`apps.compass_batch`).

    sol = fit_unit(acc, mag, noise, field, azimuth, data0, layout, "joint", solver, 256, gravity, None, A, P)
    sol.compass, sol.converged                           # a `Compass`, every stage converged

The stages are those of `jaxcal.apps.compass.fit_compass`: the rotation between the triads
and the dip with both SEMs held (norms and dip only), then the rest (body alignment, runs,
heading offset) with the SEMs held — the two-step answer — then, for `joint`, everything at
once. Each stage is a weighted least-squares problem whose weights (`compass_problem.
whitening`) are computed at its start and held.

**Derivatives.** Each stage's value is an optimum θ*(p) of F(θ, p) = ½‖r(θ; p)‖², where p
is everything the stage is given (the start, which also sets the weights and the held
parameters, and the data). So, as in `jaxcal.fit`, the derivative is the implicit-function
derivative at the optimum, dθ* = −H⁻¹ ∂∇θF/∂p · dp on the free parameters (H the exact
Hessian), and dθ* = d(start) on the held ones; it is not the derivative of the solver's
iterations. The per-sensor fits that start it all are `jaxcal.fit`, and what joins the
stages (the dip's start, the runs' mean directions, the noise estimate) are ordinary
functions. The chain is the derivative of the whole computation; a stage that did not
converge makes it NaN, never an optimum-style number at a point that is not an optimum.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import compass as cm
from . import compass_problem as cp
from . import diagnostics as dg
from . import model
from . import status as st
from .fit import fit


class CompassSolved(NamedTuple):
    """The traced compass fit of one unit (a leading unit axis under vmap)."""

    compass: cm.Compass  # every parameter; what the layout does not fit is the template's
    runs: jax.Array  # (n_runs, 2) pitch and heading (rad) of each pointer run's forward axis
    theta: jax.Array  # the normalised vector of `compass_problem.Layout` (runs last)
    converged: jax.Array  # bool: both per-sensor fits and every stage converged
    steps: jax.Array  # solver steps over the stages
    noise: jax.Array  # (2,) the per-axis noise sds of one acc and one mag position the weights used
    acc_alone: jax.Array  # (9,) the accelerometer's own fit (`jaxcal.fit`), model units
    mag_alone: jax.Array  # (9,) the magnetometer's own fit
    dip_spread_deg: jax.Array  # sd of the dip seen with the per-sensor fits and the given mounting


def stage_layout(layout: cp.Layout, blocks) -> cp.Layout:
    """The smallest layout that holds `blocks`: the stages with the SEMs held solve only for
    what is free (4 or 10 parameters, not 28), so each step's Jacobian pushes that many
    tangents. The iterates are those of the full layout with the rest held (its columns
    are zero there and its steps 0); `fit_compass` solves the full layout."""
    return dataclasses.replace(layout, fit_sems="acc" in blocks, nonlinear="acc_cubic" in blocks and layout.nonlinear,
                               fit_body="body" in blocks and layout.fit_body,
                               fit_offset="offset" in blocks and layout.fit_offset,
                               n_runs=layout.n_runs if "runs" in blocks else 0)


def _args(c0, runs0, data, layout, free):
    th0 = cp.pack(c0, runs0, layout)
    W = cp.whitening(th0, c0, layout, data)
    return th0, (c0, layout, data, W, free, th0)


def _objective(theta, args):
    r = cp.residuals(theta, args)
    return 0.5 * jnp.sum(r * r)


def least_squares(solver, theta0, args, max_steps):
    """One stage's solver call (optimistix): (θ, converged, steps)."""
    sol = optx.least_squares(cp.residuals, solver, theta0, args, max_steps=max_steps, throw=False)
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return sol.value, ok, sol.stats["num_steps"]


def _optimum(solver, max_steps, layout, free, c0, runs0, data):
    """(θ*, converged, steps) of one stage, with the implicit-function derivative."""

    @jax.custom_jvp
    def optimum(c0, runs0, data):
        th0, args = _args(c0, runs0, data, layout, free)
        theta, ok, steps = least_squares(solver, th0, args, max_steps)
        return jnp.where(free, theta, th0), ok, steps

    @optimum.defjvp
    def _jvp(primals, tangents):
        c0, runs0, data = primals
        theta, ok, steps = out = optimum(*primals)  # through the rule again when differentiated twice

        def gradient(c0, runs0, data):  # ∇θF at the optimum, as a function of what the stage is given
            return jax.grad(_objective)(theta, _args(c0, runs0, data, layout, free)[1])

        _, dg_ = jax.jvp(gradient, primals, tangents)
        H = jax.hessian(_objective)(theta, _args(c0, runs0, data, layout, free)[1])
        # Held parameters have zero rows and columns: solve on the free ones only.
        both = free[:, None] & free[None, :]
        H = jnp.where(both, H, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
        du = -jnp.linalg.solve(H, jnp.where(free, dg_, 0.0))
        _, dth0 = jax.jvp(lambda c, r: cp.pack(c, r, layout), (c0, runs0), (tangents[0], tangents[1]))
        # NaN as a factor (a tangent rule stays linear, so reverse mode keeps it).
        dtheta = jnp.where(free, du, dth0) * jnp.where(ok, 1.0, jnp.nan)
        zero = [np.zeros(jnp.shape(x), dtype=jax.dtypes.float0) for x in (ok, steps)]
        return out, (dtheta, *zero)

    return optimum(c0, runs0, data)


def stage(solver, max_steps, c0, runs0, layout: cp.Layout, data: cp.Data, blocks, kinds):
    """One stage: the parameters of `blocks` fitted with the others held at `c0`, on the
    residual `kinds`. Returns (compass, runs, converged, steps)."""
    data = data._replace(kinds=jnp.asarray(kinds))
    layout = stage_layout(layout, blocks)
    if not layout.n_runs:
        runs0 = jnp.zeros((0, 2))
    # numpy, not a traced constant: the tangent rule closes over it
    free = np.concatenate([np.full(n, b in blocks) for b, n in layout.blocks()])
    theta, ok, steps = _optimum(solver, max_steps, layout, free, c0, runs0, data)
    c, runs = cp.unpack(theta, c0, layout)
    return c, runs, ok, steps


def circular_mean(x, w):
    """The mean direction (radians) of angles `x` with weights `w`."""
    return jnp.arctan2(jnp.sum(w * jnp.sin(x)), jnp.sum(w * jnp.cos(x)))


def fit_unit(acc, mag, noise, field, azimuth, data0: cp.Data, layout: cp.Layout, strategy: str, solver,
             max_steps: int, gravity, dip0, A, P) -> CompassSolved:
    """One unit's compass fit, pure JAX (see the module docstring).

    `acc`, `mag` (m, 3) raw readings; `noise` (2,) per-axis sds of one position, NaN: each
    estimated from its sensor's own fit; `field`, `gravity` the magnitudes; `azimuth` (m,)
    radians where `data0.has_azimuth`; `data0` the positions structure (runs, which rows
    have azimuths, their sd, the kinds); `layout` what is fitted; `strategy` `joint` or
    `two-step`; `solver` an optimistix least-squares solver; `dip0` a fixed dip (radians)
    or None (free); `A` the accelerometer's sensor-to-body matrix, `P` the magnetometer's
    mounting (acc = P · mag)."""
    fa, fm = fit(acc, gravity, "lm"), fit(mag, field, "lm")
    va, vm = fa.vector, fm.vector
    pa, pm = model.from_vector(va), model.from_vector(vm)
    noise = jnp.where(jnp.isnan(noise), jnp.stack([dg.noise_sd_estimate(va, acc, gravity),
                                                   dg.noise_sd_estimate(vm, mag, field)]), noise)
    data = data0._replace(acc=acc, mag=mag, noise=noise, azimuth=azimuth)
    conv = st.code(st.Status.converged)
    ok = jnp.all(jnp.isfinite(va)) & jnp.all(jnp.isfinite(vm)) & (fa.status == conv) & (fm.status == conv)
    c = cm.Compass(pa, pm, field=field, gravity=gravity, acc_axes=A, mag_mount=P)
    spread = jnp.std(jnp.degrees(cm.dip_angles(c, acc, mag)))
    fixed = dip0 is not None
    c = dataclasses.replace(c, dip=dip0 if fixed else jnp.mean(cm.dip_angles(c, acc, mag)))
    n = layout.n_runs
    dip_blocks = {"mag_rotation"} | (set() if fixed else {"dip"})
    every = {b for b, _ in layout.blocks()} - ({"dip"} if fixed else set())
    c, _, ok1, n1 = stage(solver, max_steps, c, jnp.zeros((n, 2)), layout, data, dip_blocks, cp.KINDS_DIP)
    pitch, _, head = cm.attitude(c, acc, mag)
    p, h = jnp.radians(pitch), jnp.radians(head)
    onehot = (data.run[None, :] == jnp.arange(n)[:, None]).astype(float)  # (n, m)
    runs0 = jnp.stack([onehot @ p / jnp.sum(onehot, 1), jax.vmap(lambda w: circular_mean(h, w))(onehot)], -1) \
        if n else jnp.zeros((0, 2))
    if layout.fit_offset:
        c = dataclasses.replace(c, heading_offset=circular_mean(data.azimuth - h, data.has_azimuth.astype(float)))
    c, runs, ok2, n2 = stage(solver, max_steps, c, runs0, layout, data, dip_blocks | {"body", "offset", "runs"},
                             cp.KINDS_ALL)
    ok = ok & ok1 & ok2
    steps = n1 + n2
    if strategy == "joint":
        c, runs, ok3, n3 = stage(solver, max_steps, c, runs, layout, data, every, cp.KINDS_ALL)
        ok, steps = ok & ok3, steps + n3
    return CompassSolved(c, runs, cp.pack(c, runs, layout), ok, steps, noise, va, vm, spread)
