"""Batch calibration throughput: jaxcal.calibrate_batch against a scipy loop and plain
optimistix, on simulated ADIS16405 accelerometers; peak memory for a million units.

    python benchmarks/batch.py [--units 10000] [--scipy-sample 200] [--million 1000000]
                               [--million-method ellipsoid] [--no-million] [--devices N]

The batch runs on one CPU device per core (`jaxcal.use_cpu_cores`, as `jaxcal batch` does;
`--devices N` to choose), the engine-alone line and the baselines on one device.

Data: `--units` units drawn from data-sheet tolerances (`simulator.random_unit`), 36 paper
positions each (`simulator.paper_rotations`, a pool of 64 jittered position sets), raw
readings by `model.invert` vmapped over the stacked parameters, plus the noise of a mean of
100 samples (N(0, 9 mg / 10) per axis: the distribution of the simulator's sample mean).

Timed in the same run, all on the same units, float64 on the CPU:

* jaxcal batch LM: `calibrate_batch(..., method="lm")`, warm (the first call, which
  compiles, is reported separately), including everything it returns (input checks,
  σ/RMSE, CRB, condition number, coverage, flags); also the engine alone (vmapped
  `engines.solve`, same chunks) to show what the diagnostics cost.
* scipy: a loop of `scipy.optimize.least_squares(method="lm")` over `--scipy-sample` units
  (time scaled to all units), on `model.residuals` and its Jacobian (both jitted), from the
  same start (`problem.initial_vector`, jitted, inside the timed loop as in the batch),
  tolerances 1e-15 (tight: its answer is the reference for the parameter differences).
* optimistix: plain `optx.least_squares` with `LevenbergMarquardt(rtol=1e-8, atol=1e-10)`
  (jaxcal's default tolerances) on `model.residuals`, no normalisation, vmapped over all
  units in one call, same start.

Memory: a subprocess calibrates `--million` units streamed from a generator (the units
above, repeated with fresh noise: nothing of size n but the results is ever held) with
`--million-method` (ellipsoid by default, to keep the run short: the memory bound comes from
the chunking, which is the same for every method) and reports its peak RSS
(current RSS sampled every 20 ms from /proc, and `resource.getrusage`) against a run of a
tenth as many units.

Goal: warm batch LM >= 100x faster than the scipy loop, max parameter difference <= 1e-8.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxcal
from jaxcal.core import engines, model
from jaxcal.core import problem as pb
from jaxcal.sim import simulator
from jaxcal.apps.batch import CHUNK_PER_DEVICE, calibrate_batch, cpu_compiler_options

REF = simulator.GRAVITY_MG
POSITION_SD = simulator.DATASHEET["acc"]["noise_sd"] / 10.0  # mean of 100 samples


def simulate_units(n: int, seed: int = 0):
    """(positions (n, 36, 3), true vectors (n, 9)): random units, paper positions."""
    rng = np.random.default_rng(seed)
    pool = np.stack([simulator.paper_rotations(12, rng) for _ in range(64)])  # (64, 36, 3, 3)
    body = np.einsum("pmji,j->pmi", pool, np.array([0.0, 0.0, -REF]))  # Cᵀ · g per position
    truth = np.stack([np.asarray(model.to_vector(simulator.random_unit("acc", rng))) for _ in range(n)])
    true = body[rng.integers(0, len(pool), n)]
    raw = np.asarray(jax.jit(jax.vmap(lambda v, t: model.invert(model.from_vector(v), t)))(truth, true))
    return raw + rng.normal(scale=POSITION_SD, size=raw.shape), truth


class Repeated:
    """n units made on demand from a base set (index mod len) with fresh noise: an input
    of any size that is never in memory as a whole (calibrate_batch slices it chunk by chunk)."""

    def __init__(self, base, n):
        self.base, self.shape = base, (n,) + base.shape[1:]

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, sl):
        idx = np.arange(*sl.indices(self.shape[0]))
        rng = np.random.default_rng(idx[0] if len(idx) else 0)
        return self.base[idx % len(self.base)] + rng.normal(scale=POSITION_SD, size=(len(idx),) + self.shape[1:])


def _normalised(v):
    v = np.array(v, dtype=float)
    v[..., 6:] /= REF
    return v


def time_batch(y, repeat):
    chunk = CHUNK_PER_DEVICE * jax.local_device_count()  # calibrate_batch's default chunk
    t0 = time.perf_counter()
    calibrate_batch(y[:chunk], REF, method="lm")  # compiles the chunk program
    first = time.perf_counter() - t0
    times, res = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = calibrate_batch(y, REF, method="lm")
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    calibrate_batch(y[:chunk], REF, method="lm")
    one_chunk = time.perf_counter() - t0
    return res, times, first - one_chunk


def time_engine(y, repeat):
    """vmapped engines.solve alone, in the batch's chunks (and with its compiler options),
    on one device."""
    f = jax.jit(jax.vmap(lambda a: engines.solve(engines.LM(), a, REF).vector), compiler_options=cpu_compiler_options())
    c = CHUNK_PER_DEVICE
    f(y[:c]).block_until_ready()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = [np.asarray(f(y[i:i + c] if len(y[i:i + c]) == c else np.concatenate([y[i:], y[:c - len(y) + i]])))
               for i in range(0, len(y), c)]
        times.append(time.perf_counter() - t0)
    return np.concatenate(out)[: len(y)], times


def time_dask(y, workers):
    """calibrate_batch on a LocalCluster of `workers` processes, one thread each."""
    import distributed

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None, env={"PYTHONPATH": here}) as cluster, \
            distributed.Client(cluster) as client:
        calibrate_batch(y[:CHUNK_PER_DEVICE * workers], REF, client=client)  # every worker compiles
        t0 = time.perf_counter()
        r = calibrate_batch(y, REF, client=client)
        return r, time.perf_counter() - t0


def time_scipy(y):
    from scipy.optimize import least_squares

    res = jax.jit(lambda v, a: model.residuals(model.from_vector(v), a, REF))
    jac = jax.jit(jax.jacfwd(lambda v, a: model.residuals(model.from_vector(v), a, REF)))
    start = jax.jit(lambda a: pb.initial_vector(a, REF))
    a0 = jnp.asarray(y[0])
    res(start(a0), a0).block_until_ready(), jac(start(a0), a0).block_until_ready()
    out, nfev = [], []
    t0 = time.perf_counter()
    for a in y:
        aj = jnp.asarray(a)
        sol = least_squares(lambda v: np.asarray(res(v, aj)), np.asarray(start(aj)),
                            jac=lambda v: np.asarray(jac(v, aj)), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        out.append(sol.x)
        nfev.append(sol.nfev)
    return np.array(out), time.perf_counter() - t0, float(np.mean(nfev))


def time_optimistix(y, repeat):
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10)

    def one(a):
        fn = lambda v, a: model.residuals(model.from_vector(v), a, REF)
        sol = optx.least_squares(fn, solver, pb.initial_vector(a, REF), a, throw=False)
        return sol.value, sol.result == optx.RESULTS.successful

    f = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    jax.block_until_ready(f(y))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        v, ok = jax.block_until_ready(f(y))
        times.append(time.perf_counter() - t0)
    return np.asarray(v), np.asarray(ok), times, first


MEMORY_SCRIPT = """
import resource, sys, threading, time
sys.path.insert(0, {here!r})
import numpy as np
from batch import Repeated, simulate_units, REF
from jaxcal.apps.batch import calibrate_batch

def rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20

n, method = int(sys.argv[1]), sys.argv[2]
base, _ = simulate_units(1000, seed=1)
calibrate_batch(base, REF, method=method)  # compile and warm up
before = rss_mib()
peak = [before]
done = threading.Event()
def sample():
    while not done.wait(0.02):
        peak[0] = max(peak[0], rss_mib())
threading.Thread(target=sample, daemon=True).start()
t0 = time.perf_counter()
r = calibrate_batch(Repeated(base, n), REF, method=method)
dt = time.perf_counter() - t0
done.set()
peak = max(peak[0], rss_mib())
res_bytes = sum(getattr(r, k).nbytes for k in ("vector", "status", "iterations", "evaluations", "n_positions",
    "sigma_before", "sigma_after", "rmse_before", "rmse_after", "noise_sd", "crb_sd", "condition_number",
    "planarity", "median_norm", "coverage_before", "coverage_after", "flags", "unit", "reference"))
res_bytes += sum(sys.getsizeof(u) for u in r.unit)
print(before, peak, res_bytes / 2**20, dt, int(r.ok.sum()), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def memory(n, method):
    """(RSS after warm-up, peak RSS during the run, results MiB, seconds, units passed,
    process max RSS), MiB, of a subprocess calibrating n streamed units."""
    here = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT.format(here=here), str(n), method],
                          capture_output=True, text=True, check=True)
    before, peak, res, dt, ok, maxrss = proc.stdout.split()
    return float(before), float(peak), float(res), float(dt), int(ok), float(maxrss)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--units", type=int, default=10000)
    ap.add_argument("--scipy-sample", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--million", type=int, default=1_000_000)
    ap.add_argument("--million-method", default="ellipsoid")
    ap.add_argument("--no-million", action="store_true")
    ap.add_argument("--dask-workers", type=int, default=2, help="Dask LocalCluster processes (0: skip)")
    ap.add_argument("--devices", type=int, default=None,
                    help="CPU devices for the batch (default: one per core, as `jaxcal batch`)")
    a = ap.parse_args()
    jaxcal.use_cpu_cores(a.devices)

    print(f"benchmarks/batch.py: {a.units} units x 36 positions, float64, {jax.device_count()} "
          f"{jax.devices()[0].platform} device(s), {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f} at start")
    t0 = time.perf_counter()
    y, truth = simulate_units(a.units)
    print(f"simulated in {time.perf_counter() - t0:.1f} s")

    res, bt, compile_s = time_batch(y, a.repeat)
    b = min(bt)
    its = res.iterations
    print(f"jaxcal batch LM (calibrate_batch, {CHUNK_PER_DEVICE} units per device per call): warm {b:.2f} s "
          f"(best of {a.repeat}; all: {', '.join(f'{t:.2f}' for t in bt)}) = {b / a.units * 1e6:.0f} us/unit; "
          f"compile {compile_s:.1f} s; {int(res.ok.sum())}/{a.units} passed; "
          f"LM iterations mean {its.mean():.1f}, max {its.max()}")
    ev, et = time_engine(y, a.repeat)
    e = min(et)
    print(f"  engine alone (vmapped engines.solve, same chunks): {e:.2f} s = {e / a.units * 1e6:.0f} us/unit "
          f"(diagnostics and flags: the other {max(b - e, 0) / b:.0%})")

    if a.dask_workers:
        dr, dt = time_dask(y, a.dask_workers)
        print(f"  on a Dask LocalCluster of {a.dask_workers} processes x 1 thread: {dt:.2f} s = "
              f"{dt / a.units * 1e6:.0f} us/unit; identical to the local run: {np.array_equal(dr.vector, res.vector)}")

    k = min(a.scipy_sample, a.units)
    sv, st, nfev = time_scipy(y[:k])
    scipy_total = st / k * a.units
    print(f"scipy least_squares(lm) loop: {k} units in {st:.2f} s = {st / k * 1e6:.0f} us/unit "
          f"(mean {nfev:.1f} evaluations), scaled to {a.units} units: {scipy_total:.1f} s")

    ov, ook, ot, ofirst = time_optimistix(y, a.repeat)
    o = min(ot)
    print(f"optimistix LM vmapped (plain, rtol 1e-8 atol 1e-10, no normalisation, one call): warm {o:.2f} s "
          f"= {o / a.units * 1e6:.0f} us/unit (first call {ofirst:.1f} s); successful {int(ook.sum())}/{a.units}")

    d_raw = np.abs(res.vector[:k] - sv).max(axis=0)
    d_norm = np.abs(_normalised(res.vector[:k]) - _normalised(sv)).max()
    d_opt = np.abs(ov[:k] - sv).max()
    print(f"max |batch - scipy| over {k} units: angles {d_raw[:3].max():.2g} rad, sf {d_raw[3:6].max():.2g}, "
          f"bias {d_raw[6:].max():.2g} mg; normalised (bias / 1 g) {d_norm:.2g} (goal <= 1e-8)")
    print(f"max |optimistix plain - scipy|: {d_opt:.2g} (raw units); "
          f"batch vs truth: max |bias error| {np.abs(res.vector[:, 6:] - truth[:, 6:]).max():.2f} mg")
    print(f"ratios (same run): scipy loop / batch LM = {scipy_total / b:.1f}x (goal >= 100x: "
          f"{'met' if scipy_total / b >= 100 else 'NOT met'}); optimistix plain / batch LM = {o / b:.2f}x; "
          f"scipy loop / engine alone = {scipy_total / e:.1f}x"
          + (f"; scipy loop / batch on Dask = {scipy_total / dt:.1f}x" if a.dask_workers else ""))

    if not a.no_million:
        m = a.million
        small = memory(m // 10, a.million_method)
        big = memory(m, a.million_method)
        for n, (before, peak, rb, dt, ok, maxrss) in ((m // 10, small), (m, big)):
            print(f"memory, {n} units ({a.million_method}, streamed from a generator): RSS {before:.0f} MiB after "
                  f"warm-up, peak {peak:.0f} MiB during the run (+{peak - before:.0f}; results incl. unit names "
                  f"{rb:.0f} MiB); process max RSS {maxrss:.0f} MiB; {dt:.0f} s, {ok} passed")
        print(f"  the run's peak grows by {(big[1] - big[0]) - (small[1] - small[0]):.0f} MiB for "
              f"{m - m // 10} more units; their results are {big[2] - small[2]:.0f} MiB")


if __name__ == "__main__":
    main()
