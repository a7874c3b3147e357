"""Export a calibration in the convention, units and names of the firmware that applies it.

    result = export(load("mag.json"), "ardupilot", instance=2)
    result.text      # the file to write (a Mission Planner parameter file here)
    result.losses    # what the target could not represent, as numbers (empty: exact)

One module per target, each with `NAME`, `DESCRIPTION`, `INSTANCES` (the target's own
numbering, first = default; empty when the target has none) and `export(cal, *, instance,
inclination)` taking a sensor or a compass calibration (`CUSTOM_ROTATION` = True where it also
takes `custom_rotation`). `FORMATS` is the registry the CLI's choices and the tests loop over.
"""

from __future__ import annotations

from ._common import Compass as Compass
from ._common import Sensor as Sensor
from ._common import load as load
from ._common import resolve as resolve
from ._registry import FORMATS as FORMATS
from ._registry import export as export
from ._result import Export as Export
from ._result import Loss as Loss
