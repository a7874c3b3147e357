"""Coverage of jaxcal's 95 % intervals where the fit is easy and where it is hard (issue 18).

    python benchmarks/coverage.py [--units 100] [--mcmc-units 0] [--seed 0] [--cases NAME ...]

Simulated ADIS16405 units (`adis16405-random`: parameters drawn from the data-sheet
tolerances, each position the mean of K = 100 samples), one case per row:

* good sessions: the paper's protocol, 21 magnetometer / 36 accelerometer positions, the noise
  estimated, and (magnetometer) given;
* caps: 36 accelerometer positions whose gravity direction lies within 40° of the sensor's
  +z axis, and 36 with pitch and roll uniform in ±40° (yaw free);
* few positions: 12 random magnetometer positions (noise estimated), 9 random accelerometer
  positions (noise given: 0 dof);
* an outlier: one position of a good session displaced radially by 20 position sd, the
  noise estimated and given.

For each case, `laplace_batch` (one jitted call over the units, `sensor` and K given so the
noise is compared with the data sheet's) and per unit what jaxcal said: **refused**
(`ok` False: no converged mode), **flagged** (`flagged`: a goodness-of-fit finding) or
**silent**. Printed: the pooled coverage of the 95 % intervals of the nine parameters over
the silent units (the ones a user would take at their word) and over all answered units,
and whether the case meets issue 18's goal: silent coverage in 93–97 %, or refused/flagged
on ≥ 99 % of the units. `--mcmc-units N` adds emcee (32 walkers × 4000 steps, 50 τ of the
noise sd) on the first N answered units of each case, through `posterior` (refusals and flags the same).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np

from jaxcal.apps.posterior import laplace_batch, posterior
from jaxcal.core import model
from jaxcal.core.model import PARAM_KEYS
from jaxcal.errors import InputError
from jaxcal.sim.simulator import DATASHEET, _random_rotations, rotation, simulate

K = 100
REF = {"acc": 1000.0, "mag": 481.25}


def cap_rotations(rng, m, deg=40.0):
    """m random attitudes whose gravity direction (in the sensor frame) is within `deg` of +z."""
    out = []
    while len(out) < m:
        C = _random_rotations(rng, 64)
        f = np.einsum("nji,j->ni", C, np.array([0.0, 0.0, -1.0]))  # Cᵀ · up = the specific force's direction
        out.extend(C[f[:, 2] >= math.cos(math.radians(deg))])
    return np.array(out[:m])


def tilt_rotations(rng, m, deg=40.0):
    return rotation(rng.uniform(0, 360, m), rng.uniform(-deg, deg, m), rng.uniform(-deg, deg, m))


def session(sensor, seed, *, protocol="paper", positions=None, rotations=None, outlier_sd=0.0):
    """(y (m, 3), truth (9,)) of one simulated unit."""
    rng = np.random.default_rng(10_000 + seed)
    rot = None if rotations is None else rotations(rng)
    sim = simulate(preset="adis16405-random", sensor=sensor, protocol=protocol, positions=positions, seed=seed,
                   rotations=rot, samples=K)
    y = np.array(getattr(sim, sensor))
    truth = np.asarray(model.to_vector(sim.truth[sensor]))
    if outlier_sd:
        i = rng.integers(len(y))
        d = y[i] - truth[6:9]  # radial: along the reading from the true bias
        y[i] += rng.choice([-1.0, 1.0]) * outlier_sd * position_sd(sensor) * d / np.linalg.norm(d)
    return y, truth


def position_sd(sensor):
    return DATASHEET[sensor]["noise_sd"] / math.sqrt(K)


#: name → (sensor, session keywords, noise given)
CASES = {
    "good mag 21": ("mag", {}, False),
    "good acc 36": ("acc", {}, False),
    "good mag 21, noise given": ("mag", {}, True),
    "acc cap 40 deg (36)": ("acc", {"rotations": lambda r: cap_rotations(r, 36)}, False),
    "acc pitch/roll 40 deg (36)": ("acc", {"rotations": lambda r: tilt_rotations(r, 36)}, False),
    "mag 12 random": ("mag", {"protocol": "random", "positions": 12}, False),
    "acc 9 random, noise given": ("acc", {"protocol": "random", "positions": 9}, True),
    "mag 21 + 20 sd outlier": ("mag", {"outlier_sd": 20.0}, False),
    "mag 21 + 20 sd outlier, noise given": ("mag", {"outlier_sd": 20.0}, True),
    "acc 36 + 20 sd outlier": ("acc", {"outlier_sd": 20.0}, False),
    "acc 36 + 20 sd outlier, noise given": ("acc", {"outlier_sd": 20.0}, True),
}


def run_case(name, units, seed0, mcmc_units):
    sensor, kw, given = CASES[name]
    data = [session(sensor, seed0 + i, **kw) for i in range(units)]
    y = np.stack([d[0] for d in data])
    truth = np.stack([d[1] for d in data])
    noise = position_sd(sensor) if given else None
    t0 = time.perf_counter()
    lap = laplace_batch(y, REF[sensor], noise_sd=noise, sensor=sensor, samples_per_position=K)
    dt = time.perf_counter() - t0
    ok, flagged = np.asarray(lap.ok), np.asarray(lap.flagged)
    silent = ok & ~flagged
    hit = (np.asarray(lap.q025) <= truth) & (truth <= np.asarray(lap.q975))
    cov_silent = float(np.mean(hit[silent])) if silent.any() else math.nan
    cov_ok = float(np.mean(hit[ok])) if ok.any() else math.nan
    said = 1.0 - silent.mean()
    meets = (0.93 <= cov_silent <= 0.97) or said >= 0.99
    row = {"case": name, "units": units, "refused": int((~ok).sum()), "flagged": int((ok & flagged).sum()),
           "silent": int(silent.sum()), "cov_silent": cov_silent, "cov_answered": cov_ok, "meets": meets,
           "seconds": dt}
    if mcmc_units:
        row["mcmc"] = run_mcmc(y, truth, sensor, noise, ok, mcmc_units, seed0)
    return row, lap


def run_mcmc(y, truth, sensor, noise, ok, n, seed0):
    to_model = np.r_[[math.pi / 180] * 3, [1.0] * 6]
    hits, refused, flagged = [], 0, 0
    for i in np.flatnonzero(ok)[:n]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                post = posterior(y[i], REF[sensor], noise_sd=noise, walkers=32, steps=4000, seed=seed0 + int(i),
                                 sensor=sensor, samples_per_position=K, progress=False)
        except InputError:
            refused += 1
            continue
        s = post.summary
        if s["flags"]:
            flagged += 1
            continue
        lo = np.array([s["params"][k]["q025"] for k in PARAM_KEYS]) * to_model
        hi = np.array([s["params"][k]["q975"] for k in PARAM_KEYS]) * to_model
        hits.append((lo <= truth[i]) & (truth[i] <= hi))
    cov = float(np.mean(hits)) if hits else math.nan
    return {"units": min(n, int(ok.sum())), "refused": refused, "flagged": flagged, "silent": len(hits), "cov": cov}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--units", type=int, default=100, help="units per case (default 100; issue 18's goal: 400)")
    p.add_argument("--mcmc-units", type=int, default=0, help="emcee on the first N answered units of each case")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cases", nargs="*", choices=list(CASES), default=list(CASES))
    a = p.parse_args(argv)
    print(f"95 % interval coverage, {a.units} simulated ADIS16405 units per case (K = {K} samples per position); "
          "Laplace via laplace_batch")
    head = (f"{'case':<37} {'units':>5} {'refused':>7} {'flagged':>7} {'silent':>6} {'cov silent':>10} "
            f"{'cov answered':>12}  goal")
    print(head)
    print("-" * len(head))
    rows = []
    for j, name in enumerate(a.cases):
        row, _ = run_case(name, a.units, a.seed + 100_000 * j, a.mcmc_units)
        rows.append(row)
        pct = lambda x: "    -" if not math.isfinite(x) else f"{100 * x:5.1f} %"
        print(f"{name:<37} {row['units']:>5} {row['refused']:>7} {row['flagged']:>7} {row['silent']:>6} "
              f"{pct(row['cov_silent']):>10} {pct(row['cov_answered']):>12}  {'met' if row['meets'] else 'MISSED'}",
              flush=True)
        if "mcmc" in row:
            mc = row["mcmc"]
            print(f"{'  emcee 32 x 4000':<37} {mc['units']:>5} {mc['refused']:>7} {mc['flagged']:>7} "
                  f"{mc['silent']:>6} {pct(mc['cov']):>10}", flush=True)
    missed = [r["case"] for r in rows if not r["meets"]]
    print(f"goal (silent coverage 93-97 %, or refused/flagged on >= 99 % of units): "
          f"{'met by every case' if not missed else 'missed by ' + ', '.join(missed)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
