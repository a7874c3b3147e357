"""Adaptive segmentation against fixed and hand-tuned thresholds (issue 14, item 5).

    python benchmarks/segmentation.py [--seeds 0 1 2] [--positions 24]

Data: simulated 100 Hz recordings with moves and settling (`jaxcal.sim.settling.recording`:
a damped rocking after every move, a lever arm, 1 mg / 0.15 °/s / 0.6 mG noise per sample),
written as record CSVs — with every sensor, without the gyro, and in rounded counts.

For each: the accelerometer calibration's residual cost (`apps.segmentation.residual_cost`:
RMS of |ŷ| − 1 g per degree of freedom, as a fraction of 1 g) after segmenting with
* the old fixed defaults (3 °/s, 30 mg),
* the best of a grid of hand-tuned fixed thresholds (gyro 0.3–5 °/s × acc 2–30 mg),
* the adaptive segmentation (`choose_multiplier`: noise-adaptive thresholds, trimmed,
  the multiplier chosen by the calibration cost),
and the ratio adaptive / best hand-tuned (the goal: <= 1.02).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from jaxcal.apps.segmentation import MIN_CHOICE_POSITIONS, _cost, choose_multiplier
from jaxcal.device import segmentation as seg
from jaxcal.device.stillness import Stillness
from jaxcal.sim.settling import recording, write_recording

GYRO_GRID = (0.3, 0.5, 1.0, 2.0, 3.0, 5.0)
ACC_GRID = (2.0, 3.0, 5.0, 10.0, 20.0, 30.0)


def fixed_cost(rec, crit, input_units, reference=1000.0):
    res = seg.segment_recording(rec, crit=crit)
    if len(res.rows) < MIN_CHOICE_POSITIONS:
        return np.nan
    try:
        return _cost(res, "acc", reference, input_units)
    except Exception:  # a refused calibration does not count as hand-tuned
        return np.nan


def one(path, sensors, counts=None, reference=1000.0):
    """`counts`: {"acc": mg per count, "gyro": deg/s per count} of a recording in counts (the
    fixed thresholds are in mg and deg/s); `reference` |g| in the calibration's units."""
    rec = seg.read_recording(path)
    units = "counts" if counts else None
    sa, sg = (counts["acc"], counts["gyro"]) if counts else (1.0, 1.0)  # fixed thresholds: mg, °/s
    gyro = GYRO_GRID if "gyro" in sensors else (3.0,)
    default = fixed_cost(rec, Stillness(3.0 / sg, 30.0 / sa), units, reference)
    grid = {(g, a): fixed_cost(rec, Stillness(g / sg, a / sa), units, reference) for g in gyro for a in ACC_GRID}
    (g, a), best = min(((k, v) for k, v in grid.items() if np.isfinite(v)), key=lambda kv: kv[1])
    choice = choose_multiplier(rec, {"acc": reference}, input_units=units)
    adaptive = _cost(choice.segment, "acc", reference, units)
    return default, best, (g, a), adaptive, choice


def row(name, default, best, ga, adaptive, choice):
    print(f"{name:<34} {default:10.3e} {best:10.3e} {str(ga):>12} {adaptive:10.3e} {choice.multiplier:4g} "
          f"{str(choice.trim):>5} {str(choice.aux_factor):>5} {len(choice.segment.rows):4d} {adaptive / best:10.3f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--positions", type=int, default=24)
    ap.add_argument("--real", metavar="FILE.csv", help="a real recording instead of the simulated ones "
                    "(acc_* and gyro_* columns in counts), e.g. the Xsens log of tests/data/imu_tk_xsens.csv.gz")
    ap.add_argument("--reference", type=float, default=XSENS["reference"], help="|g| for --real, its units")
    ap.add_argument("--acc-count", type=float, default=XSENS["acc"], help="mg per acc count of --real (the "
                    "hand-tuned grid is in mg)")
    ap.add_argument("--gyro-count", type=float, default=XSENS["gyro"], help="deg/s per gyro count of --real")
    args = ap.parse_args()
    t0 = time.time()
    if args.real:
        return real(args)
    print(f"{'recording':<34} {'fixed 3/30':>10} {'best hand':>10} {'(gyro, acc)':>12} {'adaptive':>10} "
          f"{'k':>4} {'trim':>5} {'aux':>5} {'pos':>4} {'adapt/best':>10}")
    ratios = []
    with tempfile.TemporaryDirectory() as d:
        for seed in args.seeds:
            r = recording(positions=args.positions, seed=seed)
            cases = [("all sensors", ("gyro", "acc", "mag"), None), ("no gyro", ("acc", "mag"), None),
                     ("counts (0.25 mg), acc+gyro", ("gyro", "acc"), {"acc": 0.25, "gyro": 0.05})]
            for name, sensors, counts in cases:
                path = os.path.join(d, f"rec{seed}.csv")
                write_recording(path, r, sensors, counts=counts)
                default, best, ga, adaptive, choice = one(path, sensors, counts)
                ratios.append(adaptive / best)
                row(f"seed {seed}, {name}", default, best, ga, adaptive, choice)
    print(f"adaptive / best hand-tuned: max {max(ratios):.3f}, median {np.median(ratios):.3f} (goal <= 1.02); "
          f"{time.time() - t0:.0f} s")


#: The IMU-TK Xsens log (tests/data/README.md): |g| 9.81744 m/s^2 as IMU-TK's own test; counts
#: from IMU-TK's fit (0.00241 m/s^2 = 0.2457 mg per count) and its gyro start (6258 counts per rad/s).
XSENS = {"reference": 9.81744, "acc": 0.2457, "gyro": 180 / np.pi / 6258}


def real(args):
    if not args.real.endswith(".gz"):
        return real_file(args, args.real)
    import gzip
    import shutil

    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, os.path.basename(args.real)[:-3])
        with gzip.open(args.real, "rb") as fi, open(out, "wb") as fo:
            shutil.copyfileobj(fi, fo)
        return real_file(args, out)


def real_file(args, path):
    t0 = time.time()
    counts = {"acc": args.acc_count, "gyro": args.gyro_count}
    print(f"{'recording':<34} {'fixed 3/30':>10} {'best hand':>10} {'(gyro, acc)':>12} {'adaptive':>10} "
          f"{'k':>4} {'trim':>5} {'aux':>5} {'pos':>4} {'adapt/best':>10}")
    res = one(path, ("gyro", "acc"), counts, args.reference)
    row(os.path.basename(args.real), *res)
    print(f"adaptive / best hand-tuned: {res[3] / res[1]:.3f} (goal <= 1.02); {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
