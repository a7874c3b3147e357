"""Compass benchmark (issue 15): simulated units with a 0.5° triad rotation, a 1.5° body
misalignment, data-sheet noise (100-sample means), 36 random paired positions plus two
pointer runs of 8 rolls each.

Prints, over the units and a grid of attitudes (every 22.5° of heading at pitch and roll
−20, 0, 20°; noise-free test readings of the true unit):

* the heading RMSE after the compass fit against the predicted heading sd (goal ≤ 1.10×);
* the heading RMSE of the per-sensor (paper) calibration on the same data (goal ≥ 5× the
  compass fit's);
* the batch fit's time against two loops of scipy `least_squares` on the same joint
  residuals (jitted, the functions the batch fits) from the same start, the two-step
  answer (so the loops do only the joint stage; the batch does every stage and its
  report): with the residuals alone, as `least_squares(fun, x0)` is called (scipy's own
  2-point Jacobian), and with the exact jitted Jacobian passed as `jac` (the strongest loop
  we could write: the issue's goal, ≥ 100×, is not met against it).

    python benchmarks/compass.py [--units 200] [--scipy-units 20]
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np


def simulate_units(n, seed0=0):
    from jaxcal.sim import simulator

    sims = [simulator.simulate(sensor="both", preset="adis16405-random", protocol="compass", seed=seed0 + u,
                               triad_rotation_deg=0.5, body_rotation_deg=1.5) for u in range(n)]
    return sims


def truth_compass(sim):
    from scipy.spatial.transform import Rotation

    from jaxcal.core import compass as cm

    return cm.Compass(sim.truth["acc"], sim.truth["mag"], mag_rotation=Rotation.from_matrix(sim.triad_rotation.T).as_rotvec(),
                      body_rotation=Rotation.from_matrix(sim.body_rotation).as_rotvec(),
                      dip=math.radians(sim.field.inclination_deg), field=sim.field.magnitude, gravity=1000.0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=200)
    ap.add_argument("--scipy-units", type=int, default=20)
    a = ap.parse_args(argv)
    import scipy.optimize

    from jaxcal.apps import compass_report
    from jaxcal.apps.compass_batch import fit_compass_batch
    from jaxcal.core import compass as cm
    from jaxcal.core import compass_problem as cp
    from jaxcal.core import model

    noise = {"acc": 0.9, "mag": 0.125}
    sims = simulate_units(a.units)
    acc = np.stack([s.acc for s in sims])
    mag = np.stack([s.mag for s in sims])
    run = sims[0].run
    kw = dict(gravity=1000.0, field=sims[0].field.magnitude, run=run, noise_sd=noise)

    t0 = time.perf_counter()
    res = fit_compass_batch(acc, mag, **kw)  # compiles for this shape, then runs
    t_first = time.perf_counter() - t0
    t_batch = math.inf
    for _ in range(3):  # the fastest of three calls: the machine's load only ever adds time
        t0 = time.perf_counter()
        res = fit_compass_batch(acc, mag, **kw)
        jax.block_until_ready(res.theta)
        t_batch = min(t_batch, time.perf_counter() - t0)

    G = compass_report.grid_rotations()
    err_c, err_p = [], []
    for u, s in enumerate(sims):
        tc = truth_compass(s)
        ga, gm = cm.readings(tc, G)
        h_true = np.asarray(cm.attitude(tc, ga, gm)[2])
        cu = jax.tree_util.tree_map(lambda x: x[u], res.compass)
        h = np.asarray(cm.attitude(cu, ga, gm)[2])
        paper = cm.Compass(model.from_vector(res.per_sensor["acc"][u]), model.from_vector(res.per_sensor["mag"][u]))
        hp = np.asarray(cm.attitude(paper, ga, gm)[2])
        err_c.append((h - h_true + 180) % 360 - 180)
        err_p.append((hp - h_true + 180) % 360 - 180)
    err_c, err_p = np.array(err_c), np.array(err_p)
    rmse_c = math.sqrt(np.mean(err_c**2))
    rmse_p = math.sqrt(np.mean(err_p**2))
    pred = math.sqrt(np.mean(res.heading_sd_grid**2))
    print(f"{a.units} simulated units (triad rotation 0.5 deg, body misalignment 1.5 deg, 36 positions + 2 pointer runs of 8)")
    print(f"  converged: {int(res.converged.sum())}/{a.units}; flagged: {sum(1 for f in res.flags() if f)}")
    print(f"  heading RMSE, compass fit:          {rmse_c:.4f} deg")
    print(f"  predicted heading sd (rms):         {pred:.4f} deg  -> RMSE / predicted = {rmse_c / pred:.3f} (goal <= 1.10)")
    print(f"  heading RMSE, per-sensor (paper):   {rmse_p:.4f} deg  -> {rmse_p / rmse_c:.1f}x the compass fit's (goal >= 5)")

    # scipy least_squares on the same joint residuals, from the same two-step start.
    two = fit_compass_batch(acc, mag, strategy="two-step", **kw)
    joint_steps = res.steps - two.steps
    print(f"  solver steps a unit: two-step stages mean {two.steps.mean():.1f} (max {two.steps.max()}), joint stage "
          f"mean {joint_steps.mean():.1f} (max {joint_steps.max()})")
    lay = two.layout
    n = min(a.scipy_units, a.units)
    import equinox as eqx

    res_fn = eqx.filter_jit(cp.residuals)
    jac_fn = eqx.filter_jit(jax.jacfwd(cp.residuals))
    wfn = eqx.filter_jit(cp.whitening)

    def unit_args(u):
        c = jax.tree_util.tree_map(lambda x: x[u], two.compass)
        th = jnp.asarray(two.theta[u])
        data = cp.Data(jnp.asarray(acc[u]), jnp.asarray(mag[u]), jnp.asarray(run, jnp.int32), jnp.zeros(len(run)),
                       jnp.zeros(len(run), bool), jnp.asarray([noise["acc"], noise["mag"]]), jnp.asarray(0.0),
                       jnp.asarray([0.0, 0.0]), jnp.asarray(cp.KINDS_ALL))
        W = wfn(th, c, lay, data)
        return th, (c, lay, data, W, jnp.ones(lay.size, bool), th)

    th, args = unit_args(0)
    res_fn(th, args), jac_fn(th, args)  # warm-up
    t_scipy = {"2-point": 0.0, "exact": 0.0}
    worst = 0.0
    for u in range(n):
        th, args = unit_args(u)
        fun = lambda x: np.asarray(res_fn(jnp.asarray(x), args))
        for kind in t_scipy:
            jac = {"jac": lambda x: np.asarray(jac_fn(jnp.asarray(x), args))} if kind == "exact" else {}
            t0 = time.perf_counter()
            sol = scipy.optimize.least_squares(fun, np.asarray(th), method="lm", xtol=1e-10, ftol=1e-10, **jac)
            t_scipy[kind] += time.perf_counter() - t0
            worst = max(worst, float(np.max(np.abs(sol.x - res.theta[u]) / res.sd[u])))
    per_batch = t_batch / a.units
    print(f"  batch fit (all stages and the report, fastest of 3): {t_batch:.2f} s for {a.units} units = "
          f"{1e3 * per_batch:.2f} ms/unit "
          f"(first call, with compilation: {t_first:.1f} s)")
    print(f"  scipy least_squares loops (joint stage only, {n} units; largest difference from the batch "
          f"{worst:.1e} sd):")
    for kind, label in (("2-point", "residuals only (scipy's 2-point Jacobian)"), ("exact", "exact jitted Jacobian")):
        per = t_scipy[kind] / n
        print(f"    {label + ':':44s} {1e3 * per:7.2f} ms/unit -> batch speed-up {per / per_batch:.1f}x")


if __name__ == "__main__":
    main()
