"""A calibration store: one JSON file per calibration, in a directory a user can read,
copy and version — no database server.

    <store>/<unit>/<date>-<sensor>.json
    {"format": "jaxcal.store", "version": 1, "unit": "SN1042", "sensor": "mag",
     "date": "2026-12-15T09:00:00+00:00", "jaxcal_version": "0.3.0", "source": "mag.json",
     "calibration": {<the calibration JSON, unchanged>}}

The store is `--store DIR`, else `$JAXCAL_STORE`, else the user data directory
(`$XDG_DATA_HOME/jaxcal/store`, `~/.local/share/jaxcal/store`). `get` returns a unit's
calibration in force at a date; `history` lists a unit's calibrations with the drift between
consecutive ones of a sensor: each parameter's change over the combined CRB sd of the two
(`crb_sd` of the calibration JSON), so |z| ≫ 1 is a change the noise cannot explain.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
import re

from ..core.conventions import PARAM_KEYS
from ..errors import InputError
from . import io

STORE_FORMAT = "jaxcal.store"
STORE_VERSION = 1
COMPASS_FORMAT = "jaxcal.compass"


def default_dir() -> str:
    """`$JAXCAL_STORE`, else `$XDG_DATA_HOME/jaxcal/store`, else `~/.local/share/jaxcal/store`."""
    if os.environ.get("JAXCAL_STORE"):
        return os.environ["JAXCAL_STORE"]
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return os.path.join(base, "jaxcal", "store")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxcal")
    except PackageNotFoundError:
        return "0.0.0+unknown"


def parse_date(text: str, *, end_of_day: bool = False) -> dt.datetime:
    """An ISO-8601 date or date-time (UTC when no zone is given). A bare date means its start,
    or with `end_of_day` its end (so `--at 2026-12-15` includes that day's calibrations)."""
    try:
        if re.fullmatch(r"\d{4}-\d{2}-\d{2}", text):
            d = dt.datetime.fromisoformat(text)
            if end_of_day:
                d += dt.timedelta(days=1, microseconds=-1)
        else:
            d = dt.datetime.fromisoformat(text)
    except ValueError:
        raise InputError(f"{text!r} is not a date; use ISO 8601 such as 2026-12-15 or 2026-12-15T09:30") from None
    return d if d.tzinfo else d.replace(tzinfo=dt.UTC)


def _safe(unit: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]", "_", unit).lstrip(".")
    if not name:
        raise InputError(f"unit serial {unit!r} has no usable characters")
    return name


def _check(rec, where: str) -> str:
    """The sensor of a calibration record ('compass' for a compass); refuses anything else."""
    fmt = rec.get("format") if isinstance(rec, dict) else None
    if fmt == COMPASS_FORMAT:
        return "compass"
    if fmt != io.CALIBRATION_FORMAT:
        raise InputError(f"{where}: format is {fmt!r}; the store keeps {io.CALIBRATION_FORMAT!r} or "
                         f"{COMPASS_FORMAT!r} calibrations")
    io.check_calibration(rec, where)
    return rec.get("sensor") or "sensor"


@dataclasses.dataclass(frozen=True)
class Entry:
    """One stored calibration."""

    path: str
    unit: str
    sensor: str
    date: dt.datetime
    jaxcal_version: str
    calibration: dict
    source: str | None = None


def add(store_dir, calibration, unit: str, *, date=None, source: str | None = None) -> str:
    """Store `calibration` (a record dict, or the path of a calibration JSON) for `unit`.
    `date`: a datetime or ISO text (default now, UTC). Returns the new file's path."""
    if not unit or not str(unit).strip():
        raise InputError("a unit serial is needed (--unit SERIAL)")
    unit = str(unit).strip()
    if isinstance(calibration, (str, os.PathLike)):
        source = source or os.fspath(calibration)
        calibration = io.read_json(calibration)
    sensor = _check(calibration, source or f"unit {unit}")
    when = date if isinstance(date, dt.datetime) else (parse_date(date) if date else dt.datetime.now(dt.UTC))
    when = when if when.tzinfo else when.replace(tzinfo=dt.UTC)
    folder = os.path.join(os.fspath(store_dir), _safe(unit))
    os.makedirs(folder, exist_ok=True)
    stem = when.astimezone(dt.UTC).strftime("%Y%m%dT%H%M%S%fZ") + f"-{_safe(sensor)}"
    path, k = os.path.join(folder, stem + ".json"), 1
    while os.path.exists(path):
        path, k = os.path.join(folder, f"{stem}-{k}.json"), k + 1
    obj = {"format": STORE_FORMAT, "version": STORE_VERSION, "unit": unit, "sensor": sensor,
           "date": when.isoformat(), "jaxcal_version": _version(), "source": source, "calibration": calibration}
    tmp = path + ".tmp"
    io.save_json(tmp, obj)
    os.replace(tmp, path)  # a crash never leaves half an entry
    return path


def add_batch(store_dir, batch, *, sensor: str | None = None, units: str | None = None, date=None,
              source: str | None = None) -> list[str]:
    """Store every passing unit of a batch: `batch` is a `jaxcal.apps.batch.BatchResult`
    (units with no flag, `BatchResult.ok`; records from `record(i, sensor=, units=)`) or an
    iterable of calibration records with a `unit` key (the files of `jaxcal batch
    --json-dir`; those with `flags` or not converged are skipped). One date for all (default
    now). Returns the paths written, in unit order."""
    when = date if isinstance(date, dt.datetime) else (parse_date(date) if date else dt.datetime.now(dt.UTC))
    out = []
    if hasattr(batch, "record") and hasattr(batch, "ok"):
        for i, ok in enumerate(batch.ok):
            if ok:
                rec = batch.record(i, sensor=sensor, units=units)
                out.append(add(store_dir, rec, str(batch.unit[i]), date=when, source=source))
        return out
    for rec in batch:
        if not isinstance(rec, dict) or "unit" not in rec:
            raise InputError("add_batch takes a BatchResult or calibration records with a 'unit' key")
        if rec.get("flags") or not rec.get("converged", False):
            continue
        out.append(add(store_dir, rec, str(rec["unit"]), date=when, source=source))
    return out


def _read(path) -> Entry:
    try:
        with open(path) as f:
            obj = json.load(f)
        if obj.get("format") != STORE_FORMAT:
            raise ValueError
        return Entry(path=path, unit=obj["unit"], sensor=obj["sensor"], date=parse_date(obj["date"]),
                     jaxcal_version=obj.get("jaxcal_version"), calibration=obj["calibration"], source=obj.get("source"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError, InputError):
        raise InputError(f"{path}: not a jaxcal store entry; remove or fix it") from None


def entries(store_dir, unit: str | None = None) -> list[Entry]:
    """Every entry (of `unit`), oldest first."""
    root = os.fspath(store_dir)
    if not os.path.isdir(root):
        return []
    folders = [_safe(unit)] if unit is not None else sorted(os.listdir(root))
    out = []
    for d in folders:
        folder = os.path.join(root, d)
        if not os.path.isdir(folder):
            continue
        out += [_read(os.path.join(folder, n)) for n in sorted(os.listdir(folder)) if n.endswith(".json")]
    if unit is not None:
        out = [e for e in out if e.unit == unit]
    return sorted(out, key=lambda e: (e.unit, e.date))


def get(store_dir, unit: str, *, at=None, sensor: str | None = None) -> Entry:
    """The calibration of `unit` in force at `at` (the latest one not after it; default the
    latest). A unit with calibrations of several sensors needs `sensor`."""
    es = entries(store_dir, unit)
    if not es:
        raise InputError(f"no calibration of unit {unit!r} in {os.fspath(store_dir)}")
    if sensor is not None:
        es = [e for e in es if e.sensor == sensor]
        if not es:
            raise InputError(f"unit {unit!r} has no {sensor} calibration")
    elif len({e.sensor for e in es}) > 1:
        raise InputError(f"unit {unit!r} has calibrations of {', '.join(sorted({e.sensor for e in es}))}; "
                         f"say which with --sensor")
    if at is not None:
        limit = at if isinstance(at, dt.datetime) else parse_date(at, end_of_day=True)
        es = [e for e in es if e.date <= limit]
        if not es:
            raise InputError(f"unit {unit!r} has no calibration on or before {at}")
    return es[-1]


@dataclasses.dataclass(frozen=True)
class Drift:
    """The change from one calibration to the next of one unit and sensor: per parameter
    (JSON keys and units) the change and the change over the combined CRB sd (None where
    either calibration has no finite `crb_sd`)."""

    before: Entry
    after: Entry
    change: dict
    z: dict

    @property
    def worst(self) -> tuple[str | None, float | None]:
        zs = {k: abs(v) for k, v in self.z.items() if v is not None}
        if not zs:
            return None, None
        k = max(zs, key=zs.get)
        return k, self.z[k]


def _sd(rec, k):
    v = (rec.get("crb_sd") or {}).get(k)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def drift(before: Entry, after: Entry) -> Drift:
    a, b = before.calibration, after.calibration
    if "params" not in a or "params" not in b:
        raise InputError("drift compares sensor calibrations (not compass records)")
    change, z = {}, {}
    for k in PARAM_KEYS:
        d = float(b["params"][k]) - float(a["params"][k])
        change[k] = d
        s1, s2 = _sd(a, k), _sd(b, k)
        z[k] = d / math.hypot(s1, s2) if s1 is not None and s2 is not None and math.hypot(s1, s2) > 0 else None
    return Drift(before, after, change, z)


def history(store_dir, unit: str) -> list[tuple[Entry, Drift | None]]:
    """A unit's calibrations, oldest first, each with its drift from the previous calibration
    of the same sensor (None for the first)."""
    last, out = {}, []
    for e in entries(store_dir, unit):
        prev = last.get(e.sensor)
        out.append((e, drift(prev, e) if prev is not None and e.sensor != "compass" else None))
        last[e.sensor] = e
    return out
