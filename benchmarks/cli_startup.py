"""Wall time of `jaxcal calibrate` on a 36-position file, cold and with a warm cache.

    python benchmarks/cli_startup.py [--repeat 5]

Cold: an empty cache directory (JAX traces, lowers and compiles). Warm: the same command
again, with JAX's persistent compilation cache and jaxcal's export cache filled (the CLI
enables both by default in the user cache directory). The floor is the time to start
Python and import jax, measured in the same run, each floor run just before a warm one. Goal (issue 13): warm <= 1.5 x the floor
(`import jaxcal` and the CLI load only what the command uses: no emcee, Dask, emulator or
matplotlib for `calibrate`; the loaded modules are listed).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time


def timed(cmd, env):
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--method", default="lm")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        csv = os.path.join(d, "acc.csv")
        env = dict(os.environ, JAXCAL_CACHE_DIR=os.path.join(d, "cache"))
        subprocess.run([sys.executable, "-m", "jaxcal", "simulate", "--sensor", "acc", "--seed", "1", "--out", csv],
                       env=env, check=True, stdout=subprocess.DEVNULL)
        cmd = [sys.executable, "-m", "jaxcal", "calibrate", csv, "--reference", "1000", "--method", a.method,
               "--json", os.path.join(d, "out.json")]
        floor_cmd = [sys.executable, "-c", "import jax, jax.numpy"]
        cold = []
        for i in range(a.repeat):
            env_i = dict(env, JAXCAL_CACHE_DIR=os.path.join(d, f"cold{i}"))
            cold.append(timed(cmd, env_i))
        timed(cmd, env)  # fill the cache
        # The floor and the warm command alternate, so that both see the same phases of a
        # noisy machine; each warm run is also divided by the floor run just before it.
        floor, warm = [], []
        for _ in range(a.repeat):
            floor.append(timed(floor_cmd, env))
            warm.append(timed(cmd, env))
    med = statistics.median
    pairs = med([w / f for w, f in zip(warm, floor)])
    print(f"jaxcal calibrate --method {a.method}, 36 positions, median of {a.repeat} runs:")
    print(f"  python + import jax (floor): {med(floor):6.2f} s")
    print(f"  cold (empty caches):         {med(cold):6.2f} s   ({med(cold) / med(floor):.2f}x floor)")
    print(f"  warm (caches filled):        {med(warm):6.2f} s   ({med(warm) / med(floor):.2f}x floor; goal <= 1.5x; "
          f"median of the {a.repeat} warm/floor pairs {pairs:.2f}x)")
    probe = ("import runpy, sys; sys.argv = ['jaxcal'] + sys.argv[1:]; "
             "import jaxcal.cli as c; c.main(sys.argv[1:]); "
             "print(' '.join(m for m in ('emcee', 'matplotlib', 'distributed', 'dask', 'jaxcal.sim.emulator', "
             "'jaxcal.apps.posterior') if m in sys.modules), file=sys.stderr)")
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, JAXCAL_CACHE_DIR=os.path.join(d, "cache"))
        csv = os.path.join(d, "acc.csv")
        subprocess.run([sys.executable, "-m", "jaxcal", "simulate", "--sensor", "acc", "--seed", "1", "--out", csv],
                       env=env, check=True, stdout=subprocess.DEVNULL)
        p = subprocess.run([sys.executable, "-c", probe, "calibrate", csv, "--reference", "1000"], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, check=True)
    loaded = p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ""
    print(f"  heavy modules loaded by calibrate: {loaded or 'none'}")


if __name__ == "__main__":
    main()
