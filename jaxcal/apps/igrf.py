"""The Earth's field from the International Geomagnetic Reference Field, for the reference
magnitude |F| of a magnetometer calibration and the declination of a heading.

    F, inclination, declination = jaxcal.apps.igrf.field(50.10, 14.39, 0.3, "2011-09-09")
    ref_mG = jaxcal.apps.igrf.reference(50.10, 14.39, 0.3, "2011-09-09", units="mG")

The field comes from ppigrf (pure Python, ships its coefficient file, works offline), the
optional `geo` extra: `pip install 'jaxcal[geo]'`. `model_name()` says which IGRF generation
the installed ppigrf carries (IGRF-14 for ppigrf 2.1). Inclination is positive down,
declination positive east (the conventions of `jaxcal.apps.heading` and `jaxcal.sim.simulator`).

The paper (Šipoš et al. 2012) used |F| = 0.48125 G from IGRF-11 for its site; IGRF-14 gives
48 875 nT at 50.10° N, 14.39° E, 0.3 km on 2011-09-09 (the paper does not give its site).
"""

from __future__ import annotations

import datetime
import math
import os
from typing import NamedTuple

from ..errors import InputError

#: nT per unit of each supported field unit (1 G = 1e5 nT, 1 mG = 100 nT, 1 µT = 1000 nT).
UNITS = {"nT": 1.0, "uT": 1e3, "µT": 1e3, "mG": 100.0, "G": 1e5}
#: The units of a CLI choice (ASCII spellings).
UNIT_CHOICES = ("nT", "uT", "mG", "G")

_INSTALL = "pip install 'jaxcal[geo]'"
_ALT_RANGE_KM = (-10.0, 1000.0)


class IGRFField(NamedTuple):
    """The main field at a place and date: |F| (nT), inclination (deg, positive down) and
    declination (deg, positive east). Unpacks as `(magnitude_nt, inclination_deg,
    declination_deg)`."""

    magnitude_nt: float
    inclination_deg: float
    declination_deg: float

    def magnitude(self, units: str = "nT") -> float:
        """|F| in `units` (nT, uT/µT, mG, G)."""
        return convert(self.magnitude_nt, units)

    def simulator_field(self):
        """The same field as a `jaxcal.sim.simulator.Field` (mG), to simulate a session at the place."""
        from ..sim.simulator import Field

        return Field(magnitude=self.magnitude("mG"), inclination_deg=self.inclination_deg,
                     declination_deg=self.declination_deg)


def convert(value_nt: float, units: str) -> float:
    """A field value in nT converted to `units` (nT, uT or µT, mG, G)."""
    if units not in UNITS:
        raise InputError(f"unknown field unit {units!r}; use one of {', '.join(UNIT_CHOICES)}")
    return float(value_nt) / UNITS[units]


def _ppigrf():
    try:
        import ppigrf
    except ImportError as e:  # ppigrf itself, or its pandas dependency
        missing = getattr(e, "name", None) or "ppigrf"
        raise InputError(f"the IGRF field needs ppigrf ({missing} is not installed): {_INSTALL}") from None
    return ppigrf


def _coefficient_file(ppigrf) -> str | None:
    mod = getattr(ppigrf, "ppigrf", None)
    return getattr(mod, "shc_fn", None)


def _read_header(path):
    """(model name, first year, last year) from an .shc coefficient file's header."""
    name, years = None, None
    with open(path) as f:
        for line in f:
            if line.startswith("#"):
                if name is None:
                    words = line.lstrip("#").split()
                    if len(words) >= 2 and words[0].upper() == "IGRF" and words[1].isdigit():
                        name = f"IGRF-{words[1]}"
                continue
            parts = line.split()
            years = (float(parts[-2]), float(parts[-1]))  # N_MIN N_MAX NTIMES SP_ORDER N_STEPS start end
            break
    return name, years


def model_name() -> str:
    """The IGRF generation of the installed ppigrf's default coefficient file, e.g. 'IGRF-14'."""
    path = _coefficient_file(_ppigrf())
    if path and os.path.exists(path):
        name, _ = _read_header(path)
        if name:
            return name
        return os.path.splitext(os.path.basename(path))[0]
    return "IGRF"


def parse_date(date) -> datetime.date:
    """A `datetime.date`, `datetime.datetime` or 'YYYY-MM-DD' string as a date."""
    if isinstance(date, datetime.datetime):
        return date.date()
    if isinstance(date, datetime.date):
        return date
    try:
        return datetime.date.fromisoformat(str(date).strip())
    except ValueError:
        raise InputError(f"date {date!r} is not a calendar date YYYY-MM-DD (e.g. 2011-09-09)") from None


def _check_place(lat_deg, lon_deg, alt_km):
    for name, v in (("latitude", lat_deg), ("longitude", lon_deg), ("altitude", alt_km)):
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{name} {v!r} is not a finite number")
    if not -90.0 <= lat_deg <= 90.0:
        raise InputError(f"latitude {lat_deg} is outside -90..90 deg (positive north)")
    if not -360.0 <= lon_deg <= 360.0:
        raise InputError(f"longitude {lon_deg} is outside -360..360 deg (positive east)")
    lo, hi = _ALT_RANGE_KM
    if not lo <= alt_km <= hi:
        raise InputError(f"altitude {alt_km} km is outside {lo:g}..{hi:g} km; give it in kilometres (300 m is 0.3)")


def field(lat_deg: float, lon_deg: float, alt_km: float, date) -> IGRFField:
    """The IGRF main field at a place and date.

    **Arguments:**
    - `lat_deg`, `lon_deg`: geodetic latitude (positive north) and longitude (positive east).
    - `alt_km`: height above the WGS-84 ellipsoid in km.
    - `date`: 'YYYY-MM-DD', a `datetime.date` or `datetime.datetime` (within the model's years).

    **Returns:** `IGRFField(magnitude_nt, inclination_deg, declination_deg)`.

    Raises `InputError` when ppigrf is missing (naming `pip install 'jaxcal[geo]'`), for a
    place out of range, or a date the model does not cover."""
    lat_deg, lon_deg, alt_km = (float(x) if isinstance(x, (int, float)) else x for x in (lat_deg, lon_deg, alt_km))
    _check_place(lat_deg, lon_deg, alt_km)
    day = parse_date(date)
    ppigrf = _ppigrf()
    path = _coefficient_file(ppigrf)
    if path and os.path.exists(path):
        name, years = _read_header(path)
        if years is not None:
            frac = day.year + (day.timetuple().tm_yday - 1) / 365.25
            if not years[0] <= frac <= years[1]:
                raise InputError(f"date {day.isoformat()} is outside {name or 'the IGRF'}'s years "
                                 f"{years[0]:g}..{years[1]:g}")
    import numpy as np

    be, bn, bu = ppigrf.igrf(lon_deg, lat_deg, alt_km, datetime.datetime(day.year, day.month, day.day))
    be, bn, bu = (float(np.ravel(x)[0]) for x in (be, bn, bu))
    h = math.hypot(be, bn)
    return IGRFField(
        magnitude_nt=math.sqrt(be * be + bn * bn + bu * bu),
        inclination_deg=math.degrees(math.atan2(-bu, h)),
        declination_deg=math.degrees(math.atan2(be, bn)),
    )


def reference(lat_deg: float, lon_deg: float, alt_km: float, date, units: str = "mG") -> float:
    """|F| of the IGRF at a place and date in `units` (the reference of a magnetometer
    calibration; `mag_*` columns are in mG)."""
    return field(lat_deg, lon_deg, alt_km, date).magnitude(units)


# --- command-line helpers (used by `jaxcal calibrate` and `jaxcal heading`) ------------

PLACE_OPTIONS = ("lat", "lon", "alt_km", "date")


def add_place_arguments(p, purpose: str) -> None:
    """Add --lat, --lon, --alt-km, --date to an argparse parser."""
    g = p.add_argument_group(f"place and date for the IGRF {purpose} (needs ppigrf: {_INSTALL})")
    g.add_argument("--lat", type=float, metavar="DEG", help="geodetic latitude, positive north")
    g.add_argument("--lon", type=float, metavar="DEG", help="longitude, positive east")
    g.add_argument("--alt-km", type=float, metavar="KM", help="height above the ellipsoid in km (default 0)")
    g.add_argument("--date", metavar="YYYY-MM-DD", help="date of the measurement")


def place_given(args) -> bool:
    """Whether any of --lat, --lon, --alt-km, --date was given."""
    return any(getattr(args, k, None) is not None for k in PLACE_OPTIONS)


def field_from_args(args) -> tuple[IGRFField, str]:
    """The IGRF field at --lat/--lon/--alt-km/--date, and a one-line description of it."""
    missing = [f"--{k.replace('_', '-')}" for k in ("lat", "lon", "date") if getattr(args, k, None) is None]
    if missing:
        raise InputError(f"the IGRF needs {', '.join(missing)} (and --alt-km, default 0): "
                         "e.g. --lat 50.10 --lon 14.39 --alt-km 0.3 --date 2011-09-09")
    alt = 0.0 if args.alt_km is None else args.alt_km
    f = field(args.lat, args.lon, alt, args.date)
    ns, ew = ("N" if args.lat >= 0 else "S"), ("E" if args.lon >= 0 else "W")
    d = f.declination_deg
    text = (f"{model_name()} at {abs(args.lat):g} {ns}, {abs(args.lon):g} {ew}, {alt:g} km on "
            f"{parse_date(args.date).isoformat()}: |F| = {f.magnitude_nt:.1f} nT, inclination "
            f"{f.inclination_deg:.2f} deg, declination {abs(d):.2f} deg {'E' if d >= 0 else 'W'}")
    return f, text
