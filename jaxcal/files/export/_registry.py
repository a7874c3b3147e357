"""The registry of targets and the one entry point, `export`."""

from __future__ import annotations

import dataclasses

from ...errors import InputError
from . import ardupilot, c, fusion, jsonfile, px4
from ._common import Compass, Sensor, resolve
from ._result import Export

FORMATS = {m.NAME: m for m in (ardupilot, px4, c, fusion, jsonfile)}


def export(cal: Sensor | Compass, fmt: str, *, instance: int | None = None, units: str | None = None,
           sensor: str | None = None, inclination: float | None = None, strict: bool = False,
           custom_rotation: bool = False) -> Export:
    """Export `cal` (from `load`) as target `fmt`.

    **Arguments:**
    - `instance`: the target's sensor number (ArduPilot 1–3, PX4 0–3; default the first).
    - `units`, `sensor`: override the calibration's (a calibration of an x,y,z file has none).
    - `inclination`: degrees, for the heading error a dropped rotation costs (default the
      calibration's `inclination_deg`, else 65°).
    - `strict`: refuse (`InputError`) when the target cannot represent the calibration exactly.
    - `custom_rotation`: a compass to ArduPilot: write its rotations to the body frame as
      custom orientations (CUST_ROT1/2); the targets that have it set `CUSTOM_ROTATION`.

    **Returns:** an `Export`. Bad input — an unknown format, an instance the target does not
    have, unknown units where physical ones are needed, `--units`/`--sensor` for a compass,
    `custom_rotation` for a target without it or a sensor calibration — raises `InputError`."""
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    target = FORMATS[fmt]
    if instance is not None and instance not in target.INSTANCES:
        if not target.INSTANCES:
            raise InputError(f"--instance: {fmt} has no sensor numbering")
        raise InputError(f"--instance {instance}: {fmt} numbers its sensors "
                         f"{', '.join(map(str, target.INSTANCES))}")
    inst = instance if instance is not None else (target.INSTANCES[0] if target.INSTANCES else None)
    if custom_rotation:
        if not getattr(target, "CUSTOM_ROTATION", False):
            have = [n for n, m in FORMATS.items() if getattr(m, "CUSTOM_ROTATION", False)]
            raise InputError(f"--custom-rotation: jaxcal writes no custom orientation for {fmt} (only for "
                             f"{', '.join(have)})")
        if not isinstance(cal, Compass):
            raise InputError("--custom-rotation needs a compass calibration (jaxcal compass --json): it writes the "
                             "rotation to the body frame, which a sensor calibration does not know")
    if isinstance(cal, Compass):
        if units is not None or sensor is not None:
            raise InputError("--units/--sensor apply to a sensor calibration, not a compass")
    else:
        cal = resolve(cal, units, sensor, need_units=False)
    options = {"custom_rotation": True} if custom_rotation else {}
    out = target.export(cal, instance=inst, inclination=inclination, **options)
    warnings = _warnings(cal)
    if warnings:
        out = dataclasses.replace(out, notes=out.notes + warnings)
    if strict and out.losses:
        raise InputError(f"--strict: {fmt} cannot represent this calibration exactly: "
                         + "; ".join(l.text for l in out.losses))
    return out


def _warnings(cal) -> tuple[str, ...]:
    """What the user should know before flashing: an unconverged fit, a flagged batch unit."""
    out = []
    triads = [("acc", cal.acc), ("mag", cal.mag)] if isinstance(cal, Compass) else [(None, cal)]
    for name, t in triads:
        rec, where = t.record, f"{name} calibration" if name else "the calibration"
        if rec.get("converged") is False:
            out.append(f"WARNING: {where} did not converge ({rec.get('reason', 'no reason given')})")
        if rec.get("flags"):
            out.append(f"WARNING: {where} was flagged in its batch: {', '.join(map(str, rec['flags']))}")
    return tuple(out)
