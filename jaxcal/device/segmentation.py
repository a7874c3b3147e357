"""Segmentation of a continuous recording into static positions (`jaxcal segment`).

**Input**: a record CSV (`jaxcal record`'s, or any CSV with the same column names) with
the three columns of at least one calibrated sensor, `acc_x..z` or `mag_x..z`; `gyro_x..z`,
`t` and `temp_c` are used when present. Any units or count scale: the noise-adaptive
thresholds are in each axis's own noise.

**Thresholds**: noise-adaptive by default (`jaxcal.device.stillness`): every axis of every
sensor present must be within `multiplier` × its own noise sd over a window, and each
interval is trimmed of its unsettled ends. With a `Stillness` (`--gyro-sd` / `--acc-sd`)
the fixed thresholds of gyro and accelerometer sd apply instead, untrimmed, as before.
Choosing the multiplier by the calibration cost needs a calibration, so it lives above
this layer, in `jaxcal.apps.segmentation`.

**Output**: one row per interval of at least `min_samples` samples (after trimming): the
`POSITION_COLUMNS` for a recording with gyro, acc and mag; otherwise those of the sensors
present (each with its `<sensor>_sd`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import InputError
from .stillness import (Noise, Stillness, adaptive_intervals, covered_intervals, find_still_intervals, noise_sd,
                        trim_settling, window_sd)

SENSORS = ("gyro", "acc", "mag")
#: The multiplier and the trim bound of `segment` without a reference to choose them by.
DEFAULT_MULTIPLIER = 4.0
DEFAULT_TRIM = 6.0


@dataclasses.dataclass(frozen=True)
class Recording:
    """The columns of a recording that segmentation uses: `data` sensor → (n, 3)."""

    path: str
    t: np.ndarray
    temp: np.ndarray
    data: dict

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(s for s in SENSORS if s in self.data)

    def __len__(self):
        return len(self.t)


def read_recording(path) -> Recording:
    """Read the sensor columns of a recording; refuses a file with no complete acc or mag
    triad, a triad with a column missing, and NaN or infinite values."""
    from ..files.io import read_table

    table = read_table(path)
    present, partial = [], []
    for s in SENSORS:
        cols = [f"{s}_{a}" for a in "xyz"]
        have = [c for c in cols if c in table.header]
        if len(have) == 3:
            present.append(s)
        elif have:
            partial.append(f"{', '.join(have)} without {', '.join(c for c in cols if c not in have)}")
    if partial:
        raise InputError(f"{table.path}: {'; '.join(partial)}: a sensor needs all three of its x, y, z columns")
    if not any(s in present for s in ("acc", "mag")):
        raise InputError(f"{table.path}: segment needs acc_x,acc_y,acc_z or mag_x,mag_y,mag_z columns (the "
                         f"sensor whose positions are averaged; gyro_x,gyro_y,gyro_z help find stillness) — "
                         f"header: {table.described()}")
    names = [f"{s}_{a}" for s in present for a in "xyz"]
    v = table.numeric(names)
    if not np.isfinite(v).all():
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise InputError(f"{table.path}: line {table.line[bad]} has a NaN or infinite {'/'.join(present)} value; "
                         f"remove those rows")
    t = table.numeric(["t"])[:, 0] if table.has("t") else np.arange(len(v), dtype=float)
    temp = table.numeric(["temp_c"])[:, 0] if table.has("temp_c") else np.full(len(v), np.nan)
    return Recording(table.path, t, temp, {s: v[:, 3 * i:3 * i + 3] for i, s in enumerate(present)})


def position_columns(sensors) -> tuple[str, ...]:
    """The positions file's columns for a recording with `sensors`."""
    from .positions import POSITION_COLUMNS

    if set(sensors) == set(SENSORS):
        return POSITION_COLUMNS
    return tuple(c for c in POSITION_COLUMNS if c.split("_")[0] not in SENSORS or c.split("_")[0] in sensors)


@dataclasses.dataclass
class Prepared:
    """A recording with what every multiplier shares: the columns stacked (n, k), their
    window sds and noise sds."""

    rec: Recording
    window: int
    x: np.ndarray
    sd: np.ndarray
    noise: Noise

    def noise_of(self, sensor: str) -> np.ndarray:
        i = self.rec.sensors.index(sensor)
        return self.noise.sd[3 * i:3 * i + 3]


def check_window(window: int, min_samples: int) -> None:
    if window < 2:
        raise InputError(f"--window must be at least 2 samples, got {window}")
    if min_samples < window:
        raise InputError(f"--min-samples ({min_samples}) must be at least --window ({window})")


def prepare(rec: Recording, window: int) -> Prepared:
    """Stack the columns and estimate the noise; refuses a recording shorter than a window."""
    if len(rec) < window:
        raise InputError(f"{rec.path}: {len(rec)} samples, fewer than one --window ({window}); "
                         f"record longer or pass a smaller --window")
    x = np.concatenate([rec.data[s] for s in rec.sensors], axis=1)
    sd = window_sd(x, window)
    noise = noise_sd(x, window)
    if noise.source != "initial rest" and noise.source != "quietest windows":
        raise InputError(f"{rec.path}: no still interval: in no window of --window ({window}) samples is every "
                         f"{'/'.join(rec.sensors)} axis near its quietest at once, so the unit is never still (or "
                         f"the noise cannot be told from motion); hold each position still for a few seconds")
    return Prepared(rec, window, x, sd, noise)


@dataclasses.dataclass
class SegmentResult:
    rows: list  # one dict per position (keys: `columns`)
    rejected: list  # lengths (samples) of still intervals too short to average
    samples: int
    columns: tuple = ()  # the positions file's columns
    sensors: tuple = ()
    multiplier: float | None = None  # None: fixed thresholds
    noise: Noise | None = None  # per-axis noise sd of the sensors stacked (adaptive)
    trimmed: int = 0  # samples cut off interval ends as unsettled
    intervals: list = dataclasses.field(default_factory=list)  # [start, stop) of every row
    trim: float | None = None  # the trim bound used (None: not trimmed)
    factors: dict | None = None  # sensor → its thresholds' factor, where not 1 (adaptive)


def _row(index: int, rec: Recording, a: int, b: int) -> dict:
    row = {"position": index}
    for s in rec.sensors:
        v = rec.data[s][a:b]
        row.update({f"{s}_{ax}": m for ax, m in zip("xyz", v.mean(axis=0))})
        row[f"{s}_sd"] = float(v.std(axis=0, ddof=1).max()) if b - a > 1 else math.nan
    row.update({"temp_c": float(np.mean(rec.temp[a:b])), "samples": b - a,
                "t_start": float(rec.t[a]), "t_end": float(rec.t[b - 1])})
    return row


def segment_recording(rec: Recording | Prepared, *, window: int = 64, min_samples: int = 100,
                      crit: Stillness | None = None, multiplier: float = DEFAULT_MULTIPLIER,
                      trim: float | None = DEFAULT_TRIM, factors: dict | None = None) -> SegmentResult:
    """Find the still intervals of `rec` and average each of at least `min_samples` samples.
    `crit`: fixed thresholds (gyro and acc sd), untrimmed; otherwise `multiplier` × each
    axis's noise sd, and the unsettled ends trimmed with the bound `trim` (in noise sds of a
    block mean, `stillness.trim_settling`; None: not trimmed). `factors` {sensor: f} scales
    a sensor's threshold and trim bound (default 1; math.inf: the sensor is not used to find
    stillness): a rocking that leaves the accelerometer's norm alone can show far above the
    gyro's or the magnetometer's noise."""
    check_window(window, min_samples)
    prep = rec if isinstance(rec, Prepared) else None
    rec = prep.rec if prep else rec
    if prep is not None and prep.window != window:
        raise ValueError(f"prepared for --window {prep.window}, asked for {window}")
    if crit is not None:
        if not any(s in rec.sensors for s in ("gyro", "acc")):
            raise InputError(f"{rec.path}: fixed thresholds (--gyro-sd, --acc-sd) need gyro_* or acc_* columns; "
                             f"drop them for thresholds from the recording's own noise")
        n = len(rec)
        if {"gyro", "acc"} <= set(rec.sensors):  # the original path, bit for bit
            spans = find_still_intervals(rec.data["gyro"], rec.data["acc"], window=window, crit=crit)
        elif n < window:
            spans = []
        else:
            s = "gyro" if "gyro" in rec.sensors else "acc"
            limit = crit.gyro_sd if s == "gyro" else crit.acc_sd
            spans = covered_intervals(window_sd(rec.data[s], window).max(axis=1) <= limit, n, window)
        noise, trimmed = None, 0
    else:
        if not multiplier > 0:
            raise InputError(f"--multiplier must be positive, got {multiplier}")
        if trim is not None and not trim > 0:
            raise InputError(f"--trim-sd must be positive, got {trim}")
        factors = {s: float(f) for s, f in (factors or {}).items() if s in rec.sensors}
        if not all(f > 0 for f in factors.values()):
            raise InputError(f"sensor factors must be positive, got {factors}")
        if all(math.isinf(factors.get(s, 1.0)) for s in rec.sensors):
            raise InputError("at least one sensor must find stillness (a factor below infinity)")
        prep = prep or prepare(rec, window)
        noise = prep.noise
        scale = noise.sd * np.repeat([factors.get(s, 1.0) for s in rec.sensors], 3)
        spans = adaptive_intervals(prep.x, scale, multiplier, window=window, sd=prep.sd)
        trimmed = 0
        if trim is not None:
            z = prep.x / scale
            block = max(4, window // 8)
            cut = [trim_settling(z, a, b, block=block, bound=trim) for a, b in spans]
            trimmed = sum((b - a) - (d - c) for (a, b), (c, d) in zip(spans, cut))
            spans = cut
    res = SegmentResult([], [], len(rec), position_columns(rec.sensors), rec.sensors,
                        None if crit is not None else float(multiplier), noise, trimmed,
                        trim=None if crit is not None else trim, factors=None if crit is not None else factors)
    for a, b in spans:
        if b - a < min_samples:
            res.rejected.append(b - a)
            continue
        res.rows.append(_row(len(res.rows), rec, a, b))
        res.intervals.append((a, b))
    return res


def segment(path, *, window: int = 64, min_samples: int = 100, crit: Stillness | None = None,
            multiplier: float = DEFAULT_MULTIPLIER, trim: float | None = DEFAULT_TRIM,
            factors: dict | None = None) -> SegmentResult:
    """Find the still intervals of a record file (see the module docstring) and average
    each one of at least `min_samples` samples into a position."""
    check_window(window, min_samples)
    return segment_recording(read_recording(path), window=window, min_samples=min_samples, crit=crit,
                             multiplier=multiplier, trim=trim, factors=factors)
