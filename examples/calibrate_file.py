"""Calibrate one sensor from a positions CSV, save the calibration JSON, apply it.

    python examples/calibrate_file.py                       # the bundled ADIS16405 magnetometer
    python examples/calibrate_file.py my_mag.csv --reference 488.75 --out my_mag.json

A positions CSV has `x,y,z` (or `mag_x,mag_y,mag_z` / `acc_x,acc_y,acc_z`) columns, one row
per static position (rows sharing a `position` value are averaged). The reference is the
known magnitude in the file's units: 1000 for an accelerometer in mg; the local field for a
magnetometer (below: from the IGRF, if ppigrf is installed).
"""

import argparse

import numpy as np

import jaxcal
from jaxcal.apps import igrf
from jaxcal.sim.demo import data_file

ap = argparse.ArgumentParser()
ap.add_argument("file", nargs="?", default=str(data_file("adis16405_mag.csv")))
ap.add_argument("--sensor", default="mag", choices=("acc", "mag"))
ap.add_argument("--reference", type=float, default=481.25, help="|y| in the file's units (default: the paper's 481.25 mG)")
ap.add_argument("--method", default="thinshell", choices=list(jaxcal.ENGINES))
ap.add_argument("--out", default="calibration.json")
args = ap.parse_args()

positions = jaxcal.read_positions(args.file, args.sensor)  # averages rows of one position
cal = jaxcal.calibrate(positions.xyz, args.reference, method=args.method)

print(f"{args.file}: {cal.n_positions} positions, {cal.method}: {cal.reason}")
for key, value in jaxcal.model.to_dict(cal.params).items():
    sd = cal.crb_sd.get(key)
    print(f"  {key:<13} {value:>10.4f}" + (f"   (CRB sd {sd:.2g})" if sd is not None else ""))
print(f"  norm RMSE {cal.rmse_before:.3f} -> {cal.rmse_after:.3f} {positions.units}")

# The JSON is what `jaxcal heading --mag-cal` and `jaxcal.load_calibration` read.
jaxcal.files.io.save_json(args.out, cal.to_json(sensor=positions.sensor, units=positions.units))
print(f"wrote {args.out}")

# Apply it: eq. 5 of the paper, y_p = T SF (y_m - b), on any readings of the same sensor.
params = jaxcal.model.from_dict(jaxcal.load_calibration(args.out)["params"])
corrected = np.asarray(jaxcal.model.apply(params, positions.xyz))
print(f"  |y| after: {np.linalg.norm(corrected, axis=1).min():.2f} .. {np.linalg.norm(corrected, axis=1).max():.2f}")

# Where the reference comes from for a magnetometer: the IGRF at the place and date.
try:
    f = igrf.field(50.10, 14.39, 0.3, "2011-09-09")  # Prague, the paper's measurement date
    print(f"IGRF ({igrf.model_name()}) at 50.10 N, 14.39 E, 0.3 km, 2011-09-09: |F| = "
          f"{f.magnitude('mG'):.2f} mG, inclination {f.inclination_deg:.2f}, declination {f.declination_deg:.2f} deg")
except jaxcal.InputError as e:  # ppigrf not installed
    print(f"(no IGRF: {e})")
