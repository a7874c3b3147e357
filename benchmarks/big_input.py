"""A 16 000-row file against a 36-row file, end to end in one process (issue 14).

    python benchmarks/big_input.py [--rows 16000] [--repeats 3]

Files (written to a temporary directory): a 36-position file (the paper's accelerometer
protocol, means of 100 samples) and a hand-tumbled log of `--rows` rows (random attitudes,
one sample per row: 9 mg noise), both `acc_x,acc_y,acc_z` CSVs. Each is timed as
`jaxcal calibrate` does it in-process: `read_positions` + `calibrate` (LM), warm (after one
call that compiles), best of `--repeats`, with `block_until_ready` implied (the result is
copied to numpy). A 12 000-row log is then calibrated for the first time: it shares the
16 384-row bucket (`calibration.bucket_rows`), so it compiles nothing (`TRACES` printed).

Then the same two files through the command a user runs, `jaxcal calibrate FILE --sensor
acc --reference 1000` in a fresh process each time, with a persistent compilation cache of
this run only: first (cold cache) and warm (best of `--repeats`).

Goal: warm 16 000-row time ≤ 1.5 × the 36-row time. In one process the ratio is set by
reading and averaging 16 000 rows against a 3 ms solve; the command's ratio is what a user
waits for.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np

from jaxcal.apps import calibration
from jaxcal.files.io import read_positions, write_csv
from jaxcal.sim import simulator


def _write(path, y):
    write_csv(path, {"acc_x": y[:, 0], "acc_y": y[:, 1], "acc_z": y[:, 2]})


def _run(path):
    t = time.perf_counter()
    pos = read_positions(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = calibration.calibrate(pos.xyz, 1000.0)
    return time.perf_counter() - t, res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=16000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    d = tempfile.mkdtemp()
    small = os.path.join(d, "small.csv")
    big = os.path.join(d, "big.csv")
    other = os.path.join(d, "other.csv")
    _write(small, simulator.simulate(preset="adis16405-random", sensor="acc", seed=1).acc)
    rng = np.random.default_rng(0)
    for path, n in ((big, a.rows), (other, 12000)):
        C = simulator._random_rotations(rng, n)
        _write(path, simulator.simulate(preset="adis16405-random", sensor="acc", rotations=C, samples=1, seed=1).acc)
    first = {}
    for name, path in (("36 rows", small), (f"{a.rows} rows", big)):
        first[name] = _run(path)[0]
    best = {}
    for name, path in (("36 rows", small), (f"{a.rows} rows", big)):
        best[name] = min(_run(path)[0] for _ in range(a.repeats))
        print(f"{name:>12}: first call {first[name]:.3f} s, warm {best[name]:.4f} s")
    ratio = best[f"{a.rows} rows"] / best["36 rows"]
    print(f"warm ratio {a.rows} / 36 rows in one process: {ratio:.2f} (reading and averaging against a cached solve)")
    before = calibration.TRACES[0]
    t, _ = _run(other)
    print(f"12000 rows, first call: {t:.3f} s, new traces of the core: {calibration.TRACES[0] - before} "
          f"(bucket {calibration.bucket_rows(12000)} rows, shared with {a.rows})")
    t = time.perf_counter()
    read_positions(big)
    print(f"reading the {a.rows}-row file alone: {time.perf_counter() - t:.3f} s")

    env = {**os.environ, "JAXCAL_CACHE_DIR": os.path.join(d, "cache")}

    def command(path):
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "jaxcal", "calibrate", path, "--sensor", "acc", "--reference",
                               "1000"], env=env, capture_output=True, text=True)
        if proc.returncode not in (0, 1):
            raise SystemExit(f"jaxcal calibrate {path} failed ({proc.returncode}): {proc.stderr[-2000:]}")
        return time.perf_counter() - t

    cold = {name: command(path) for name, path in (("36 rows", small), (f"{a.rows} rows", big))}
    warm = {}
    for name, path in (("36 rows", small), (f"{a.rows} rows", big)):
        warm[name] = min(command(path) for _ in range(a.repeats))
        print(f"jaxcal calibrate, {name:>10}: cold cache {cold[name]:.2f} s, warm {warm[name]:.2f} s")
    print(f"jaxcal calibrate, warm ratio {a.rows} / 36 rows: {warm[f'{a.rows} rows'] / warm['36 rows']:.2f} "
          "(goal <= 1.5)")


if __name__ == "__main__":
    main()
