"""`jaxcal export` beyond each target's correction formula: what a firmware's versions and
loaders do to the numbers, and what a vector export of a compass cannot hold. Transcribed
independently (here, not from jaxcal's export code) from:

- x-io Fusion v1.0.0–v1.1.2 Fusion/FusionCalibration.h `FusionCalibrationMagnetic`:
  `FusionVectorSubtract(FusionMatrixMultiplyVector(softIronMatrix, uncalibrated),
  hardIronOffset)`, i.e. S·m − h (v1.2.0 changed it to S·(m − h)).
"""

import re

import numpy as np
from test_export import MAG, c_initialisers, raw_readings, record, truth

from jaxcal.files import io
from jaxcal.files.export import export, load


def fusion_v1_1_magnetic(soft_iron, hard_iron, raw):
    s = np.array(soft_iron).reshape(3, 3)  # row-major FusionMatrix
    return raw @ s.T - np.array(hard_iron)


def test_fusion_names_the_offset_of_its_older_magnetic_model(tmp_path):
    p = tmp_path / "mag.json"
    io.save_json(p, record(MAG))
    res = export(load(p), "fusion")
    v = c_initialisers(res.text)
    m = re.search(r"v1\.0\.0-v1\.1\.2 computed softIronMatrix \* uncalibrated - hardIronOffset: there the offset\n"
                  r" \* is softIronMatrix \* the above, \{([^}]*)\}", res.text)
    old = [float(x.rstrip("f")) for x in m.group(1).split(",")]
    raw = raw_readings(MAG, 481.25)
    np.testing.assert_allclose(fusion_v1_1_magnetic(v["softIronMatrix"], old, raw), truth(MAG, raw), rtol=1e-6,
                               atol=1e-6 * 481.25)
    # the current model's offset in the older formula would be off by (S - I) b: the two differ
    assert not np.allclose(old, v["hardIronOffset"], rtol=0, atol=1e-4)
    assert "v1.2.0" in " ".join(res.notes)
