"""How well is a calibration determined? The posterior of the nine parameters, with a
corner plot, and what it means for the heading.

    python examples/posterior_corner.py                    # the bundled magnetometer session
    python examples/posterior_corner.py my_mag.csv --reference 488.75 --steps 5000

Runs emcee (32 walkers) on the shared model's log-posterior, checks it against the Laplace
approximation, writes the corner plot and the samples file, then propagates the magnetometer
posterior (and a Laplace accelerometer posterior) to the heading of the bundled sweep.
"""

import argparse

import numpy as np

import jaxcal
from jaxcal.sim.demo import data_file
from jaxcal.apps.posterior import corner_plot, heading_uncertainty

ap = argparse.ArgumentParser()
ap.add_argument("file", nargs="?", default=str(data_file("adis16405_mag.csv")))
ap.add_argument("--reference", type=float, default=481.25, help="|F| in the file's units (mG)")
ap.add_argument("--steps", type=int, default=5000, help="emcee steps (a chain of >= 50 autocorrelation times)")
ap.add_argument("--seed", type=int, default=0)
args = ap.parse_args()

mag = jaxcal.read_positions(args.file, "mag")
post = jaxcal.posterior(mag.xyz, args.reference, steps=args.steps, seed=args.seed, sensor="mag", units="mG")
s = post.summary
print(f"{args.file}: emcee {s['walkers']} walkers x {s['steps']} steps, acceptance {s['acceptance_fraction']:.2f}, "
      f"{s['n_effective']} effective samples")
print(f"{'parameter':<13} {'mean':>10} {'sd':>9} {'95 % interval':>22} {'Laplace sd':>11}")
for key, st in s["params"].items():
    print(f"{key:<13} {st['mean']:>10.4f} {st['sd']:>9.2g} [{st['q025']:>9.4f}, {st['q975']:>9.4f}] {s['laplace_sd'][key]:>11.2g}")
print(f"noise sd of one position: {s['noise_sd']['mean']:.3f} mG")

post.save_npz("mag_posterior.npz")  # what `jaxcal heading --mag-posterior` reads
try:
    corner_plot(post.samples, "corner.png", title="ADIS16405 magnetometer posterior")
    print("wrote corner.png and mag_posterior.npz")
except ImportError as e:  # matplotlib is the optional `plot` extra
    print(f"no corner plot ({e}); wrote mag_posterior.npz")

# Heading uncertainty: both sensors' parameter samples through the tilt-compensated heading.
acc = jaxcal.read_positions(data_file("adis16405_acc.csv"), "acc")
acc_post = jaxcal.posterior(acc.xyz, 1000.0, method="laplace", sensor="acc", units="mg")
sweep_acc, sweep_mag, _, _ = jaxcal.files.io.read_pairs(data_file("adis16405_heading.csv"))
h = heading_uncertainty(sweep_acc, sweep_mag, acc_post.samples, post.samples, declination_deg=3.0)
print(f"heading sd over the {len(sweep_acc)} sweep positions: median {np.median(h['heading_sd_deg']):.3f} deg, "
      f"max {np.max(h['heading_sd_deg']):.3f} deg (from the calibration's uncertainty alone)")
