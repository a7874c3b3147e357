"""Benchmark of the posterior (issue 4).

    python benchmarks/posterior.py [--steps 5000] [--walkers 32] [--units 10000] [--sync-dispatch]

1. One unit (Table-I magnetometer, 21 positions), emcee 32 walkers × 5000 steps with the
   default DE move: wall time and effective samples per second with jaxcal's jitted,
   vectorised log-posterior, against the same emcee run (same start, moves and seed) with a
   pure-numpy transcription of the same log-posterior (below); ratio printed.
2. The Laplace covariance of 10 000 units, vmapped (`laplace_batch`): time per batch and per
   unit, against a Python loop of single-unit `laplace` calls (on 200 units); the vmapped
   least-squares fits timed separately.

Compilation is excluded from every timing (a warm-up call first); JAX results are waited for
with `block_until_ready()`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402

if "--sync-dispatch" in sys.argv:  # must be set before the CPU backend starts
    jax.config.update("jax_cpu_enable_async_dispatch", False)

import emcee  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal.core import model  # noqa: E402
from jaxcal.apps.posterior import (  # noqa: E402
    Prior, _batch_fit, laplace, laplace_batch, log_posterior_batch,
)
from jaxcal.sim.simulator import simulate  # noqa: E402


def numpy_log_posterior(x, y, reference, lower, upper, noise_log_mean, noise_log_sd):
    """The same log-posterior as `jaxcal.apps.posterior.log_posterior` (flat prior, noise sd a
    parameter), transcribed to numpy for (n, 10) walkers: the SEM y_p = T·SF·(y − b), residual
    |y_p|² − |y|², sd noise_sd · 2|Mᵀ y_p|."""
    ayx, azx, azy = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    sx, sy, sz = x[:, 3:4], x[:, 4:5], x[:, 5:6]
    u = y[None, :, :] - x[:, None, 6:9]
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    p0 = sx * u0
    p1 = ayx * sx * u0 + sy * u1
    p2 = azx * sx * u0 + azy * sy * u1 + sz * u2
    r = p0 * p0 + p1 * p1 + p2 * p2 - reference**2
    g0 = sx * (p0 + ayx * p1 + azx * p2)
    g1 = sy * (p1 + azy * p2)
    g2 = sz * p2
    s = np.exp(x[:, 9:10]) * 2.0 * np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    z = r / s
    m = y.shape[0]
    lp = -0.5 * np.sum(z * z, axis=1) - np.sum(np.log(s), axis=1) - 0.5 * m * math.log(2 * math.pi)
    lp += -0.5 * ((x[:, 9] - noise_log_mean) / noise_log_sd) ** 2
    inside = np.all((x[:, :9] >= lower) & (x[:, :9] <= upper), axis=1)
    lp = np.where(inside, lp, -np.inf)
    return np.where(np.isnan(lp), -np.inf, lp)


def run_emcee(log_prob, p0, steps, seed):
    walkers, ndim = p0.shape
    sampler = emcee.EnsembleSampler(walkers, ndim, log_prob, vectorize=True, moves=emcee.moves.DEMove())
    state = emcee.State(p0, random_state=np.random.RandomState(seed).get_state())
    t0 = time.perf_counter()
    sampler.run_mcmc(state, steps, progress=False)
    wall = time.perf_counter() - t0
    tau = sampler.get_autocorr_time(tol=0)
    burn = min(int(math.ceil(3 * tau.max())), steps // 2)
    n_eff = walkers * (steps - burn) / tau.max()
    return sampler, wall, tau, n_eff


def bench_mcmc(walkers, steps, seed=0):
    sim = simulate(preset="adis16405-table1", sensor="mag", seed=seed)
    y, ref = sim.mag, sim.reference["mag"]
    cal = jaxcal.calibrate(y, ref, warn=False)
    v = model.to_vector(cal.params)
    lap = laplace(y, ref, v)
    prior = Prior.flat(ref)
    yj, rj = jnp.asarray(y), jnp.asarray(ref)

    def jax_lp(x):  # what jaxcal.apps.posterior's sampler calls
        return np.asarray(log_posterior_batch(x, yj, rj, prior, None))

    lower, upper = np.asarray(prior.lower), np.asarray(prior.upper)
    nlm, nls = float(prior.noise_log_mean), float(prior.noise_log_sd)

    def numpy_lp(x):
        return numpy_log_posterior(x, y, ref, lower, upper, nlm, nls)

    rng = np.random.default_rng(seed)
    x0 = np.append(np.asarray(v), math.log(float(lap.noise_sd)))
    width = 0.1 * np.append(np.asarray(lap.scale), 1 / math.sqrt(2 * lap.dof))
    p0 = x0 + width * rng.standard_normal((walkers, 10))
    test = x0 + 3 * width * rng.standard_normal((256, 10))
    diff = np.max(np.abs(jax_lp(test) - numpy_lp(test)) / np.abs(numpy_lp(test)))
    jax_lp(p0), jax_lp(p0[: walkers // 2])  # compile both shapes emcee uses

    # per-call cost of one half-ensemble evaluation
    half = p0[: walkers // 2]
    calls = {}
    for name, f in (("jax", jax_lp), ("numpy", numpy_lp)):
        t0 = time.perf_counter()
        for _ in range(2000):
            f(half)
        calls[name] = (time.perf_counter() - t0) / 2000

    out = {}
    for name, f in (("jax", jax_lp), ("numpy", numpy_lp)):
        sampler, wall, tau, n_eff = run_emcee(f, p0, steps, seed)
        out[name] = (sampler, wall, tau, n_eff)
    same = np.allclose(out["jax"][0].get_chain(), out["numpy"][0].get_chain(), rtol=0, atol=1e-9 * np.abs(x0).max())

    print(f"== one unit: Table-I magnetometer, {len(y)} positions; emcee {walkers} walkers x {steps} steps, DE move ==")
    print(f"log-posterior, jax vs numpy transcription: max relative difference {diff:.1e} on 256 points")
    print(f"one half-ensemble call ({walkers // 2} walkers): jax {1e6 * calls['jax']:.0f} us, "
          f"numpy {1e6 * calls['numpy']:.0f} us  (numpy/jax {calls['numpy'] / calls['jax']:.2f})")
    for name in ("jax", "numpy"):
        sampler, wall, tau, n_eff = out[name]
        print(f"  {name:<6} wall {wall:6.2f} s  ({1e3 * wall / steps:.3f} ms/step)  tau max {tau.max():5.1f}  "
              f"n_eff {n_eff:6.0f}  -> {n_eff / wall:7.0f} effective samples/s  "
              f"acceptance {np.mean(sampler.acceptance_fraction):.3f}")
    r = (out["jax"][3] / out["jax"][1]) / (out["numpy"][3] / out["numpy"][1])
    print(f"  ratio jax / numpy effective samples per second: {r:.2f}   (same chain: {same})")


def bench_laplace(units, seed=0):
    base = 200
    reps = int(math.ceil(units / base))
    sims = [simulate(preset="adis16405-random", sensor="mag", seed=seed + k, noise_sd={"mag": 0.0}) for k in range(base)]
    clean = np.stack([s.mag for s in sims])  # noise-free raw readings of 200 random units
    pos_sd = 1.25 / math.sqrt(100)
    rng = np.random.default_rng(seed)
    y = np.concatenate([clean + rng.normal(scale=pos_sd, size=clean.shape) for _ in range(reps)])[:units]
    ref = 481.25
    yj = jnp.asarray(y)
    refs = jnp.full(units, ref)

    t0 = time.perf_counter()
    jax.block_until_ready(_batch_fit(yj, refs))
    compile_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    v, status = jax.block_until_ready(_batch_fit(yj, refs))
    fit = time.perf_counter() - t0

    t0 = time.perf_counter()
    jax.block_until_ready(laplace_batch(yj, ref, vectors=v).cov)
    compile_lap = time.perf_counter() - t0
    t0 = time.perf_counter()
    lap = laplace_batch(yj, ref, vectors=v)
    jax.block_until_ready(lap.cov)
    lap_t = time.perf_counter() - t0

    n_loop = 200
    laplace(y[0], ref, v[0])  # compile
    t0 = time.perf_counter()
    for i in range(n_loop):
        jax.block_until_ready(laplace(y[i], ref, v[i]).cov)
    loop = (time.perf_counter() - t0) / n_loop

    print(f"== Laplace covariance, {units} units x {y.shape[1]} positions (magnetometer, noise estimated) ==")
    print(f"  vmapped LM fits:        {fit:7.3f} s  ({1e3 * fit / units:.3f} ms/unit; compile {compile_fit:.1f} s); "
          f"{int(np.sum(np.asarray(status) == 0))} converged")
    print(f"  laplace_batch:          {lap_t:7.3f} s  ({1e3 * lap_t / units:.3f} ms/unit; compile {compile_lap:.1f} s); "
          f"{int(np.sum(np.asarray(lap.ok)))} ok")
    print(f"  loop of laplace():      {1e3 * loop:.3f} ms/unit (over {n_loop} units)  -> vmapped is "
          f"{loop * units / lap_t:.0f}x faster per unit")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--walkers", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--units", type=int, default=10000)
    ap.add_argument("--sync-dispatch", action="store_true",
                    help="run JAX CPU computations inline (jax_cpu_enable_async_dispatch=False)")
    a = ap.parse_args()
    print(f"jaxcal {jaxcal.__version__}, jax {jax.__version__}, emcee {emcee.__version__}, "
          f"numpy {np.__version__}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, "
          f"async CPU dispatch {'off' if a.sync_dispatch else 'on'}")
    bench_mcmc(a.walkers, a.steps)
    bench_laplace(a.units)


if __name__ == "__main__":
    main()
