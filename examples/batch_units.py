"""Calibrate a production run: many units in one vmapped computation, with QA flags.

    python examples/batch_units.py                 # 200 simulated ADIS16405 magnetometers
    python examples/batch_units.py --units 5000
    python examples/batch_units.py --units 50 --input-out line.csv   # also the input, for `jaxcal batch`

Simulates a batch of units drawn from data-sheet tolerances (the paper's 21-position
protocol each), spoils a few of them the way a production line does (a NaN row, a unit
turned about one axis only, a short session), calibrates all of them with one call, and
writes the per-unit CSV that `jaxcal batch` writes. Nothing is lost: every unit gets a row,
and the bad ones are flagged, not raised.
"""

import argparse
import time

import numpy as np

from jaxcal.core import model
from jaxcal.sim import simulator
from jaxcal.apps.batch import QA, calibrate_batch
from jaxcal.files.io import write_csv

ap = argparse.ArgumentParser()
ap.add_argument("--units", type=int, default=200)
ap.add_argument("--method", default="lm")
ap.add_argument("--out", default="batch_results.csv")
ap.add_argument("--input-out", metavar="FILE", help="also write the run's positions as one CSV with a unit column "
                "(what `jaxcal batch FILE --sensor mag --reference 481.25` reads)")
args = ap.parse_args()

# A production run: random units (data-sheet tolerances), 21 paper positions each.
sims = [simulator.simulate(preset="adis16405-random", sensor="mag", seed=i) for i in range(args.units)]
positions = [s.mag for s in sims]
truth = np.stack([np.asarray(model.to_vector(s.truth["mag"])) for s in sims])
positions[1] = positions[1].copy()
positions[1][4] = np.nan                                                    # a dropped sample
C = simulator.rotation(np.arange(0, 360, 30.0), 0.0, 0.0)
positions[2] = simulator.simulate(sensor="mag", rotations=C, seed=2).mag    # turned about z only
positions[3] = positions[3][:6]                                             # a session cut short

names = [f"SN{1000 + i}" for i in range(args.units)]
if args.input_out:
    xyz = np.concatenate(positions)
    write_csv(args.input_out, {"unit": np.repeat(names, [len(p) for p in positions]),
                               "mag_x": xyz[:, 0], "mag_y": xyz[:, 1], "mag_z": xyz[:, 2]})
    print(f"wrote {args.input_out}")

t0 = time.perf_counter()
res = calibrate_batch(positions, 481.25, method=args.method, qa=QA(max_rmse=0.5), unit=names)
print(f"{args.units} units, {args.method}: {time.perf_counter() - t0:.2f} s (including compilation)")
print(f"passed {int(res.ok.sum())}, flagged {int((~res.ok).sum())}: {res.flag_counts()}")
for i in range(4):
    print(f"  unit {i}: {res.flag_names(i) or 'ok'}")

good = res.ok
err = np.abs(res.vector[good] - truth[good])
print(f"max |estimate - truth| over passing units: b {err[:, 6:].max():.3f} mG, "
      f"sf {err[:, 3:6].max():.2e}, angles {np.degrees(err[:, :3].max()):.3f} deg")

write_csv(args.out, res.columns())  # the `jaxcal batch --out` format, one row per unit
print(f"wrote {args.out}")
