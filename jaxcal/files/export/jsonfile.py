"""JSON: the calibration as plain numbers for any other language — `bias` and `matrix`
with y = matrix · (raw − bias), its units, and the source calibration record unchanged.
Exact for a sensor calibration. A compass gives both triads in the body frame (as the C
target does); its cubic terms and heading offset are not in the formula (`dropped` says so).
"""

from __future__ import annotations

import json

from ._common import Compass
from ._compass import compass_losses
from ._result import Export

NAME = "json"
DESCRIPTION = "JSON: bias, matrix and units (y = matrix * (raw - bias)), with the source record"
INSTANCES = ()
EXPORT_FORMAT = "jaxcal.export"


def _triad(sensor, units, m, b):
    return {"sensor": sensor, "units": units, "bias": [float(x) for x in b],
            "matrix": [[float(x) for x in row] for row in m]}


def export(cal, *, instance=None, inclination=None) -> Export:
    losses = compass_losses(cal, inclination) if isinstance(cal, Compass) else []
    if isinstance(cal, Compass):
        triads = [_triad("acc", cal.acc.units, cal.body @ cal.acc.matrix, cal.acc.bias),
                  _triad("mag", cal.mag.units, cal.body @ cal.mag_to_acc @ cal.mag.matrix, cal.mag.bias)]
        frame = "body"
    else:
        triads = [_triad(cal.sensor, cal.units, cal.matrix, cal.bias)]
        frame = "platform"
    obj = {"format": EXPORT_FORMAT, "version": 1, "formula": "y = matrix * (raw - bias)", "frame": frame,
           "triads": triads, "dropped": [l.text for l in losses], "source": cal.record}
    values = {f"{t['sensor']}.bias[{i}]": t["bias"][i] for t in triads for i in range(3)}
    values.update({f"{t['sensor']}.matrix[{i}][{j}]": t["matrix"][i][j] for t in triads for i in range(3) for j in range(3)})
    return Export(NAME, json.dumps(obj, indent=2, allow_nan=False) + "\n", values, tuple(losses))
