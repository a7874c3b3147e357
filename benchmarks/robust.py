"""Robust fit against plain LM on magnetometer units with outlier positions (issue 14).

    python benchmarks/robust.py [--units 300] [--loss cauchy] [--k 4] [--max-outliers N] [--seed 0]

Data: `--units` ADIS16405 magnetometers drawn from data-sheet tolerances
(`simulator.random_unit`), the paper's 21 positions each (jittered), the noise of a mean of
100 samples (1.25 mG / 10 per axis). Each unit exists twice: *clean*, and *displaced*: 1–3
of its 21 positions moved by 10–50 noise sd along the reading (so that the norm is off:
a steel desk adds a field; a displacement across the sphere is invisible to any
norm-based calibration), sign at random.

Fitted, vmapped over the units, in one run: plain LM (`engines.LM()`) and the robust fit
(`engines.Robust(inner=LM(), loss=...)`), both through `engines.solve`. The Cramér–Rao sd is
the truth's, for the clean positions and the true noise (`diagnostics.crb_sd`).

Printed:
* displaced units: the fraction within 3 CRB sd of the truth (every parameter) for LM and
  the robust fit, and — the goal — among units where LM is not, the robust fit's fraction
  (goal ≥ 95 %); the outlier positions found (|z| > 4, `calibration.OUTLIER_K`) against
  the displaced ones;
* clean units: max |robust − LM| / CRB sd over all parameters and units (goal ≤ 1e-6) and
  the fraction of positions flagged (goal ≤ 1 %).

For the noise sd unknown (the robust fit's own scale, on its 9–12 degrees of freedom), given
(`calibrate(noise_sd=...)`, `--noise-sd`: the true sd of a position mean), and measured
within the positions as a `jaxcal capture` / `jaxcal segment` file tells it
(`calibrate(position_sd=...)`, which `jaxcal calibrate --robust` reads from the file's
`samples` and `mag_sd` columns: each position's largest per-axis sample sd of its 100
samples over √100, the median over positions; drawn here from the sample sd's χ² law).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxcal.apps.calibration import OUTLIER_K  # noqa: E402
from jaxcal.core import diagnostics as dg  # noqa: E402
from jaxcal.core import engines, model  # noqa: E402
from jaxcal.core import problem as pb  # noqa: E402
from jaxcal.core.engines import robust as rb  # noqa: E402
from jaxcal.sim import simulator  # noqa: E402


def make_units(n, seed):
    rng = np.random.default_rng(seed)
    field = simulator.Field()
    nav = field.ned()
    pos_sd = simulator.DATASHEET["mag"]["noise_sd"] / 10
    truth, clean, bad, displaced = [], [], [], []
    for _ in range(n):
        p = simulator.random_unit("mag", rng)
        C = simulator.protocol_rotations("paper", "mag", None, rng)
        body = np.einsum("mji,j->mi", C, nav)
        raw = np.asarray(model.invert(p, body)) + rng.normal(scale=pos_sd, size=body.shape)
        y = raw.copy()
        k = rng.integers(1, 4)
        idx = rng.choice(len(y), size=k, replace=False)
        d = rng.uniform(10, 50, size=k) * rng.choice([-1, 1], size=k) * pos_sd
        u = body[idx] / np.linalg.norm(body[idx], axis=1, keepdims=True)
        y[idx] += d[:, None] * u  # along the reading (to first order: the sensor's axes are near the body's)
        truth.append(np.asarray(model.to_vector(p)))
        clean.append(raw)
        bad.append(y)
        mask = np.zeros(len(y), bool)
        mask[idx] = True
        displaced.append(mask)
    # What a positions file's `samples` and `mag_sd` columns give (`io.position_mean_sd`):
    # per position the largest of three axes' sample sds (99 degrees of freedom) over √100,
    # the median over the 21 positions; per unit.
    sample_sd = pos_sd * 10 * np.sqrt(rng.chisquare(99, size=(n, 21, 3)) / 99)
    measured = np.median(sample_sd.max(axis=2), axis=1) / 10
    return (np.array(truth), np.array(clean), np.array(bad), np.array(displaced), field.magnitude, pos_sd,
            measured)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--units", type=int, default=300)
    ap.add_argument("--loss", default="cauchy", choices=rb.LOSSES)
    ap.add_argument("--k", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-outliers", type=int, default=engines.Robust.max_outliers)
    a = ap.parse_args()
    truth, clean, bad, displaced, ref, pos_sd, measured = make_units(a.units, a.seed)
    lm, rob = engines.LM(), engines.Robust(inner=engines.LM(), loss=a.loss, k=a.k,
                                                max_outliers=a.max_outliers)

    def fitter(engine):
        return jax.jit(jax.vmap(lambda y: engines.solve(engine, y, ref).vector))

    def fitter_known(engine, sd):  # the noise sd given, as `calibrate(noise_sd=...)` / --noise-sd pass it
        def one(y, s):
            mask = jnp.ones(y.shape[0], bool)
            return engine.run_kept(y, pb.compress(y, ref, mask), None, None, s)[0].vector
        f = jax.jit(jax.vmap(one))
        per_unit = jnp.broadcast_to(jnp.asarray(sd, float), (a.units,))
        return lambda y: f(y, per_unit)

    @jax.jit
    @jax.vmap
    def zscores(v, y):
        return rb.standardised_residuals(v, y, ref, jnp.ones(y.shape[0], bool))[0]

    # The bound of the positions that were not displaced: what a fit that rejects the
    # outliers can reach (the displaced positions carry no information).
    crb = np.asarray(jax.jit(jax.vmap(lambda v, y, m: dg.crb_sd(v, y, ref, pos_sd, m)))(truth, clean, ~displaced))
    modes = ("robust", "robust, noise sd given", "robust, noise within the positions (file)")
    fits = {"lm": fitter(lm), modes[0]: fitter(rob), modes[1]: fitter_known(rob, pos_sd),
            modes[2]: fitter_known(rob, measured)}
    for f in fits.values():  # warm-up (compile)
        jax.block_until_ready(f(bad))
    res = {}
    for name, f in fits.items():
        for kind, y in (("clean", clean), ("displaced", bad)):
            t = time.perf_counter()
            v = np.asarray(jax.block_until_ready(f(jnp.asarray(y))))
            res[name, kind] = (v, time.perf_counter() - t)
    within = lambda v: np.all(np.abs(v - truth) <= 3 * crb, axis=1)
    lm_in = within(res["lm", "displaced"][0])
    print(f"{a.units} units, 21 positions, 1–3 displaced by 10–50 sd; robust = {rob.label}")
    print(f"displaced: LM within 3 CRB sd of the truth in {lm_in.mean():.1%} of units")
    print(f"noise sd of a position mean {pos_sd:.4f} mG; measured within the positions: median "
          f"{np.median(measured):.4f}, range {measured.min():.4f}–{measured.max():.4f}")
    for name in modes:
        rob_in = within(res[name, "displaced"][0])
        print(f"{name}:")
        if (~lm_in).any():
            print(f"  displaced, where LM is not ({int((~lm_in).sum())} units): within 3 CRB sd in "
                  f"{rob_in[~lm_in].mean():.1%} (goal >= 95 %)")
        z = np.abs(np.asarray(zscores(jnp.asarray(res[name, "displaced"][0]), jnp.asarray(bad)))) > OUTLIER_K
        print(f"  outlier flags at the robust fit: {np.sum(z & displaced) / displaced.sum():.1%} of the displaced "
              f"positions found, {np.sum(z & ~displaced) / (~displaced).sum():.2%} of the others flagged")
        dv = np.abs(res[name, "clean"][0] - res["lm", "clean"][0]) / crb
        zc = np.abs(np.asarray(zscores(jnp.asarray(res[name, "clean"][0]), jnp.asarray(clean)))) > OUTLIER_K
        print(f"  clean: max |robust - LM| / CRB sd {dv.max():.2g} (goal <= 1e-6); units with any difference "
              f"> 1e-6: {np.mean(dv.max(axis=1) > 1e-6):.1%}; positions flagged {zc.mean():.2%} (goal <= 1 %)")
        print(f"  time (warm, {a.units} units): LM {res['lm', 'displaced'][1]:.2f} s, robust {res[name, 'displaced'][1]:.2f} s")


if __name__ == "__main__":
    main()
