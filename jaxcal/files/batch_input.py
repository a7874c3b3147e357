"""Batch inputs: a CSV with a unit column, a directory of per-unit CSVs, or an NPZ file,
read into padded positions and a mask (`read_batch`)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..errors import InputError


def pad_units(units) -> tuple[np.ndarray, np.ndarray]:
    """A list of (m_i, 3) arrays → positions (n, max m_i, 3) (padding NaN) and mask (n, m)."""
    arrays = [np.asarray(u, dtype=float).reshape(-1, 3) if np.size(u) else np.zeros((0, 3)) for u in units]
    m = max([len(a) for a in arrays], default=0)
    y = np.full((len(arrays), m, 3), np.nan)
    mask = np.zeros((len(arrays), m), bool)
    for i, a in enumerate(arrays):
        y[i, : len(a)] = a
        mask[i, : len(a)] = True
    return y, mask


@dataclasses.dataclass
class BatchInput:
    """Many units read from files: `positions` (n, m, 3), `mask` (n, m), names `unit`, the
    sensor and its units, the number of invalid sample rows dropped, and `errors`
    {index: message} for units whose file could not be read."""

    positions: np.ndarray
    mask: np.ndarray
    unit: np.ndarray
    sensor: str | None
    units: str | None
    path: str
    dropped: int = 0
    errors: dict = dataclasses.field(default_factory=dict)


NPZ_KEYS = """NPZ input: `positions` (n, m, 3) float — or `acc` / `mag` (n, m, 3), chosen by
--sensor —; optional `mask` (n, m) bool (True: the position counts); optional `unit` (n,)
names (default 0 … n−1)."""


def read_batch(path, sensor: str | None = None, *, drop_invalid: bool = False) -> BatchInput:
    """Read many units from a CSV with a `unit` column (and optionally `position`: rows with
    one (unit, position) are averaged), a directory of per-unit CSV files (unit = file
    stem; a file that cannot be read becomes an `unreadable_input` unit), or an NPZ file
    (see `NPZ_KEYS`). Sensor columns as in `jaxcal.files.io`. With `drop_invalid` NaN/infinite
    sample rows are left out before averaging; otherwise they stay, and flag their unit."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return _read_directory(path, sensor, drop_invalid)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file or directory")
    if path.lower().endswith(".npz"):
        return _read_npz(path, sensor)
    from .io import read_table

    table = read_table(path)
    names, xyz, sensor, units, dropped = _table_units(table, sensor, drop_invalid, _stem(path))
    y, mask = pad_units(xyz)
    return BatchInput(y, mask, np.array(names, dtype=object), sensor, units, path, dropped)


def _stem(path):
    return os.path.splitext(os.path.basename(os.path.normpath(path)))[0]


def _table_units(table, sensor, drop_invalid, default_name):
    """(names, list of (m_i, 3), sensor, units, dropped) of one table; units in order of
    first appearance, positions within a unit too. A unit all of whose rows are dropped
    keeps its name, with no positions."""
    from .io import group_mean, sensor_columns

    cols, sensor, units = sensor_columns(table, sensor)
    values = table.numeric(cols, empty_as_nan=drop_invalid)
    names = table.text("unit") if table.has("unit") else np.full(len(values), default_name, dtype=object)
    uniq, first, u_idx = np.unique(names, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    u_idx = rank[u_idx.reshape(-1)]
    keep = np.all(np.isfinite(values), axis=1) if drop_invalid else np.ones(len(values), bool)
    u_idx, values = u_idx[keep], values[keep]
    if table.has("position"):
        pos = table.numeric(["position"], empty_as_nan=drop_invalid)[keep, 0]
        p_vals, p_idx = np.unique(pos, return_inverse=True)
        keys, values, _ = group_mean(u_idx * len(p_vals) + p_idx.reshape(-1), values)
        u_idx = keys // len(p_vals)
    by_unit = np.argsort(u_idx, kind="stable")
    split = np.cumsum(np.bincount(u_idx, minlength=len(order)))[:-1]
    return list(uniq[order]), np.split(values[by_unit], split), sensor, units, int((~keep).sum())


def _read_directory(path, sensor, drop_invalid):
    from .io import read_table

    files = sorted(f for f in os.listdir(path) if f.lower().endswith(".csv"))
    if not files:
        raise InputError(f"{path}: no .csv files in the directory")
    names, xyz, errors, dropped = [], [], {}, 0
    found_sensor = found_units = None
    for i, f in enumerate(files):
        stem = os.path.splitext(f)[0]
        try:
            table = read_table(os.path.join(path, f))
            _, parts, s, u, d = _table_units(table, sensor, drop_invalid, stem)
            if len(parts) != 1:
                raise InputError(f"{f}: a per-unit file must hold one unit, its unit column has {len(parts)}")
            xyz.append(parts[0])
            found_sensor, found_units = found_sensor or s, found_units or u
            dropped += d
        except InputError as e:
            xyz.append(np.zeros((0, 3)))
            errors[i] = str(e).splitlines()[0]
        names.append(stem)
    y, mask = pad_units(xyz)
    return BatchInput(y, mask, np.array(names, dtype=object), sensor or found_sensor,
                      found_units, path, dropped, errors)


def _read_npz(path, sensor):
    from .io import SENSOR_UNITS

    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable NPZ file ({e})") from None
    with data:
        key = sensor if sensor in data.files else "positions"
        if key not in data.files:
            raise InputError(f"{path}: no 'positions' array (keys: {', '.join(data.files)}); {NPZ_KEYS}")
        y = np.asarray(data[key], dtype=float)
        if y.ndim != 3 or y.shape[2] != 3:
            raise InputError(f"{path}: '{key}' must be (n_units, m, 3), got shape {y.shape}")
        mask = np.asarray(data["mask"], dtype=bool) if "mask" in data.files else np.ones(y.shape[:2], bool)
        if mask.shape != y.shape[:2]:
            raise InputError(f"{path}: 'mask' must be {y.shape[:2]}, got {mask.shape}")
        try:
            names = data["unit"].astype(str) if "unit" in data.files else np.arange(len(y)).astype(str)
        except ValueError as e:  # object arrays need pickle, which is not loaded
            raise InputError(f"{path}: 'unit' must be an array of strings or numbers ({e})") from None
        if names.shape != (len(y),):
            raise InputError(f"{path}: 'unit' must hold {len(y)} names, got shape {names.shape}")
    return BatchInput(y, mask, names.astype(object), sensor, SENSOR_UNITS.get(sensor), path)
