"""The tilt and tilt-compensated heading equations, pure JAX (traced; vmap and grad see
through them). `jaxcal.apps.heading` (the host-side `attitude`) and `jaxcal.core.compass`
both call these; nothing else re-derives them.

Body frame x forward, y right, z down; the accelerometer measures specific force (a level
unit reads about −1 g on z); pitch positive nose-up, roll positive right side down, heading
clockwise from north in [0, 360) degrees of the forward (body x) axis; declination positive
east is added. The vector form: down = −a/|a|, east = down × m (normalised),
north = east × down, heading of body x = atan2(x·east, x·north) + D.

`attitude_paper` is the paper's eqs. 2–3 with eq. 4 corrected, for a sensor frame x left,
y forward, z down (see `jaxcal.apps.heading`). Degenerate input gives NaN.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import model  # noqa: F401  (switches on float64)

# Below these relative sizes an angle is not defined by the data.
_EPS = 1e-9


def _wrap360(deg):
    # jnp.mod(-1e-15, 360.0) rounds to 360.0: fold that back so headings stay in [0, 360).
    # The fold subtracts 360 rather than substituting a constant 0: the value is the same
    # (0.0 exactly) but the derivative stays 1, so a heading's sensitivities (the predicted
    # heading sd) do not vanish where the heading is a rounding error below 0.
    w = jnp.mod(deg, 360.0)
    return jnp.where(w >= 360.0, w - 360.0, w)


def attitude_vector(acc_b, mag_b, declination_deg=0.0):
    """Pitch, roll, heading (degrees) of body vectors (body frame x fwd, y right, z down).

    Pure JAX, batched over leading axes. NaN where undefined."""
    acc_b = jnp.asarray(acc_b, dtype=float)
    mag_b = jnp.asarray(mag_b, dtype=float)
    na = jnp.linalg.norm(acc_b, axis=-1, keepdims=True)
    nm = jnp.linalg.norm(mag_b, axis=-1, keepdims=True)
    ok_acc = na[..., 0] > 0
    ok = ok_acc & (nm[..., 0] > 0)
    down = -acc_b / jnp.where(na > 0, na, 1.0)
    m_hat = mag_b / jnp.where(nm > 0, nm, 1.0)
    east = jnp.cross(down, m_hat)
    ne = jnp.linalg.norm(east, axis=-1, keepdims=True)
    ok_field = ne[..., 0] > _EPS
    east = east / jnp.where(ne > _EPS, ne, 1.0)
    north = jnp.cross(east, down)
    # Forward axis is body x: its components along east and north.
    fe, fn = east[..., 0], north[..., 0]
    ok_fwd = jnp.hypot(fe, fn) > _EPS
    psi = _wrap360(jnp.degrees(jnp.arctan2(fe, fn)) + declination_deg)
    # Tilt: down = (−sin θ, cos θ sin φ, cos θ cos φ).
    horiz = jnp.hypot(down[..., 1], down[..., 2])
    pitch = jnp.degrees(jnp.arctan2(-down[..., 0], horiz))
    roll = jnp.degrees(jnp.arctan2(down[..., 1], down[..., 2]))
    nan = jnp.nan
    # Tilt needs only the accelerometer: a dead magnetometer leaves pitch and roll defined.
    pitch = jnp.where(ok_acc, pitch, nan)
    roll = jnp.where(ok_acc & (horiz > _EPS), roll, nan)
    psi = jnp.where(ok & ok_field & ok_fwd, psi, nan)
    return pitch, roll, psi


def attitude_paper(acc_s, mag_s, declination_deg=0.0):
    """The paper's eqs. 2–3 and the corrected eq. 4, on sensor vectors in the paper's frame
    (x left, y forward, z down). Returns pitch (nose-up positive, i.e. −θ of eq. 2), roll
    and heading in degrees. Pure JAX."""
    acc_s = jnp.asarray(acc_s, dtype=float)
    mag_s = jnp.asarray(mag_s, dtype=float)
    ax, ay, az = acc_s[..., 0], acc_s[..., 1], acc_s[..., 2]
    mx, my, mz = mag_s[..., 0], mag_s[..., 1], mag_s[..., 2]
    horiz = jnp.hypot(ax, az)
    theta = jnp.arctan2(-ay, horiz)  # eq. 2 (positive nose-down)
    phi = jnp.arctan2(ax, -az)  # eq. 3
    num = mx * jnp.cos(phi) + mz * jnp.sin(phi)
    den = my * jnp.cos(theta) + mx * jnp.sin(phi) * jnp.sin(theta) - mz * jnp.cos(phi) * jnp.sin(theta)
    psi = _wrap360(jnp.degrees(jnp.arctan2(num, den)) + declination_deg)  # corrected eq. 4
    na = jnp.linalg.norm(acc_s, axis=-1)
    nm = jnp.linalg.norm(mag_s, axis=-1)
    ok_acc = na > 0
    ok = ok_acc & (nm > 0)
    # The same degeneracy tests as the vector form, so both give NaN in the same cases.
    cross = jnp.linalg.norm(jnp.cross(acc_s, mag_s), axis=-1) / jnp.where(ok, na * nm, 1.0)
    ok_field = cross > _EPS
    ok_fwd = horiz / jnp.where(na > 0, na, 1.0) > _EPS
    nan = jnp.nan
    pitch = jnp.where(ok_acc, -jnp.degrees(theta), nan)
    roll = jnp.where(ok_acc & ok_fwd, jnp.degrees(phi), nan)
    psi = jnp.where(ok & ok_field & ok_fwd, psi, nan)
    return pitch, roll, psi
