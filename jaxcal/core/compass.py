"""The compass as one system: both sensor error models, the rotations between the triads and
the body, the local field's dip and magnitude, and optional cubic terms (issue 15).

    a_p = SEM_acc(a_raw) (+ c_a · a_p³ / g²)                  accelerometer frame
    m_p = R(ω) · P · (SEM_mag(m_raw) (+ c_m · m_p³ / F²))      magnetometer, in the acc frame
    v_body = R(β) · A · v_p                                  body frame (x fwd, y right, z down)

* `SEM_*` is `jaxcal.core.model.apply` (T · SF · (y − b), nine parameters each). Its
  lower-triangular T fixes each calibrated frame to its own sensor's x axis and x–y plane,
  so the two calibrated frames differ by a small rotation that no per-sensor fit can see.
* `P` (`mag_mount`) is the 90° mounting of the magnetometer's axes against the
  accelerometer's (a signed permutation, acc = P · mag; found by mounting detection);
  `ω` (`mag_rotation`) is the small rotation vector (radians) that is left. All three
  components are observable from the dip constraint: a rotation δω changes the angle
  between gravity and the field by δω · (m̂ × ĝ), and m̂ × ĝ (east in the body frame)
  sweeps every body direction as the attitude changes.
* `A` (`acc_axes`) is the user's sensor-to-body mapping (`--axes`), `β` (`body_rotation`)
  the small rotation vector (radians, body axes) of the mounting error. Only its y and z
  components are observable: pointer runs and known azimuths see the direction of the
  forward axis (pitch and heading), and a rotation about the forward axis itself moves
  neither. Estimation holds β_x at 0 (the roll reference is the accelerometer's frame).
* `dip` (radians, positive down) is the angle between the horizontal and the field; the
  angle between calibrated gravity and the calibrated field is the same at every static
  position. `field` and `gravity` are the magnitudes the norms are held to. The field
  magnitude and the magnetometer's scale factors are not separately observable (scaling
  both leaves every direction unchanged): with an unknown field it is fixed to the data's
  median magnitude and only directions are meaningful.
* `heading_offset` (radians) is added to the magnetic heading; known azimuths determine it
  (it then includes the declination).

Pure JAX, one unit; `jax.vmap` over a `Compass` whose leaves carry a unit axis.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import model, tilt


class Compass(eqx.Module):
    """All compass parameters of one unit (a pytree). Angles in radians; `acc_axes` and
    `mag_mount` are signed permutation matrices (not estimated)."""

    acc: model.Params
    mag: model.Params
    mag_rotation: Float[Array, "3"]
    body_rotation: Float[Array, "3"]
    dip: Float[Array, ""]
    field: Float[Array, ""]
    gravity: Float[Array, ""]
    heading_offset: Float[Array, ""]
    acc_cubic: Float[Array, "3"]
    mag_cubic: Float[Array, "3"]
    acc_axes: Float[Array, "3 3"]
    mag_mount: Float[Array, "3 3"]

    def __init__(self, acc, mag, *, mag_rotation=(0.0, 0.0, 0.0), body_rotation=(0.0, 0.0, 0.0), dip=0.0,
                 field=1.0, gravity=1.0, heading_offset=0.0, acc_cubic=(0.0, 0.0, 0.0),
                 mag_cubic=(0.0, 0.0, 0.0), acc_axes=None, mag_mount=None):
        f = lambda x: jnp.asarray(x, dtype=float)
        self.acc, self.mag = acc, mag
        self.mag_rotation, self.body_rotation = f(mag_rotation), f(body_rotation)
        self.dip, self.field, self.gravity, self.heading_offset = f(dip), f(field), f(gravity), f(heading_offset)
        self.acc_cubic, self.mag_cubic = f(acc_cubic), f(mag_cubic)
        self.acc_axes = jnp.eye(3) if acc_axes is None else f(acc_axes)
        self.mag_mount = jnp.eye(3) if mag_mount is None else f(mag_mount)


def skew(v):
    """[v]ₓ, the cross-product matrix: skew(v) @ u = v × u."""
    z = jnp.zeros_like(v[0])
    return jnp.array([[z, -v[2], v[1]], [v[2], z, -v[0]], [-v[1], v[0], z]])


def rotation_matrix(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Exact rotation of rotation vector `v` (radians), Rodrigues' formula; smooth at 0 (the
    series below 1e-4 rad keeps the derivatives finite where |v| → 0)."""
    t2 = jnp.sum(v * v)
    small = t2 < 1e-8
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2s)
    K = skew(v)
    return jnp.eye(3) + a * K + b * (K @ K)


def _cubic(y, c, ref):
    return y + c * y**3 / ref**2


def _uncubic(p, c, ref):
    # Inverse of y + c·y³/ref² by fixed-point iteration (c is 1e-3 at most: a few steps).
    y = p
    for _ in range(4):
        y = p - c * y**3 / ref**2
    return y


def acc_frame(c: Compass, acc_raw):
    """Calibrated specific force in the accelerometer's frame."""
    return _cubic(model.apply(c.acc, acc_raw), c.acc_cubic, c.gravity)


def mag_platform(c: Compass, mag_raw):
    """Calibrated field in the magnetometer's own frame (before the rotation to the acc)."""
    return _cubic(model.apply(c.mag, mag_raw), c.mag_cubic, c.field)


def mag_to_acc(c: Compass):
    """R(ω) · P: the magnetometer's calibrated frame to the accelerometer's."""
    return rotation_matrix(c.mag_rotation) @ c.mag_mount


def mag_frame(c: Compass, mag_raw):
    """Calibrated field in the accelerometer's frame."""
    return mag_platform(c, mag_raw) @ mag_to_acc(c).T


def body_matrix(c: Compass):
    """R(β) · A: the accelerometer's calibrated frame to the body frame."""
    return rotation_matrix(c.body_rotation) @ c.acc_axes


def body_vectors(c: Compass, acc_raw, mag_raw):
    """Calibrated specific force and field in the body frame."""
    B = body_matrix(c)
    return acc_frame(c, acc_raw) @ B.T, mag_frame(c, mag_raw) @ B.T


def attitude(c: Compass, acc_raw, mag_raw, declination_deg=0.0):
    """Pitch, roll, heading (degrees) of raw readings (..., 3): the equations of
    `jaxcal.core.tilt` on the compass's body vectors; the heading offset and
    `declination_deg` are added. NaN where undefined."""
    a_b, m_b = body_vectors(c, acc_raw, mag_raw)
    return tilt.attitude_vector(a_b, m_b, declination_deg + jnp.degrees(c.heading_offset))


def dip_angles(c: Compass, acc_raw, mag_raw):
    """The field's inclination seen at each position (radians): the angle between the
    calibrated field and the horizontal plane of calibrated gravity."""
    down = -acc_frame(c, acc_raw)
    m = mag_frame(c, mag_raw)
    return jnp.arctan2(jnp.sum(down * m, axis=-1), jnp.linalg.norm(jnp.cross(down, m), axis=-1))


def norm_residuals(c: Compass, acc_raw, mag_raw):
    """|a_p| − g and |m_p| − F per position (input units)."""
    return (jnp.linalg.norm(acc_frame(c, acc_raw), axis=-1) - c.gravity,
            jnp.linalg.norm(mag_platform(c, mag_raw), axis=-1) - c.field)


def dip_residuals(c: Compass, acc_raw, mag_raw):
    """Seen inclination minus the compass's `dip` (radians)."""
    return dip_angles(c, acc_raw, mag_raw) - c.dip


def wrap_pi(x):
    """An angle difference (radians) folded into (−π, π]."""
    return jnp.arctan2(jnp.sin(x), jnp.cos(x))


def readings(c: Compass, C):
    """The raw readings this compass gives at body-to-navigation rotations `C` (n, 3, 3),
    the navigation frame magnetic north-east-down (the heading offset is not applied):
    the inverse of the model, for predicting the heading error at chosen attitudes."""
    g_n = jnp.array([0.0, 0.0, -1.0]) * c.gravity
    m_n = c.field * jnp.stack([jnp.cos(c.dip), 0.0, jnp.sin(c.dip)])
    B = body_matrix(c)
    a_p = jnp.einsum("nji,j->ni", C, g_n) @ B  # Bᵀ Cᵀ g
    m_p = jnp.einsum("nji,j->ni", C, m_n) @ B @ mag_to_acc(c)
    acc = model.invert(c.acc, _uncubic(a_p, c.acc_cubic, c.gravity))
    mag = model.invert(c.mag, _uncubic(m_p, c.mag_cubic, c.field))
    return acc, mag


def euler_rotation(yaw_deg, pitch_deg, roll_deg):
    """Body-to-navigation rotations Rz(yaw)·Ry(pitch)·Rx(roll) (n, 3, 3) of angles (n,) in
    degrees (the simulator's convention)."""
    y, p, r = (jnp.radians(jnp.asarray(a, dtype=float)) for a in (yaw_deg, pitch_deg, roll_deg))
    cy, sy, cp, sp, cr, sr = jnp.cos(y), jnp.sin(y), jnp.cos(p), jnp.sin(p), jnp.cos(r), jnp.sin(r)
    rows = [jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            jnp.stack([-sp, cp * sr, cp * cr], -1)]
    return jnp.stack(rows, -2)
