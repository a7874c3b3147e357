"""`jaxcal apply`: the calibrated vector of every row of a recording or positions file.

It is `jaxcal.core.model.apply` on the file's rows — the function every export is tested
against — with no averaging: row i of the output is row i of the input. A compass
calibration gives both vectors in the body frame and the attitude of every row.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..files import io
from ..files.export import Compass, Sensor, load

#: Columns copied from the input to the output, when present, so that rows can be matched.
KEEP = ("t", "seq", "unit", "position")


def apply_table(cal: Sensor, table: io.Table) -> dict[str, np.ndarray]:
    """Calibrate the sensor's columns of `table` (acc_*/mag_* for the calibration's sensor,
    else x,y,z). Returns the output columns: `KEEP` columns present, then the calibrated
    columns under the input's names. Invalid (NaN) rows stay NaN."""
    from ..core import model

    cols, _, _ = io.sensor_columns(table, cal.sensor)
    raw = table.numeric(cols)
    out = np.asarray(model.apply(cal.params, raw))
    res = {k: table.text(k) for k in KEEP if table.has(k)}
    res.update({c: out[:, i] for i, c in enumerate(cols)})
    return res


def apply_compass(cal: Compass, table: io.Table) -> dict[str, np.ndarray]:
    """A compass calibration on a paired file (acc_* and mag_* columns): the calibrated
    specific force and field of every row in the body frame (`core.compass.body_vectors`),
    then `pitch_deg`, `roll_deg`, `heading_deg` and `heading_sd_deg` as `jaxcal heading
    --compass` gives them (`apps.compass.compass_attitude`; magnetic heading plus the compass's
    own heading offset, no declination)."""
    import jax.numpy as jnp

    from ..core import compass as cm
    from ..files.compass_json import compass_from_record
    from .compass import compass_attitude

    need = [f"{s}_{a}" for s in ("acc", "mag") for a in "xyz"]
    missing = [c for c in need if c not in table.header]
    if missing:
        raise InputError(f"{table.path}: a compass calibration needs columns {', '.join(missing)} "
                         f"(header: {table.described()})")
    raw = table.numeric(need)
    acc, mag = raw[:, :3], raw[:, 3:]
    c = compass_from_record(cal.record, table.path)[0]
    a_b, m_b = (np.asarray(v) for v in cm.body_vectors(c, jnp.asarray(acc), jnp.asarray(mag)))
    pitch, roll, psi, sd = compass_attitude(cal.record, acc, mag)
    res = {k: table.text(k) for k in KEEP if table.has(k)}
    res.update({f"acc_{a}": a_b[:, i] for i, a in enumerate("xyz")})
    res.update({f"mag_{a}": m_b[:, i] for i, a in enumerate("xyz")})
    res.update({"pitch_deg": pitch, "roll_deg": roll, "heading_deg": psi, "heading_sd_deg": sd})
    return res


def apply_file(calibration, path) -> dict[str, np.ndarray]:
    """`apply_table` of the calibration file `calibration` on the CSV file `path`."""
    cal = load(calibration)
    table = io.read_table(path)
    if isinstance(cal, Compass):
        return apply_compass(cal, table)
    return apply_table(cal, table)
