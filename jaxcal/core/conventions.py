"""Conventions every layer shares, in plain Python and numpy (no JAX, so that the recorder
and the file readers start fast): the parameter names and their order, the parameter count
and groups, the fewest positions, the recorder's units, and the JSON scaling. `jaxcal.core.model`
re-exports them; read them there."""

from __future__ import annotations

import math

import numpy as np

#: The nine parameter names of the calibration JSON, in the order of `to_vector`.
PARAM_KEYS = (
    "alpha_yx_deg",
    "alpha_zx_deg",
    "alpha_zy_deg",
    "sf_x",
    "sf_y",
    "sf_z",
    "b_x",
    "b_y",
    "b_z",
)

#: Conventions shared by every layer: the parameter count, where each group sits in the
#: vector of `to_vector`, the fewest positions that can determine the nine parameters, and
#: the units of the recorder's columns.
N_PARAMS = len(PARAM_KEYS)
ANGLES, SCALE_FACTORS, BIASES = slice(0, 3), slice(3, 6), slice(6, 9)
MIN_POSITIONS = N_PARAMS
SENSOR_UNITS = {"acc": "mg", "mag": "mG"}
#: The size of a reference (|g|, or the geomagnetic field's 22–67 µT) in each physical unit.
#: The ranges do not overlap, so a reference's size names its unit (`reference_units`).
REFERENCE_RANGES = {"mg": ("acc", 900.0, 1100.0), "m/s^2": ("acc", 9.0, 11.0), "g": ("acc", 0.9, 1.1),
                    "nT": ("mag", 2.0e4, 7.0e4), "uT": ("mag", 20.0, 70.0), "mG": ("mag", 200.0, 700.0),
                    "G": ("mag", 0.2, 0.7)}
#: The JSON carries the angles in degrees; `Params` holds radians. Multiply a vector in model
#: units by `JSON_SCALE` to get JSON units (and divide to go back).
JSON_SCALE = np.array([180.0 / math.pi] * 3 + [1.0] * 6)


def reference_units(reference: float, sensor: str | None = None) -> str | None:
    """The physical unit in which `reference` has the size of |g| (acc) or of the Earth's
    field (mag), of `sensor` when given; None when no unit fits (a lab field, a centrifuge)."""
    for unit, (s, lo, hi) in REFERENCE_RANGES.items():
        if (sensor is None or s == sensor) and lo <= reference <= hi:
            return unit
    return None
