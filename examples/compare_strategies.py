"""Compare the optimizer strategies on one file: every method answers the same call.

    python examples/compare_strategies.py                 # the bundled ADIS16405 accelerometer
    python examples/compare_strategies.py my_acc.csv --sensor acc --reference 1000

For each method: converged or not, iterations, sigma and norm RMSE after, and how far its
parameters are from the best fit's, in Cramer-Rao sd. (`jaxcal compare` runs the same
comparison as a Monte-Carlo over many simulated units.)
"""

import argparse
import time
import warnings

import numpy as np

import jaxcal
from jaxcal.sim.demo import data_file

ap = argparse.ArgumentParser()
ap.add_argument("file", nargs="?", default=str(data_file("adis16405_acc.csv")))
ap.add_argument("--sensor", default="acc", choices=("acc", "mag"))
ap.add_argument("--reference", type=float, default=1000.0, help="|y| in the file's units (default 1000 mg)")
args = ap.parse_args()

xyz = jaxcal.read_positions(args.file, args.sensor).xyz
# Every registered engine, and the faithful Thin-Shell search: engines are objects.
strategies = {**jaxcal.ENGINES, "thinshell (faithful)": jaxcal.ThinShell(mode="faithful")}

results = {}
for name, engine in strategies.items():
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an unconverged run is reported below
        cal = jaxcal.calibrate(xyz, args.reference, method=engine)
    results[name] = (cal, time.perf_counter() - t0)

best = min(results.values(), key=lambda r: r[0].sigma_after)[0]
v_best = np.asarray(jaxcal.model.to_vector(best.params))
sd = np.array([best.crb_sd[k] or np.nan for k in jaxcal.model.PARAM_KEYS])
sd[:3] = np.radians(sd[:3])  # crb_sd angles are in degrees, the vector's in radians

print(f"{args.file}: {len(xyz)} positions, reference {args.reference:g}")
print(f"{'method':<22}{'converged':>10}{'iters':>7}{'sigma after':>13}{'RMSE after':>12}"
      f"{'max |dp|/CRB':>14}{'s (incl. compile)':>19}")
for name, (cal, seconds) in results.items():
    dev = np.nanmax(np.abs(np.asarray(jaxcal.model.to_vector(cal.params)) - v_best) / sd)
    print(f"{name:<22}{str(cal.converged):>10}{cal.iterations:>7}{cal.sigma_after:>13.5g}"
          f"{cal.rmse_after:>12.4f}{dev:>14.3g}{seconds:>19.2f}")
