"""Batch inputs: a CSV with a unit column, a directory of per-unit CSVs, or an NPZ file,
read into padded positions and a mask (`read_batch`). With `compass=` the rows are paired
acc and mag readings (and, optionally, pointer-run labels and known azimuths) of the
compass batch (`jaxcal batch --compass`)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..errors import InputError


def pad_units(units, width: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A list of (m_i, width) arrays → positions (n, max m_i, width) (padding NaN) and mask (n, m)."""
    arrays = [np.asarray(u, dtype=float).reshape(-1, width) if np.size(u) else np.zeros((0, width)) for u in units]
    m = max([len(a) for a in arrays], default=0)
    y = np.full((len(arrays), m, width), np.nan)
    mask = np.zeros((len(arrays), m), bool)
    for i, a in enumerate(arrays):
        y[i, : len(a)] = a
        mask[i, : len(a)] = True
    return y, mask


@dataclasses.dataclass
class BatchInput:
    """Many units read from files: `positions` (n, m, 3), `mask` (n, m), names `unit`, the
    sensor and its units, the number of invalid sample rows dropped, and `errors`
    {index: message} for units whose file could not be read.

    A compass input (`sensor == "compass"`) has the accelerometer's readings in `positions`,
    the magnetometer's in `mag` (n, m, 3), and per position `run` (n, m) run codes (−1: no
    run; other values name runs in the order the file first gives them, see
    `io.run_labels`) and `azimuth_deg` (n, m; NaN: none), or None where the
    input has no such column."""

    positions: np.ndarray
    mask: np.ndarray
    unit: np.ndarray
    sensor: str | None
    units: str | None
    path: str
    dropped: int = 0
    errors: dict = dataclasses.field(default_factory=dict)
    mag: np.ndarray | None = None
    run: np.ndarray | None = None
    azimuth_deg: np.ndarray | None = None
    #: (n,) per-axis sd of one position's mean, measured within each unit's positions
    #: (`io.group_mean_sd`: the segment file's sd and samples columns, or several rows per
    #: position); NaN where the input does not tell. What `--robust` floors its outlier test by.
    position_sd: np.ndarray | None = None


NPZ_KEYS = """NPZ input: `positions` (n, m, 3) float — or `acc` / `mag` (n, m, 3), chosen by
--sensor, both for --compass —; optional `mask` (n, m) bool (True: the position counts);
optional `unit` (n,) names (default 0 … n−1); optional `position_sd` (n,) the per-axis sd of
one position's mean measured within each unit's positions (NaN: unknown; floors --robust's
outlier test); for --compass optional `run` (n, m) integer
run labels (negative: no run) and `azimuth_deg` (n, m) (NaN: none)."""


@dataclasses.dataclass(frozen=True)
class CompassColumns:
    """What a compass batch reads besides acc_* and mag_*: the run column (None: none) and
    the azimuth column (None: none; either is skipped where a file lacks it)."""

    run: str | None = "run"
    azimuth: str | None = "azimuth_deg"
    run_required: bool = False  # a run column named by the user: a file without it is an error


COMPASS_COLUMNS = [f"{s}_{a}" for s in ("acc", "mag") for a in "xyz"]


def read_batch(path, sensor: str | None = None, *, drop_invalid: bool = False,
               compass: CompassColumns | None = None) -> BatchInput:
    """Read many units from a CSV with a `unit` column (and optionally `position`: rows with
    one (unit, position) are averaged), a directory of per-unit CSV files (unit = file
    stem; a file that cannot be read becomes an `unreadable_input` unit), or an NPZ file
    (see `NPZ_KEYS`). Sensor columns as in `jaxcal.files.io`. With `drop_invalid` NaN/infinite
    sample rows are left out before averaging; otherwise they stay, and flag their unit.
    `compass`: read paired acc and mag columns, and the run and azimuth columns it names
    (see `BatchInput`)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return _read_directory(path, sensor, drop_invalid, compass)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file or directory")
    if path.lower().endswith(".npz"):
        return _read_npz_compass(path) if compass is not None else _read_npz(path, sensor)
    from .io import read_table

    table = read_table(path)
    names, xyz, sensor, units, dropped, within = _table_units(table, sensor, drop_invalid, _stem(path), compass)
    return _batch_input(xyz, names, sensor, units, path, dropped, {}, compass, within)


def _batch_input(parts, names, sensor, units, path, dropped, errors, compass, position_sd=None):
    """The `BatchInput` of per-unit value arrays (columns: the sensor's three, or for a
    compass acc, mag, run code, azimuth)."""
    names = np.array(names, dtype=object)
    if compass is None:
        y, mask = pad_units(parts)
        sd = np.full(len(names), np.nan) if position_sd is None else np.asarray(position_sd, float)
        return BatchInput(y, mask, names, sensor, units, path, dropped, errors, position_sd=sd)
    v, mask = pad_units(parts, 8)
    run = np.where(mask, np.nan_to_num(v[:, :, 6], nan=-1.0), -1.0).astype(int) if compass.run else None
    az = v[:, :, 7] if compass.azimuth else None
    return BatchInput(v[:, :, :3], mask, names, "compass", None, path, dropped, errors, mag=v[:, :, 3:6], run=run,
                      azimuth_deg=az)


def _stem(path):
    return os.path.splitext(os.path.basename(os.path.normpath(path)))[0]


def _compass_values(table, compass):
    """(values (rows, 6), aux (rows, 2): run code, azimuth) of a compass table."""
    from .io import run_labels

    missing = [c for c in COMPASS_COLUMNS if c not in table.header]
    if missing:
        raise InputError(f"{table.path}: a compass batch needs columns {', '.join(missing)} "
                         f"(header: {table.described()})")
    aux = np.full((len(table.rows), 2), np.nan)
    if compass.run and table.has(compass.run):
        aux[:, 0] = run_labels(table.text(compass.run))
    elif compass.run and compass.run_required:
        raise InputError(f"{table.path}: no column {compass.run!r} for --run-column (header: {','.join(table.header)})")
    if compass.azimuth and table.has(compass.azimuth):
        aux[:, 1] = table.numeric([compass.azimuth], empty_as_nan=True)[:, 0]
    return aux


def _first_of_groups(path, keys, aux):
    """aux of the first row of each key (keys in order of first appearance); rows of one
    key must agree (a position's run and azimuth are the position's)."""
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    same = (aux == aux[first[inv]]) | (np.isnan(aux) & np.isnan(aux[first[inv]]))
    if not same.all():
        col = ("run", "azimuth")[int(np.flatnonzero(~same.all(axis=0))[0])]
        raise InputError(f"{path}: a (unit, position) has rows with different {col} values")
    return aux[np.sort(first)]


def _table_units(table, sensor, drop_invalid, default_name, compass=None):
    """(names, list of (m_i, k), sensor, units, dropped, position_sd (units,)) of one table;
    units in order of first appearance, positions within a unit too. A unit all of whose
    rows are dropped keeps its name, with no positions. k = 3, or 8 for a compass (acc, mag,
    run code, azimuth). position_sd: `io.group_mean_sd` of each unit (NaN for a compass)."""
    from .io import group_mean, group_mean_sd, sensor_columns

    if compass is None:
        cols, sensor, units = sensor_columns(table, sensor)
        aux = np.zeros((len(table.rows), 0))
    else:
        aux = _compass_values(table, compass)
        cols, sensor, units = COMPASS_COLUMNS, "compass", None
    values = table.numeric(cols, empty_as_nan=drop_invalid)
    names = table.text("unit") if table.has("unit") else np.full(len(values), default_name, dtype=object)
    uniq, first, u_idx = np.unique(names, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    u_idx = rank[u_idx.reshape(-1)]
    keep = np.all(np.isfinite(values), axis=1) if drop_invalid else np.ones(len(values), bool)
    u_idx, values, aux = u_idx[keep], values[keep], aux[keep]
    row_unit, scatter = u_idx, None
    if table.has("position"):
        pos = table.numeric(["position"], empty_as_nan=drop_invalid)[keep, 0]
        p_vals, p_idx = np.unique(pos, return_inverse=True)
        row_keys = u_idx * len(p_vals) + p_idx.reshape(-1)
        keys, means, counts, idx = group_mean(row_keys, values, return_index=True)
        aux = _first_of_groups(table.path, row_keys, aux) if aux.shape[1] else np.zeros((len(means), 0))
        u_idx = keys // len(p_vals)
        scatter = (values - means[idx], u_idx, counts)
        values = means
    within = (np.full(len(order), np.nan) if compass is not None
              else group_mean_sd(table, cols, keep, row_unit, len(order), scatter))
    values = np.concatenate([values, aux], axis=1)
    by_unit = np.argsort(u_idx, kind="stable")
    split = np.cumsum(np.bincount(u_idx, minlength=len(order)))[:-1]
    return list(uniq[order]), np.split(values[by_unit], split), sensor, units, int((~keep).sum()), within


def _read_directory(path, sensor, drop_invalid, compass=None):
    from .io import read_table

    files = sorted(f for f in os.listdir(path) if f.lower().endswith(".csv"))
    if not files:
        raise InputError(f"{path}: no .csv files in the directory")
    names, xyz, errors, dropped, within = [], [], {}, 0, []
    found_sensor = found_units = None
    for i, f in enumerate(files):
        stem = os.path.splitext(f)[0]
        try:
            table = read_table(os.path.join(path, f))
            _, parts, s, u, d, w = _table_units(table, sensor, drop_invalid, stem, compass)
            if len(parts) != 1:
                raise InputError(f"{f}: a per-unit file must hold one unit, its unit column has {len(parts)}")
            xyz.append(parts[0])
            within.append(w[0])
            found_sensor, found_units = found_sensor or s, found_units or u
            dropped += d
        except InputError as e:
            xyz.append(np.zeros((0, 3 if compass is None else 8)))
            errors[i] = str(e).splitlines()[0]
            within.append(np.nan)
        names.append(stem)
    return _batch_input(xyz, names, sensor or found_sensor, found_units, path, dropped, errors, compass, within)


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
        names = _npz_names(data, path, len(y))
        sd = np.full(len(y), np.nan)
        if "position_sd" in data.files:
            sd = np.asarray(data["position_sd"], dtype=float)
            if sd.shape != (len(y),) or not np.all(np.isnan(sd) | (np.isfinite(sd) & (sd > 0))):
                raise InputError(f"{path}: 'position_sd' must hold one positive number (or NaN: unknown) per unit "
                                 f"({len(y)}), got shape {sd.shape}")
    return BatchInput(y, mask, names, sensor, SENSOR_UNITS.get(sensor), path, position_sd=sd)


def _npz_names(data, path, n):
    try:
        names = data["unit"].astype(str) if "unit" in data.files else np.arange(n).astype(str)
    except ValueError as e:  # object arrays need pickle, which is not loaded
        raise InputError(f"{path}: 'unit' must be an array of strings or numbers ({e})") from None
    if names.shape != (n,):
        raise InputError(f"{path}: 'unit' must hold {n} names, got shape {names.shape}")
    return names.astype(object)


def _read_npz_compass(path):
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable NPZ file ({e})") from None
    with data:
        missing = [k for k in ("acc", "mag") if k not in data.files]
        if missing:
            raise InputError(f"{path}: a compass batch needs arrays 'acc' and 'mag' (keys: {', '.join(data.files)}); "
                             f"{NPZ_KEYS}")
        acc, mag = (np.asarray(data[k], dtype=float) for k in ("acc", "mag"))
        if acc.ndim != 3 or acc.shape[2] != 3 or mag.shape != acc.shape:
            raise InputError(f"{path}: 'acc' and 'mag' must both be (n_units, m, 3), got {acc.shape} and {mag.shape}")
        shape = acc.shape[:2]
        mask = np.asarray(data["mask"], dtype=bool) if "mask" in data.files else np.ones(shape, bool)
        run = np.asarray(data["run"]) if "run" in data.files else None
        az = np.asarray(data["azimuth_deg"], dtype=float) if "azimuth_deg" in data.files else None
        for k, x in (("mask", mask), ("run", run), ("azimuth_deg", az)):
            if x is not None and x.shape != shape:
                raise InputError(f"{path}: '{k}' must be {shape}, got {x.shape}")
        if run is not None:
            if not np.issubdtype(run.dtype, np.number) or not np.all(run == np.round(run)):
                raise InputError(f"{path}: 'run' must hold integer run labels (negative: no run)")
            run = np.array([_codes(r) for r in run], dtype=int).reshape(shape)
        names = _npz_names(data, path, len(acc))
    return BatchInput(acc, mask, names, "compass", None, path, mag=mag, run=run, azimuth_deg=az)


def _codes(labels):
    from .io import run_labels

    return run_labels(np.asarray(labels).astype(int))
