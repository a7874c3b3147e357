"""Files: position/sample CSV files and the calibration JSON.

Positions CSV: a header row, then either `x,y,z` (one sensor, any units) or the recorder's
columns `acc_x,acc_y,acc_z` (mg) and/or `mag_x,mag_y,mag_z` (mG); other columns are ignored.
An optional `position` column groups rows: rows with the same value are averaged into one
position. An optional `unit` column names the unit of each row (batch files).

Every problem is reported as an `InputError` that says what is wrong and what to do.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re

import numpy as np

from ..core.conventions import MIN_POSITIONS, PARAM_KEYS, SENSOR_UNITS
from ..errors import InputError


CALIBRATION_FORMAT = "jaxcal.calibration"
CALIBRATION_VERSION = 1
CALIBRATION_KEYS = (
    "format", "version", "sensor", "units", "reference", "method", "params",
    "sigma_before", "sigma_after", "rmse_before", "rmse_after", "converged", "iterations", "n_positions",
)


@dataclasses.dataclass
class Table:
    """A CSV file read as columns of strings; `line[i]` is the file line of row i."""

    path: str
    header: list[str]
    rows: list[list[str]]
    line: np.ndarray

    def has(self, *names) -> bool:
        return all(n in self.header for n in names)

    def described(self) -> str:
        """The header as an error message shows it; when it is one column holding a separator
        that is not read, the message names that separator (the mistake is the delimiter,
        not the column names)."""
        text = ",".join(self.header)
        if len(self.header) == 1:
            for sep, name in _UNREAD_DELIMITERS.items():
                if sep in self.header[0].strip():
                    return (f"{text}; the header is one column: its fields look separated by {name}, and CSV "
                            "fields are read separated by commas, semicolons, tabs or blanks")
        return text

    def text(self, name) -> np.ndarray:
        i = self.header.index(name)
        return np.array([r[i] for r in self.rows], dtype=object)

    def numeric(self, names, *, empty_as_nan: bool = False) -> np.ndarray:
        """Columns `names` as an (n, k) float array; names the first non-numeric cell. With
        `empty_as_nan`, an empty cell is NaN (an invalid row that `--drop-invalid` skips)."""
        out = np.empty((len(self.rows), len(names)))
        for j, name in enumerate(names):
            i = self.header.index(name)
            cells = [r[i] for r in self.rows]
            if empty_as_nan:
                cells = [c if c else "nan" for c in cells]
            try:
                out[:, j] = np.array(cells, dtype=float)
            except ValueError:
                for k, c in enumerate(cells):
                    try:
                        float(c)
                    except ValueError:
                        raise InputError(f"{self.path}: line {self.line[k]}, column {name!r}: {_not_a_number(c)}") from None
        return out


def _not_a_number(cell: str) -> str:
    if not cell:
        return "'' is not a number (the cell is empty: fill it, or pass --drop-invalid to skip rows with empty cells)"
    if re.fullmatch(r"[+-]?\d+,\d+", cell):
        return f"{cell!r} has a decimal comma; write numbers with a decimal point ({cell.replace(',', '.')})"
    return f"{cell!r} is not a number"


#: Field separators read besides the comma, when the header holds one of them and no comma
#: (spreadsheets in many locales save CSV with semicolons; tab-separated exports).
_OTHER_DELIMITERS = {";": "semicolon", "\t": "tab"}


#: Separators that are not read, named when a header comes out as one column.
_UNREAD_DELIMITERS = {"|": "'|' (pipes)", ":": "colons"}


def _delimiter(first_line: str) -> str | None:
    """The field separator the first line uses; None: runs of blanks (spaces or tabs mixed)."""
    if "," in first_line:
        return ","
    for d in _OTHER_DELIMITERS:
        if d in first_line:
            return d
    if len(first_line.split()) > 1 and not any(d in first_line for d in _UNREAD_DELIMITERS):
        return None
    return ","


def _number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return bool(cell.strip())


def _headerless(path, first_line: str, delimiter) -> bool:
    """True when the first line is data, not names: a file of three numbers a row (what
    magnetometer loggers and ellipsoid-fit scripts write) is x, y, z. Numbers in any other
    count are refused: which column is which cannot be guessed."""
    cells = first_line.split(delimiter)
    if not all(_number(c) for c in cells):
        return False
    if len(cells) != 3:
        raise InputError(f"{path}: the first line holds {len(cells)} numbers and no column names; a file without "
                         "a header is read as x,y,z when it has three columns. Add a header row naming the columns "
                         "(x,y,z, or acc_x,acc_y,acc_z and mag_x,mag_y,mag_z, t, position)")
    return True


def read_table(path) -> Table:
    """Read a CSV file with a header row; checks that every row has as many cells as the header.
    Fields are separated by commas, or by semicolons or tabs when the header has one of those
    and no comma, or else by runs of blanks (the `x y z` text dumps of Magneto and most
    ellipsoid-fit scripts); numbers take a decimal point; blank lines are skipped. A file whose
    first line is three numbers has no header: it is read as `x,y,z` (see `_headerless`)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        # utf-8-sig: spreadsheets save "CSV UTF-8" with a byte order mark, which would
        # otherwise stick to the first column name.
        with open(path, newline="", encoding="utf-8-sig") as f:
            text = f.read()
        # The first line that holds anything is the header (or the first row of data), and
        # the separator is judged on it: blank or whitespace-only lines before it are skipped.
        lines = text.splitlines()
        skip = next((k for k, line in enumerate(lines) if line.strip()), None)
        if skip is None:
            raise InputError(f"{path}: the file is empty; expected a header row such as x,y,z")
        delimiter = _delimiter(lines[skip])
        headerless = _headerless(path, lines[skip], delimiter)
        if '"' not in text or headerless:
            # no quoting: split with str methods, not the csv module (issue 14: big logs)
            return _split_table(path, lines, skip, delimiter, headerless)
        if delimiter is None:
            raise InputError(f"{path}: fields separated by blanks with quoted cells; save it as a CSV with commas")
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f, delimiter=delimiter)
            # the same header line as above (blank rows before it are skipped)
            header = next((row for row in reader if any(c.strip() for c in row)), None)
            rows, numbers = [], []
            for row in reader:
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != len(header):
                    raise InputError(
                        f"{path}: line {reader.line_num} has {len(row)} cells but the header has "
                        f"{len(header)}; fix or remove that line"
                    )
                rows.append([c.strip() for c in row])
                numbers.append(reader.line_num)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text CSV file") from None
    if header is None:
        raise InputError(f"{path}: the file is empty; expected a header row such as x,y,z")
    header = [h.strip() for h in header]
    if not rows:
        raise InputError(f"{path}: the file has a header but no data rows")
    return Table(path, header, rows, np.array(numbers))


def _split_table(path, lines, skip, delimiter, headerless) -> Table:
    """`read_table` of a CSV without quotes: the same rows, cells, line numbers and errors,
    by str.split (≈ 5× faster than the csv module on a 16 000-row log). `lines`: the file's
    lines, `skip`: the index of its first non-blank one (the header, or with `headerless`
    the first row of x,y,z); `delimiter` None: runs of blanks."""
    if headerless:
        header, start = ["x", "y", "z"], skip
    else:
        header, start = [h.strip() for h in lines[skip].split(delimiter)], skip + 1
    rows, numbers = [], []
    n = len(header)
    for k, line in enumerate(lines[start:], start=start + 1):
        cells = line.split(delimiter)
        if len(cells) != n:
            if not line.strip(delimiter).strip():
                continue  # a blank row
            raise InputError(f"{path}: line {k} has {len(cells)} cells but the header has {n}; fix or remove that line")
        if not any(c.strip() for c in cells):
            continue
        rows.append([c.strip() for c in cells])
        numbers.append(k)
    if not rows:
        raise InputError(f"{path}: the file has a header but no data rows")
    return Table(path, header, rows, np.array(numbers))


def sensor_columns(table: Table, sensor: str | None) -> tuple[list[str], str | None, str | None]:
    """The three columns to calibrate, the sensor and its units, from the header and `--sensor`."""
    has_xyz = table.has("x", "y", "z")
    present = [s for s in ("acc", "mag") if table.has(f"{s}_x", f"{s}_y", f"{s}_z")]
    if sensor is None:
        if has_xyz:
            return ["x", "y", "z"], None, None
        if len(present) == 1:
            s = present[0]
            return [f"{s}_x", f"{s}_y", f"{s}_z"], s, SENSOR_UNITS[s]
        if len(present) == 2:
            raise InputError(f"{table.path}: has both acc_* and mag_* columns; say which with --sensor acc or --sensor mag")
        raise InputError(
            f"{table.path}: no x,y,z or acc_x,acc_y,acc_z or mag_x,mag_y,mag_z columns "
            f"(header: {table.described()})"
        )
    if sensor not in SENSOR_UNITS:
        raise InputError(f"unknown sensor {sensor!r}; choose acc or mag")
    if sensor in present:
        return [f"{sensor}_x", f"{sensor}_y", f"{sensor}_z"], sensor, SENSOR_UNITS[sensor]
    if has_xyz:
        return ["x", "y", "z"], sensor, SENSOR_UNITS[sensor]
    missing = [c for c in (f"{sensor}_x", f"{sensor}_y", f"{sensor}_z") if c not in table.header]
    raise InputError(f"{table.path}: --sensor {sensor} needs columns {', '.join(missing)} (header: {table.described()})")


def valid_rows(table: Table, values: np.ndarray, drop_invalid: bool) -> tuple[np.ndarray, int]:
    """Boolean mask of rows whose values are all finite; raises on the first bad row unless
    `drop_invalid`."""
    ok = np.all(np.isfinite(values), axis=1)
    if not ok.all() and not drop_invalid:
        bad = np.flatnonzero(~ok)
        raise InputError(
            f"{table.path}: line {table.line[bad[0]]} has a NaN or infinite value "
            f"({bad.size} such row(s)); fix them or pass --drop-invalid to skip them"
        )
    return ok, int((~ok).sum())


def group_mean(keys: np.ndarray, values: np.ndarray, return_index: bool = False):
    """Average the rows of `values` that share a key; keys in order of first appearance.
    Returns (unique keys, means, counts), and with `return_index` each row's group index
    (`means[index]` is the mean of its group)."""
    uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    idx = rank[inv.reshape(-1)]
    counts = np.bincount(idx, minlength=order.size)
    sums = np.zeros((order.size, values.shape[1]))
    np.add.at(sums, idx, values)
    out = uniq[order], sums / counts[:, None], counts
    return out + (idx,) if return_index else out


@dataclasses.dataclass
class Positions:
    """Static positions of one sensor: `xyz` (m, 3) and what the file said about them."""

    xyz: np.ndarray
    sensor: str | None
    units: str | None
    position_ids: np.ndarray
    samples_per_position: np.ndarray
    dropped: int
    path: str
    #: Per-axis sd of one position's mean as measured within the positions (`position_mean_sd`);
    #: NaN when the file does not tell.
    mean_sd: float = math.nan


#: The columns that mark a raw recording of `jaxcal record` (every row a sample).
RECORDING_COLUMNS = ("t", "seq")


def check_not_recording(table: Table, all_rows: bool, then: str = "calibrate positions.csv") -> None:
    """Refuse a raw recording of `jaxcal record` (`t`, `seq` columns and no `position`:
    every row a sample, taken while the unit moved as well as while it was still) where
    static positions are read, naming the `jaxcal segment` command that finds them, unless
    `all_rows` (`--all-rows`) takes every row as a position."""
    if table.has(*RECORDING_COLUMNS) and not table.has("position") and not all_rows:
        raise InputError(f"{table.path}: a raw recording ({len(table.rows)} samples with t and seq columns), not "
                         f"static positions: find them first with `jaxcal segment {table.path} --out positions.csv` "
                         f"and {then} (or pass --all-rows to take every sample as a position)")


def read_positions(path, sensor: str | None = None, *, drop_invalid: bool = False,
                   min_positions: int = MIN_POSITIONS, all_rows: bool = False) -> Positions:
    """Read one sensor's static positions (rows with one `position` value are averaged).

    A raw recording (`t`, `seq` columns and no `position`: every row a sample, taken while
    the unit moved as well as while it was still) is refused with the `jaxcal segment`
    command that finds its positions, unless `all_rows` (`--all-rows`) takes every row as a
    position. With `drop_invalid`, rows with NaN, infinite or empty cells are skipped."""
    table = read_table(path)
    cols, sensor, units = sensor_columns(table, sensor)
    check_not_recording(table, all_rows)
    values = table.numeric(cols, empty_as_nan=drop_invalid)
    keys = table.numeric(["position"], empty_as_nan=drop_invalid)[:, 0] if table.has("position") else None
    # A NaN/inf position id is an invalid row too (else those rows silently form one position).
    checked = values if keys is None else np.column_stack([values, keys])
    ok, dropped = valid_rows(table, checked, drop_invalid)
    values = values[ok]
    if keys is not None:
        ids, xyz, counts, idx = group_mean(keys[ok], values, return_index=True)
        scatter = values - xyz[idx]  # each row about its position's mean
    else:
        ids, xyz, counts = np.arange(len(values)), values, np.ones(len(values), dtype=int)
        scatter = None
    if len(xyz) < min_positions:
        raise InputError(
            f"{table.path}: {len(xyz)} position(s) after reading"
            + (f" ({dropped} invalid row(s) dropped)" if dropped else "")
            + f"; the nine-parameter model needs at least {min_positions} (the paper uses 21 to 36)"
        )
    return Positions(xyz, sensor, units, ids, counts, dropped, table.path,
                     position_mean_sd(table, cols, ok, scatter, counts))


def position_mean_sd(table: Table, cols, ok, scatter, counts) -> float:
    """The per-axis sd of one position's mean, measured within the positions: from the
    `<sensor>_sd` (or `sd`) and `samples` columns that `jaxcal segment` writes (the sample
    sd, largest axis, over √samples; the median over positions), else from several rows per
    `position` (their pooled scatter about the position means, largest axis, over √(median
    rows per position)). NaN when the file gives neither, or gives no scatter at all (readings
    quantised to one count). White noise only: the scatter of position means about the
    model (hysteresis, temperature, a bump) can only be larger. `ok`: the rows read;
    `scatter`: each of them less its position's mean (None: one row per position);
    `counts`: rows per position."""
    rows = np.zeros(int(np.count_nonzero(ok)), dtype=int)
    if scatter is not None:
        scatter = (scatter, np.zeros(len(counts), dtype=int), counts)
    return float(group_mean_sd(table, cols, ok, rows, 1, scatter)[0])


def group_mean_sd(table: Table, cols, ok, group, n_groups: int, scatter=None) -> np.ndarray:
    """`position_mean_sd` of each of `n_groups` groups of rows (the units of a batch file):
    `group` (rows read,) the group of each row read (`ok` marks them in the table);
    `scatter` None (one row per position) or (each row read less its position's mean,
    group of each position, rows per position). (n_groups,), NaN where a group's file
    tells nothing."""
    sd_col = cols[0][:-1] + "sd"  # acc_x -> acc_sd, x -> sd
    if table.has(sd_col, "samples"):
        sd, n = table.numeric([sd_col, "samples"], empty_as_nan=True)[ok].T
        good = np.isfinite(sd) & (sd > 0) & np.isfinite(n) & (n >= 2)
        return _group_median(sd[good] / np.sqrt(n[good]), group[good], n_groups)
    if scatter is None:
        return np.full(n_groups, np.nan)
    dev, pos_group, counts = scatter
    several = np.bincount(pos_group, weights=counts >= 2, minlength=n_groups) > 0
    ss = np.stack([np.bincount(group, weights=dev[:, j] ** 2, minlength=n_groups) for j in range(dev.shape[1])], 1)
    dof = np.bincount(group, minlength=n_groups) - np.bincount(pos_group, minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        sd = np.sqrt(ss.max(axis=1) / dof) / np.sqrt(_group_median(counts.astype(float), pos_group, n_groups))
    return np.where(several & (dof > 0) & np.isfinite(sd) & (sd > 0), sd, np.nan)


def _group_median(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """The median of `values` within each group (NaN for an empty one)."""
    out = np.full(n_groups, np.nan)
    if not len(values):
        return out
    order = np.lexsort((values, group))
    v, g = values[order], group[order]
    counts = np.bincount(g, minlength=n_groups)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    lo, hi = start + (counts - 1) // 2, start + counts // 2
    out[has] = 0.5 * (v[lo[has]] + v[hi[has]])
    return out


def read_pairs(path, *, drop_invalid: bool = False):
    """Read `acc_*` and `mag_*` columns for heading: (acc, mag, position ids or None, n invalid).

    Rows with one `position` value are averaged into one (invalid rows are left out of the
    means with `drop_invalid`). Without a `position` column every row is kept, so output rows
    line up with input rows; with `drop_invalid` an invalid row stays NaN."""
    table = read_table(path)
    need = [f"{s}_{a}" for s in ("acc", "mag") for a in "xyz"]
    missing = [c for c in need if c not in table.header]
    if missing:
        raise InputError(f"{table.path}: heading needs columns {', '.join(missing)} (header: {table.described()})")
    values = table.numeric(need, empty_as_nan=drop_invalid)
    keys = table.numeric(["position"], empty_as_nan=drop_invalid)[:, 0] if table.has("position") else None
    checked = values if keys is None else np.column_stack([values, keys])
    ok, invalid = valid_rows(table, checked, drop_invalid)
    ids = None
    if keys is not None:
        if not ok.any():
            raise InputError(f"{table.path}: no valid rows left")
        ids, values, _ = group_mean(keys[ok], values[ok])
    else:
        values[~ok] = np.nan
    return values[:, :3], values[:, 3:], ids, invalid


def write_csv(path, columns: dict[str, np.ndarray]) -> None:
    """Write equal-length columns to a CSV file (a path or an open text file) with a header
    row; floats are written so that they read back exactly."""
    names = list(columns)
    cols = [np.asarray(columns[n]).tolist() for n in names]
    if hasattr(path, "write"):
        _write_rows(path, names, cols)
        return
    with open(path, "w", newline="") as f:
        _write_rows(f, names, cols)


def _write_rows(f, names, cols):
    w = csv.writer(f)
    w.writerow(names)
    w.writerows(zip(*cols))


# --- calibration JSON --------------------------------------------------------------------

def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def calibration_record(*, sensor, units, reference, method, params: dict, sigma_before, sigma_after,
                       rmse_before, rmse_after, converged, iterations, n_positions, **extra) -> dict:
    """The calibration JSON object (the contract keys first, then any `extra` keys)."""
    rec = {
        "format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION,
        "sensor": sensor, "units": units, "reference": float(reference), "method": method,
        "params": {k: float(params[k]) for k in PARAM_KEYS},
        "sigma_before": _finite_or_none(sigma_before), "sigma_after": _finite_or_none(sigma_after),
        "rmse_before": _finite_or_none(rmse_before), "rmse_after": _finite_or_none(rmse_after),
        "converged": bool(converged), "iterations": int(iterations), "n_positions": int(n_positions),
    }
    rec.update(extra)
    return rec


def save_json(path, obj) -> None:
    """Write `obj` as JSON (strict: no NaN or infinity). The text is made before the file is
    opened, so a value JSON cannot hold never leaves a truncated file behind."""
    text = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    with open(path, "w") as f:
        f.write(text)


def read_json(path):
    """The JSON value in the file `path`; a missing or unparsable file is an `InputError`."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None


def load_calibration(path) -> dict:
    """Load a calibration JSON and check its format, version and every contract key."""
    return check_calibration(read_json(path), os.fspath(path))


def check_calibration(rec, path: str) -> dict:
    """`rec` if it is a calibration object (format, version, every contract key, nine finite
    parameters), else an `InputError` that starts with `path` (a file, or where in one)."""
    if not isinstance(rec, dict):
        raise InputError(f"{path}: expected a JSON object")
    if rec.get("format") != CALIBRATION_FORMAT:
        raise InputError(f"{path}: format is {rec.get('format')!r}, expected {CALIBRATION_FORMAT!r}")
    # isinstance(True, int) and True == 1: a JSON true is not a version or a number here.
    if isinstance(rec.get("version"), bool) or rec.get("version") != CALIBRATION_VERSION:
        raise InputError(f"{path}: version {rec.get('version')!r} is not supported (this jaxcal reads version {CALIBRATION_VERSION})")
    missing = [k for k in CALIBRATION_KEYS if k not in rec]
    if missing:
        raise InputError(f"{path}: missing key(s) {', '.join(missing)}")
    params = rec["params"]
    if not isinstance(params, dict):
        raise InputError(f"{path}: 'params' must be an object")
    missing = [k for k in PARAM_KEYS if k not in params]
    if missing:
        raise InputError(f"{path}: params lack {', '.join(missing)}")
    bad = [k for k in PARAM_KEYS if isinstance(params[k], bool) or not isinstance(params[k], (int, float))
           or not math.isfinite(params[k])]
    if bad:
        raise InputError(f"{path}: params {', '.join(bad)} must be finite numbers")
    return rec


def run_labels(values) -> np.ndarray:
    """Run indices 0..k−1 (−1: not in a run) from a `run` column: empty, NaN or negative
    cells are rows outside any run; other values name runs in order of first appearance."""
    vals = np.asarray(values, dtype=object)
    out = np.full(len(vals), -1, dtype=int)
    names = {}
    for i, v in enumerate(vals):
        s = str(v).strip()
        if s == "" or s.lower() in ("nan", "none", "-"):
            continue
        try:
            if float(s) < 0:
                continue
        except ValueError:
            pass
        out[i] = names.setdefault(s if not _is_number(s) else str(float(s)), len(names))
    return out


def _is_number(s):
    try:
        float(s)
        return True
    except ValueError:
        return False
