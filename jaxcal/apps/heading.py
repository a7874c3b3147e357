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
# The traced equations live in the core (`jaxcal.core.compass` uses them too); their names
# stay importable from here.
from ..core.tilt import _EPS, _wrap360, attitude_paper, attitude_vector  # noqa: F401

CONVENTIONS = ("ned", "paper")
#: The `paper` convention as an axis mapping: body x (forward) = sensor +y, body y (right)
#: = sensor −x (x points left), body z = sensor +z.
PAPER_AXES = "+Y-X+Z"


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


_attitude_vector = jax.jit(attitude_vector)
_attitude_paper = jax.jit(attitude_paper)


def attitude(acc, mag, *, axes: str | None = None, convention: str = "ned", declination_deg=0.0):
    """Pitch, roll and heading (degrees) of sensor readings `acc` (specific force) and `mag`,
    each (..., 3) in the sensor frame.

    **Arguments:**
    - `axes`: sensor-to-body mapping such as `-Y+X+Z` (default `+X+Y+Z`); not with `paper`.
    - `convention`: `ned` (vector form, the default) or `paper` (eqs. 2–4 corrected, for a
      sensor frame x left, y forward, z down).
    - `declination_deg`: magnetic declination, positive east.

    On concrete input the results are numpy arrays, and rows where an angle is undefined
    come back NaN with a `RuntimeWarning` naming them. Under `jax.jit`, `jax.grad` or
    `jax.vmap` (traced input) the results are JAX arrays, NaN where undefined, with no warning
    (a traced value cannot be inspected on the host).
    """
    acc = jnp.asarray(acc, dtype=float)
    mag = jnp.asarray(mag, dtype=float)
    if acc.shape[-1:] != (3,) or mag.shape != acc.shape:
        raise ValueError(f"acc and mag must both be (..., 3) arrays of one shape, got {acc.shape} and {mag.shape}")
    A = jnp.asarray(resolve_axes(axes, convention))
    if convention == "paper":
        out = _attitude_paper(acc, mag, declination_deg)
    else:
        out = _attitude_vector(acc @ A.T, mag @ A.T, declination_deg)
    if any(isinstance(x, jax.core.Tracer) for x in out):
        return out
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
