"""Comparing optimizer strategies: a Monte-Carlo over simulated units.

For each problem (the Table I preset and random units from data-sheet tolerances, MAG with
21 and ACC with 36 paper positions) and each strategy — every engine of the registry, the
faithful Thin-Shell search, or any engine object you bring (`Optimistix(optx.BFGS(...))`)
— over `units` simulated units:

* parameter RMSE / CRB sd — per parameter, the RMSE of the estimates about the truth
  divided by the RMS of the per-unit Cramér–Rao sd (evaluated at the truth with the true
  position noise); the table shows the mean and the worst of the nine;
* σ after / best — the median over units of σ_method / min over methods of σ;
* iterations (median), failures (not converged or non-finite), and the warm time per unit
  (single jitted calls after compilation, median).

Used by `jaxcal compare` and `benchmarks/compare_strategies.py` (which adds a scipy
baseline).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..core import diagnostics as dg
from ..core import model
from ..sim.simulator import simulate
from ..core import engines
from ..core import status as st
from ..core.engines import ENGINES, ThinShell

PROBLEMS = {
    "table1-mag": dict(preset="adis16405-table1", sensor="mag"),
    "table1-acc": dict(preset="adis16405-table1", sensor="acc"),
    "random-mag": dict(preset="adis16405-random", sensor="mag"),
    "random-acc": dict(preset="adis16405-random", sensor="acc"),
}
#: Strategies compared by default: every registered engine, and Thin-Shell's faithful mode.
STRATEGIES = {**ENGINES, "thinshell-faithful": ThinShell(mode="faithful")}


def strategy_engine(strategy):
    """(row name, engine) of a strategy: a name of `STRATEGIES` or an engine object."""
    if isinstance(strategy, engines.AbstractEngine):
        return strategy.label, strategy
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown method {strategy!r}; choose from {', '.join(STRATEGIES)}, or pass an engine object")
    return strategy, STRATEGIES[strategy]


@dataclasses.dataclass
class Problem:
    name: str
    y: np.ndarray  # (n, m, 3)
    reference: float
    truth: np.ndarray  # (n, 9)
    crb: np.ndarray  # (n, 9)


def make_problem(name: str, units: int, seed: int = 0) -> Problem:
    """`units` simulated units of a problem; unit i uses seed `seed + i`."""
    if name not in PROBLEMS:
        raise ValueError(f"unknown problem {name!r}; choose from {', '.join(PROBLEMS)}")
    kw = PROBLEMS[name]
    sims = [simulate(protocol="paper", seed=seed + i, **kw) for i in range(units)]
    s = kw["sensor"]
    y = np.stack([getattr(x, s) for x in sims])
    ref = sims[0].reference[s]
    truth = np.stack([np.asarray(model.to_vector(x.truth[s])) for x in sims])
    pos_sd = sims[0].noise_sd[s] / math.sqrt(sims[0].samples)
    crb = np.asarray(jax.vmap(lambda v, yy: dg.crb_sd(v, yy, ref, pos_sd))(jnp.asarray(truth), jnp.asarray(y)))
    return Problem(name, y, ref, truth, crb)


def _batched(engine):
    return jax.jit(jax.vmap(lambda y, r: engines.solve(engine, y, r), in_axes=(0, None)))


def run_strategy(problem: Problem, strategy, timing_units: int = 20) -> dict:
    """Fit every unit of `problem` with `strategy` (a name or an engine); returns the
    per-unit arrays and timing."""
    _, engine = strategy_engine(strategy)
    out = _batched(engine)(jnp.asarray(problem.y), problem.reference)
    v = np.asarray(out.vector)
    sig = np.asarray(jax.vmap(lambda vv, yy: model.sigma(model.from_vector(vv), yy, problem.reference))(
        jnp.asarray(v), jnp.asarray(problem.y)))
    # Warm per-unit time: single calls, after one call to compile.
    n_t = min(timing_units, len(problem.y))
    jax.block_until_ready(engines.solve(engine, problem.y[0], problem.reference))
    times = []
    for i in range(n_t):
        t0 = time.perf_counter()
        jax.block_until_ready(engines.solve(engine, problem.y[i], problem.reference))
        times.append(time.perf_counter() - t0)
    return {
        "vector": v, "sigma": sig, "status": np.asarray(out.status), "iterations": np.asarray(out.iterations),
        "time_per_unit": float(np.median(times)),
    }


def summarise(problem: Problem, runs: dict[str, dict]) -> list[dict]:
    """One row per strategy: the numbers of the table."""
    sig = np.stack([r["sigma"] for r in runs.values()])
    best = np.nanmin(np.where(np.isfinite(sig), sig, np.nan), axis=0)
    rows = []
    for name, r in runs.items():
        ok = (r["status"] == st.NAMES.index("converged")) & np.all(np.isfinite(r["vector"]), axis=1)
        err = r["vector"] - problem.truth
        good = np.all(np.isfinite(r["vector"]), axis=1)
        rmse = np.sqrt(np.mean(err[good] ** 2, axis=0))
        ratio = rmse / np.sqrt(np.mean(problem.crb[good] ** 2, axis=0))
        rows.append({
            "problem": problem.name, "method": name, "units": len(problem.y),
            "rmse_over_crb_mean": float(np.mean(ratio)), "rmse_over_crb_max": float(np.max(ratio)),
            "rmse_over_crb": dict(zip(model.PARAM_KEYS, map(float, ratio))),
            "sigma_over_best": float(np.nanmedian(r["sigma"] / best)),
            "iterations": float(np.median(r["iterations"])),
            "failures": int((~ok).sum()), "time_per_unit_ms": 1e3 * r["time_per_unit"],
        })
    return rows


def compare(units: int = 100, seed: int = 0, strategies=STRATEGIES, problems=tuple(PROBLEMS),
            timing_units: int = 20, extra=None) -> list[dict]:
    """The Monte-Carlo of the module docstring. `extra` maps further strategy names to
    functions `(problem) -> run dict` (the benchmark's scipy baseline)."""
    rows = []
    for pname in problems:
        prob = make_problem(pname, units, seed)
        runs = {strategy_engine(s)[0]: run_strategy(prob, s, timing_units) for s in strategies}
        for name, fn in (extra or {}).items():
            runs[name] = fn(prob)
        rows += summarise(prob, runs)
    return rows


def format_table(rows: list[dict]) -> str:
    head = f"{'problem':<11} {'method':<19} {'RMSE/CRB mean':>13} {'max':>6} {'sigma/best':>11} {'iters':>6} {'fail':>5} {'ms/unit':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['problem']:<11} {r['method']:<19} {r['rmse_over_crb_mean']:>13.3f} {r['rmse_over_crb_max']:>6.2f} "
            f"{r['sigma_over_best']:>11.6f} {r['iterations']:>6.0f} {r['failures']:>5d} {r['time_per_unit_ms']:>8.2f}"
        )
    return "\n".join(lines)
