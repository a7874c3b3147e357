"""Tilt and tilt-compensated heading from an accelerometer and a magnetometer vector.

Conventions (the default, `ned`):

* body frame x forward, y right, z down;
* the accelerometer measures **specific force**, so a level unit reads about −1 g on z;
* pitch θ positive nose-up, roll φ positive right side down, heading ψ in [0, 360)
  degrees, clockwise from north, of the forward (body x) axis;
* declination D positive east: ψ = magnetic heading + D.

Sensor axes are mapped onto the body axes with a string `+X+Y+Z`: for each body axis X, Y,
Z in turn, the signed sensor axis that points along it. `-Y+X+Z` says body x (forward) is
sensor −y, body y (right) is sensor +x, body z (down) is sensor +z.

The vector form used here is convention-free: down = −a/|a|, east = down × m (normalised),
north = east × down, heading of body x = atan2(x·east, x·north) + D.

The `paper` convention is the paper's eqs. 2–3 with eq. 4 corrected (the printed eq. 4
contradicts eqs. 2–3; see README). Eqs. 2–3 hold for a sensor frame x left, y forward,
z down; there θ (eq. 2) is positive nose-**down** (a right-handed turn about x-left), so the
pitch reported by this module is −θ, keeping "positive nose-up" for every convention.

Degenerate input (a zero vector, a field parallel to gravity, the forward axis vertical)
gives NaN, and the host-side `attitude` warns; it never returns a plausible wrong number.
"""

from __future__ import annotations

import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ..core import model  # noqa: F401  (switches on float64)

CONVENTIONS = ("ned", "paper")
#: The `paper` convention as an axis mapping: body x (forward) = sensor +y, body y (right)
#: = sensor −x (x points left), body z = sensor +z.
PAPER_AXES = "+Y-X+Z"

# Below these relative sizes an angle is not defined by the data.
_EPS = 1e-9


def parse_axes(spec: str) -> np.ndarray:
    """The 3×3 signed permutation A with body = A · sensor, from a string like `-Y+X+Z`."""
    s = spec.strip().upper()
    m = re.fullmatch(r"([+-])([XYZ])([+-])([XYZ])([+-])([XYZ])", s)
    if not m:
        raise ValueError(
            f"axis mapping {spec!r} is not of the form +X+Y+Z: give, for body X, Y and Z in "
            "turn, a sign and a sensor axis, e.g. -Y+X+Z"
        )
    letters = m.group(2, 4, 6)
    if sorted(letters) != ["X", "Y", "Z"]:
        raise ValueError(f"axis mapping {spec!r} must use each of X, Y and Z exactly once")
    A = np.zeros((3, 3))
    for row, (sign, letter) in enumerate(zip(m.group(1, 3, 5), letters)):
        A[row, "XYZ".index(letter)] = 1.0 if sign == "+" else -1.0
    if np.linalg.det(A) < 0:
        raise ValueError(
            f"axis mapping {spec!r} is a reflection (left-handed); a body frame must be "
            "right-handed: flip the sign of one axis"
        )
    return A


def resolve_axes(axes: str | None, convention: str = "ned") -> np.ndarray:
    """The sensor-to-body matrix of an `axes` string or a convention (`paper` → PAPER_AXES,
    on which the corrected eqs. 2–4 equal the vector form); checks that both are valid and
    that they are not given together."""
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown convention {convention!r}; choose one of {', '.join(CONVENTIONS)}")
    if convention == "paper":
        if axes is not None:
            raise ValueError("the paper convention fixes the axes (x left, y forward, z down); do not also pass axes")
        axes = PAPER_AXES
    return parse_axes(axes or "+X+Y+Z")


def _wrap360(deg):
    # jnp.mod(-1e-15, 360.0) rounds to 360.0: fold that back so headings stay in [0, 360).
    w = jnp.mod(deg, 360.0)
    return jnp.where(w >= 360.0, 0.0, w)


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


_attitude_vector = jax.jit(attitude_vector)
_attitude_paper = jax.jit(attitude_paper)


def attitude(acc, mag, *, axes: str | None = None, convention: str = "ned", declination_deg: float = 0.0):
    """Pitch, roll and heading (degrees, numpy arrays) of sensor readings `acc` (specific
    force) and `mag`, each (..., 3) in the sensor frame.

    **Arguments:**
    - `axes`: sensor-to-body mapping such as `-Y+X+Z` (default `+X+Y+Z`); not with `paper`.
    - `convention`: `ned` (vector form, the default) or `paper` (eqs. 2–4 corrected, for a
      sensor frame x left, y forward, z down).
    - `declination_deg`: magnetic declination, positive east.

    Rows where an angle is undefined come back NaN with a `RuntimeWarning` naming them.
    """
    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    if acc.shape[-1:] != (3,) or mag.shape != acc.shape:
        raise ValueError(f"acc and mag must both be (..., 3) arrays of one shape, got {acc.shape} and {mag.shape}")
    A = resolve_axes(axes, convention)
    if convention == "paper":
        out = _attitude_paper(acc, mag, declination_deg)
    else:
        out = _attitude_vector(acc @ A.T, mag @ A.T, declination_deg)
    pitch, roll, psi = (np.asarray(x) for x in out)
    bad = np.isnan(psi) | np.isnan(roll) | np.isnan(pitch)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(-1))
        shown = ", ".join(str(r) for r in rows[:10]) + (" ..." if rows.size > 10 else "")
        warnings.warn(
            f"heading undefined for {rows.size} row(s) ({shown}): a zero vector, a magnetic "
            "field parallel to gravity, or the forward axis vertical; those rows are NaN",
            RuntimeWarning,
            stacklevel=2,
        )
    return pitch, roll, psi
