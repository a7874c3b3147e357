"""`jaxcal apply`: the calibrated vector of every row of a recording or positions file.

It is `jaxcal.core.model.apply` on the file's rows — the function every export is tested
against — with no averaging: row i of the output is row i of the input.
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
    # TODO(issue 15): compass calibrations — calibrated acc_* and mag_* in the body frame plus
    # pitch_deg, roll_deg, heading_deg per row. The lead wires this to the compass module's
    # `attitude(compass, acc_raw, mag_raw)` once it lands; until then it refuses.
    raise InputError("jaxcal apply does not read compass calibrations yet (issue 15); "
                     "export one with jaxcal export --format json or apply each triad's calibration")


def apply_file(calibration, path) -> dict[str, np.ndarray]:
    """`apply_table` of the calibration file `calibration` on the CSV file `path`."""
    cal = load(calibration)
    table = io.read_table(path)
    if isinstance(cal, Compass):
        return apply_compass(cal, table)
    return apply_table(cal, table)
