"""The posterior's heading sd against the spread of the heading error over repeated sessions
of one unit (issue 18: "heading sd ratio 0.9–1.1" on good sessions).

    python benchmarks/heading_sd.py [--units 3] [--sessions 100]

Each unit is an `adis16405-random` unit (its nine parameters per sensor fixed by the unit's
seed). Each session is a new calibration of that unit: the paper's protocol (36 accelerometer,
21 magnetometer positions, means of 100 samples, new noise and placement jitter), calibrated
with `posterior(method="laplace")` for each sensor (the noise estimated). Its heading of the
64 heading-sweep attitudes — noise-free readings of the true unit, so only the calibration's
error is in them — is the circular mean over the posterior draws, and its reported sd is
`heading_uncertainty`'s. Printed per unit: the rms over attitudes of the mean reported sd and
of the empirical sd of the heading error over sessions, and their ratio (goal 0.9–1.1).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np

from jaxcal.apps.posterior import posterior
from jaxcal.apps.posterior.heading import heading_samples, heading_uncertainty
from jaxcal.sim.simulator import simulate

REF = {"acc": 1000.0, "mag": 481.25}


def wrap180(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def unit_ratio(u: int, sessions: int, draws: int):
    truth = simulate(preset="adis16405-random", sensor="both", seed=u).truth
    sweep = simulate(preset="adis16405-random", sensor="both", protocol="heading-sweep", seed=u, params=truth,
                     noise_sd={"acc": 0.0, "mag": 0.0})
    yaw = np.asarray(sweep.columns()["yaw_deg"], dtype=float)
    decl = float(sweep.field.declination_deg)
    errors, reported = [], []
    for k in range(sessions):
        post = {}
        for s in ("acc", "mag"):
            sim = simulate(preset="adis16405-random", sensor=s, protocol="paper", seed=10_000 * (u + 1) + k,
                           params=truth)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                post[s] = posterior(getattr(sim, s), REF[s], method="laplace", sensor=s, samples_per_position=100,
                                    seed=k, progress=False, laplace_draws=draws)
        psi = heading_samples(sweep.acc, sweep.mag, post["acc"], post["mag"], draws=draws, seed=k,
                              declination_deg=decl)
        r = np.radians(psi)
        centre = np.degrees(np.arctan2(np.sin(r).mean(0), np.cos(r).mean(0)))
        errors.append(wrap180(centre - yaw))
        reported.append(heading_uncertainty(sweep.acc, sweep.mag, post["acc"], post["mag"], draws=draws,
                                            seed=k, declination_deg=decl)["heading_sd_deg"])
    e, rep = np.array(errors), np.array(reported)
    emp = e.std(axis=0, ddof=1)
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))
    return rms(rep.mean(axis=0)), rms(emp), rms(e.mean(axis=0))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--units", type=int, default=3)
    p.add_argument("--sessions", type=int, default=100)
    p.add_argument("--draws", type=int, default=1000, help="Laplace draws per sensor and session")
    a = p.parse_args(argv)
    print(f"posterior heading sd over {a.sessions} sessions per unit (paper protocol, Laplace, noise estimated; "
          "64 heading-sweep attitudes, noise-free readings of the true unit)")
    print(f"{'unit':>4} {'reported sd':>12} {'empirical sd':>13} {'ratio':>6} {'mean error':>11}")
    ratios = []
    for u in range(a.units):
        rep, emp, bias = unit_ratio(u, a.sessions, a.draws)
        ratios.append(rep / emp)
        print(f"{u:>4} {rep:>10.4f} ° {emp:>11.4f} ° {rep / emp:>6.3f} {bias:>9.4f} °", flush=True)
    print(f"ratio reported / empirical: {min(ratios):.3f}–{max(ratios):.3f} (goal 0.9–1.1)")


if __name__ == "__main__":
    main()
