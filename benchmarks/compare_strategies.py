"""Comparing optimizer strategies: Monte-Carlo over simulated ADIS16405 units.

    python benchmarks/compare_strategies.py [--units 500] [--seed 0]

For each problem (Table-I preset and random units; MAG 21 and ACC 36 paper positions) and
each method: parameter RMSE as a ratio to the Cramér–Rao sd, σ after as a ratio to the best
method, iterations, failures and warm time per unit, beside scipy.optimize.least_squares
(MINPACK LM) on the same residuals (jitted residuals and Jacobian from jaxcal.core.model), from
the same start, timed in the same run. Goal: RMSE/CRB of `lm` <= 1.10 over >= 500 units.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

from jaxcal.core import model
from jaxcal.core import problem as pb
from jaxcal.apps.compare import PROBLEMS, STRATEGIES, compare, format_table


def scipy_baseline(problem):
    ref = problem.reference
    res = jax.jit(lambda v, y: model.residuals(model.from_vector(v), y, ref))
    jac = jax.jit(jax.jacfwd(lambda v, y: model.residuals(model.from_vector(v), y, ref)))
    start = jax.jit(lambda y: pb.initial_vector(y, ref))
    y0 = jnp.asarray(problem.y[0])
    res(start(y0), y0).block_until_ready(), jac(start(y0), y0).block_until_ready()
    vec, sig, status, its, times = [], [], [], [], []
    for y in problem.y:
        yj = jnp.asarray(y)
        t0 = time.perf_counter()
        v0 = np.asarray(start(yj))
        sol = least_squares(lambda v: np.asarray(res(v, yj)), v0, jac=lambda v: np.asarray(jac(v, yj)),
                            method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        times.append(time.perf_counter() - t0)
        vec.append(sol.x)
        sig.append(float(model.sigma(model.from_vector(sol.x), y, ref)))
        status.append(0 if sol.status > 0 else 1)
        its.append(sol.nfev)
    return {"vector": np.array(vec), "sigma": np.array(sig), "status": np.array(status),
            "iterations": np.array(its), "time_per_unit": float(np.median(times))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--units", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS))
    a = ap.parse_args()
    t0 = time.perf_counter()
    rows = compare(units=a.units, seed=a.seed, strategies=STRATEGIES, problems=tuple(a.problems),
                   extra={"scipy-lm (baseline)": scipy_baseline})
    print(f"benchmarks/compare_strategies.py: {a.units} units per problem, seed {a.seed} "
          f"({time.perf_counter() - t0:.0f} s); float64 on {jax.devices()[0].platform}")
    print(format_table(rows))
    print()
    print("warm time per unit relative to scipy-lm (same run; < 1 is faster):")
    for p in a.problems:
        base = next(r for r in rows if r["problem"] == p and r["method"].startswith("scipy"))["time_per_unit_ms"]
        print(f"  {p:<11} " + "  ".join(f"{r['method']} {r['time_per_unit_ms'] / base:.2f}"
                                        for r in rows if r["problem"] == p and not r["method"].startswith("scipy")))
    lm = [r for r in rows if r["method"] == "lm"]
    worst = max(r["rmse_over_crb_max"] for r in lm)
    print(f"\ngoal: lm parameter RMSE <= 1.10 x CRB sd: worst parameter over all problems {worst:.3f} "
          f"-> {'met' if worst <= 1.10 else 'NOT met'}")


if __name__ == "__main__":
    main()
