"""The compass fit as a least-squares problem: which parameters are free (`Layout`), the
parameter vector (`pack`, `unpack`), the noise-weighted residuals, their covariance and the
heading error it implies. Pure JAX; the host side is `jaxcal.apps.compass`.

Every position gives up to six residuals:

    0  |a_p| − g                          (accelerometer norm)
    1  |m_p| − F                          (magnetometer norm)
    2  dip_i − dip                        (angle between gravity and the field)
    3  pitch_i − pitch_run                (a pointer run: the forward axis held fixed …
    4  (heading_i − heading_run)·cos pitch_run   … while rolling about it)
    5  heading_i + offset − azimuth_i     (a known azimuth)

They are weighted by their noise: the covariance of the six is J_y Σ_y J_yᵀ with J_y their
derivative in the position's raw readings and Σ_y the readings' noise (plus the azimuth
reference's), evaluated once at the start (`whitening`) and held through the solve, so that
the weighted residuals have unit variance and the Gauss–Newton matrix is the Fisher
information (the CRB). Rows 3–5 are zero where they do not apply.

The vector θ is normalised so that one tolerance fits: SEM angles (rad), scale factors,
biases / reference, rotation vectors (rad), dip (rad), offset (rad), cubic coefficients,
and two angles (pitch, heading; rad) per pointer run (nuisance parameters).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _linalg
from . import compass as cm
from . import model

#: The dip modes of `jaxcal.apps.compass.fit_compass` (held, free, or free with a prior).
DIP_MODES = ("free", "fixed", "prior")
N_ROW = 6
SEM_NAMES = ("alpha_yx", "alpha_zx", "alpha_zy", "sf_x", "sf_y", "sf_z", "b_x", "b_y", "b_z")


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which parameters are free (static: part of the jit key).

    `fit_sems=False` holds both SEMs (the second step of the two-step strategy)."""

    fit_sems: bool = True
    fit_rotation: bool = True
    fit_body: bool = False
    fit_offset: bool = False
    nonlinear: bool = False
    n_runs: int = 0

    def blocks(self):
        out = []
        if self.fit_sems:
            out += [("acc", 9), ("mag", 9)]
        if self.fit_rotation:
            out.append(("mag_rotation", 3))
        if self.fit_body:
            out.append(("body", 2))
        # The dip is always in θ: a fixed dip is held (`free`), a prior is a weighted
        # residual, so the three dip modes share one compiled solve.
        out.append(("dip", 1))
        if self.fit_offset:
            out.append(("offset", 1))
        if self.nonlinear:
            out += [("acc_cubic", 3), ("mag_cubic", 3)]
        if self.n_runs:
            out.append(("runs", 2 * self.n_runs))
        return out

    def names(self) -> list[str]:
        sub = {"acc": [f"acc.{n}" for n in SEM_NAMES], "mag": [f"mag.{n}" for n in SEM_NAMES],
               "mag_rotation": ["mag_to_acc.rx", "mag_to_acc.ry", "mag_to_acc.rz"],
               "body": ["body.ry", "body.rz"], "dip": ["dip"], "offset": ["heading_offset"],
               "acc_cubic": ["acc.c_x", "acc.c_y", "acc.c_z"], "mag_cubic": ["mag.c_x", "mag.c_y", "mag.c_z"],
               "runs": [f"run{k}.{a}" for k in range(self.n_runs) for a in ("pitch", "heading")]}
        return [n for b, _ in self.blocks() for n in sub[b]]

    @property
    def size(self) -> int:
        return sum(n for _, n in self.blocks())


def _sem_to_u(p: model.Params, ref):
    v = model.to_vector(p)
    return jnp.concatenate([v[:6], v[6:] / ref])


def _u_to_sem(u, ref):
    return model.from_vector(jnp.concatenate([u[:6], u[6:] * ref]))


def pack(c: cm.Compass, runs, layout: Layout):
    """θ of a compass and its runs' (pitch, heading) (n_runs, 2)."""
    parts = []
    for b, _ in layout.blocks():
        parts.append({"acc": lambda: _sem_to_u(c.acc, c.gravity), "mag": lambda: _sem_to_u(c.mag, c.field),
                      "mag_rotation": lambda: c.mag_rotation, "body": lambda: c.body_rotation[1:],
                      "dip": lambda: c.dip[None], "offset": lambda: c.heading_offset[None],
                      "acc_cubic": lambda: c.acc_cubic, "mag_cubic": lambda: c.mag_cubic,
                      "runs": lambda: jnp.ravel(runs)}[b]())
    return jnp.concatenate(parts) if parts else jnp.zeros(0)


def unpack(theta, template: cm.Compass, layout: Layout):
    """(compass, runs (n_runs, 2)) of θ; what θ does not hold comes from `template`."""
    kw, i, runs = {}, 0, jnp.zeros((layout.n_runs, 2))
    acc, mag = template.acc, template.mag
    for b, n in layout.blocks():
        t = theta[i:i + n]
        i += n
        if b == "acc":
            acc = _u_to_sem(t, template.gravity)
        elif b == "mag":
            mag = _u_to_sem(t, template.field)
        elif b == "mag_rotation":
            kw["mag_rotation"] = t
        elif b == "body":
            kw["body_rotation"] = jnp.concatenate([jnp.zeros(1), t])
        elif b == "dip":
            kw["dip"] = t[0]
        elif b == "offset":
            kw["heading_offset"] = t[0]
        elif b in ("acc_cubic", "mag_cubic"):
            kw[b] = t
        else:
            runs = t.reshape(layout.n_runs, 2)
    c = dataclasses.replace(template, acc=acc, mag=mag, **kw)
    return c, runs


class Data(NamedTuple):
    """One unit's positions. `run` (m,) int, −1 outside a run; `azimuth` (m,) radians,
    used where `has_azimuth`; `noise` (2,) per-axis sd of one position's acc and mag
    reading; `azimuth_sd` radians; `dip_prior` (value rad, 1 / sd rad; 0: no prior)."""

    acc: jax.Array
    mag: jax.Array
    run: jax.Array
    azimuth: jax.Array
    has_azimuth: jax.Array
    noise: jax.Array
    azimuth_sd: jax.Array
    dip_prior: jax.Array
    kinds: jax.Array  # (6,) bool: which of the six residuals are used at all


def _row(c: cm.Compass, runs, a, m, run, az, has_az, kinds):
    """The six residuals of one position (unmasked) and which apply."""
    a_p = cm.acc_frame(c, a)
    m_w = cm.mag_platform(c, m)
    m_p = m_w @ cm.mag_to_acc(c).T
    down = -a_p
    dip = jnp.arctan2(down @ m_p, jnp.linalg.norm(jnp.cross(down, m_p)))
    B = cm.body_matrix(c)
    pitch, _, head = cm.tilt.attitude_vector(B @ a_p, B @ m_p)
    p, h = jnp.radians(pitch), jnp.radians(head)
    in_run = run >= 0
    rp = runs[jnp.maximum(run, 0)] if runs.shape[0] else jnp.zeros(2)
    r = jnp.stack([jnp.linalg.norm(a_p) - c.gravity, jnp.linalg.norm(m_w) - c.field, dip - c.dip,
                   p - rp[0], cm.wrap_pi(h - rp[1]) * jnp.cos(rp[0]), cm.wrap_pi(h + c.heading_offset - az)])
    use = jnp.stack([True, True, True, in_run, in_run, has_az]) & kinds
    return jnp.where(use, r, 0.0), use


def row_residuals(theta, template, layout: Layout, data: Data):
    """Unweighted residuals (m, 6) and their mask (m, 6)."""
    c, runs = unpack(theta, template, layout)
    return jax.vmap(lambda a, m, r, z, h: _row(c, runs, a, m, r, z, h, data.kinds))(
        data.acc, data.mag, data.run, data.azimuth, data.has_azimuth)


def whitening(theta, template, layout: Layout, data: Data):
    """W (m, 6, 6), the inverse Cholesky factor of each position's residual covariance at θ
    (identity on the residuals that do not apply)."""
    c, runs = unpack(theta, template, layout)
    var = jnp.concatenate([jnp.full(3, data.noise[0] ** 2), jnp.full(3, data.noise[1] ** 2)])

    def one(a, m, run, az, has_az):
        f = lambda am: _row(c, runs, am[:3], am[3:], run, az, has_az, data.kinds)
        J, use = jax.jacfwd(f, has_aux=True)(jnp.concatenate([a, m]))
        S = (J * var) @ J.T + jnp.diag(jnp.where(use, 0.0, 1.0).at[5].add(data.azimuth_sd**2 * has_az))
        D = use.astype(float)
        S = S * D[:, None] * D[None, :] + jnp.diag(1.0 - D)
        # Written out (`_linalg`), not LAPACK: one call per position per unit was 2/3 of
        # this function's time, and it runs at every stage's start.
        return _linalg.solve_lower(_linalg.cholesky(S), jnp.eye(N_ROW, dtype=S.dtype))

    return jax.vmap(one)(data.acc, data.mag, data.run, data.azimuth, data.has_azimuth)


def residuals(theta, args):
    """The weighted residuals, flat: (m·6,) and the dip prior's (0 without a prior).
    `args` = (template, layout, data, W, free, anchor): an optimistix residual function.
    Where `free` (p,) is False the parameter is held at `anchor` (its Jacobian column is
    zero), so the stages of a fit share one compiled solve."""
    template, layout, data, W, free, anchor = args
    theta = jnp.where(free, theta, anchor)
    r, _ = row_residuals(theta, template, layout, data)
    w = jnp.einsum("mij,mj->mi", W, r).ravel()
    c, _ = unpack(theta, template, layout)
    return jnp.concatenate([w, ((c.dip - data.dip_prior[0]) * data.dip_prior[1])[None]])


def information(theta, args):
    """JᵀJ of the weighted residuals: the Fisher information of the free parameters of θ
    (p, p; zero rows and columns for the held ones)."""
    J = jax.jacfwd(residuals)(theta, args)
    return J.T @ J


def covariance(theta, args):
    """The Gauss–Newton (CRB) covariance of θ, by a scaled inverse (the information mixes
    radians with normalised biases); zero for the parameters `args` holds."""
    free = args[4]
    F = information(theta, args)
    F = F + jnp.diag(jnp.where(free, 0.0, 1.0))
    d = jnp.sqrt(jnp.diagonal(F))
    d = jnp.where(d > 0, d, 1.0)
    cov = jnp.linalg.inv(F / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])
    return cov * (free[:, None] & free[None, :])


def heading_sd(theta, template, layout: Layout, cov, acc_raw, mag_raw):
    """Predicted sd (degrees) of the heading of readings (n, 3) from the parameters'
    covariance `cov` (first order).

    The heading's derivative in θ is taken as the chain rule's two factors: the body
    vectors' (six per row, cheap: the SEMs and rotations) in every parameter, and the
    heading's in those six numbers, so that the attitude's trigonometry sees six tangents
    a row rather than one per parameter (half the time over the report's grid of 144
    attitudes: 0.39 → 0.19 ms a unit)."""

    def vectors(t):  # ((body vectors, offset), body vectors): the value comes out with the Jacobian
        c = unpack(t, template, layout)[0]
        v = jnp.concatenate(cm.body_vectors(c, acc_raw, mag_raw), axis=-1)
        return (v, jnp.degrees(c.heading_offset)), v

    (Jv, Jo), v = jax.jacfwd(vectors, has_aux=True)(theta)  # (n, 6, p), (p,); v (n, 6)
    Jh = jax.vmap(jax.jacfwd(lambda x: cm.tilt.attitude_vector(x[:3], x[3:])[2]))(v)  # (n, 6)
    J = jnp.einsum("nk,nkp->np", Jh, Jv) + Jo
    return jnp.sqrt(jnp.sum((J @ cov) * J, axis=1))


def free_mask(layout: Layout, blocks) -> jax.Array:
    """(p,) bool: True on the parameters of the named `Layout.blocks` (e.g. {"mag_rotation", "dip"})."""
    return jnp.concatenate([jnp.full(n, b in blocks) for b, n in layout.blocks()])


#: The residual kinds (rows of `Data.kinds`): norms and dip only, or everything.
KINDS_DIP = (True, True, True, False, False, False)
KINDS_ALL = (True,) * N_ROW
