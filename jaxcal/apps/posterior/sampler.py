"""The emcee sampler and `posterior`, the public entry point; the posterior JSON."""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
import warnings

import jax.numpy as jnp
import numpy as np

from ...core import model
from ...core.model import JSON_SCALE, PARAM_KEYS
from ...errors import InputError
from .density import log_posterior_batch
from .laplace import Laplace, _laplace_draws, _noise_marginal, laplace_checked
from .mode import STARTS
from .prior import Prior
from .samples import SAMPLE_KEYS, SAMPLES_FORMAT, SAMPLES_VERSION

POSTERIOR_FORMAT = "jaxcal.posterior"
POSTERIOR_VERSION = 1
METHODS = ("mcmc", "laplace")
#: emcee's rule: trust τ (and the chain) only when it is at least this many τ long.
MIN_TAU_MULTIPLE = 50
#: Warn when an MCMC sd and the Laplace sd differ by more than this (relative).
SD_TOLERANCE = 0.25
#: Runs estimated to take longer than this (seconds) get a progress bar (when tqdm is there).
PROGRESS_AFTER_S = 3.0
#: emcee's own work per step of 32 walkers (proposals, bookkeeping), about 150 µs on the
#: machines this was measured on: added to the timed log-posterior calls for the estimate.
EMCEE_STEP_S = 1.5e-4


@dataclasses.dataclass(frozen=True)
class Posterior:
    """The result of `posterior`.

    `samples` (S, 10): columns `SAMPLE_KEYS` (the nine `PARAM_KEYS`, then `noise_sd`), in
    the calibration JSON's units (angles in degrees) — the MCMC chain after burn-in and
    thinning, or draws from the Laplace approximation. `summary`: the `jaxcal.apps.posterior`
    JSON dict. `chain` (steps, walkers, ndim): the raw emcee chain in model units with log σ
    as the 10th column (None for Laplace). `laplace`: the `Laplace` approximation.
    `calibration`: the least-squares `Calibration` the walkers started from."""

    samples: np.ndarray
    summary: dict
    laplace: Laplace
    calibration: object
    chain: np.ndarray | None = None
    burn_in: int | None = None
    thin: int | None = None
    keys: tuple = SAMPLE_KEYS

    def save_npz(self, path) -> None:
        """Write the samples file (see the module docstring for its keys)."""
        s = self.summary
        with open(path, "wb") as f:  # np.savez would append .npz to a path without it
            self._savez(f, s)

    def _savez(self, f, s):
        np.savez(
            f, format=np.array(SAMPLES_FORMAT), version=np.array(SAMPLES_VERSION),
            sensor=np.array(s["sensor"] or ""), units=np.array(s["units"] or ""),
            reference=np.array(float(s["reference"])), method=np.array(s["method"]),
            keys=np.array(self.keys), samples=np.asarray(self.samples, dtype=float),
        )


def _to_json_units(theta):
    return np.asarray(theta)[..., :9] * JSON_SCALE


def _stats(col):
    q = np.quantile(col, [0.025, 0.5, 0.975])
    return {"mean": float(np.mean(col)), "sd": float(np.std(col, ddof=1)),
            "q025": float(q[0]), "q500": float(q[1]), "q975": float(q[2])}


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _record(*, sensor, units, reference, method, params, noise, laplace_sd, acceptance, tau, n_eff,
            walkers, steps, seed, checks=None):
    # The contract's keys first, in their order; issue 18's `mode`, `goodness_of_fit` and
    # `flags` after them (added, none renamed).
    return _clean({
        "format": POSTERIOR_FORMAT, "version": POSTERIOR_VERSION, "sensor": sensor, "units": units,
        "reference": float(reference), "method": method, "params": params, "noise_sd": noise,
        "laplace_sd": laplace_sd, "acceptance_fraction": acceptance, "autocorr_time": tau,
        "n_effective": n_eff, "walkers": walkers, "steps": steps, "seed": seed, **(checks or {}),
    })


def _checks_record(lap: Laplace, cal, samples_per_position) -> dict:
    """The `mode`, `goodness_of_fit` and `flags` keys of the posterior JSON."""
    from .mode import STARTS

    f = lap.fit
    val = lambda a: float(np.asarray(a))
    p_each = np.asarray(f.outlier_p_each)
    from .flags import OUTLIER_ALPHA

    outliers = [int(i) for i in np.flatnonzero(p_each < OUTLIER_ALPHA)]
    t = np.asarray(f.studentized)
    ds = lap.noise_datasheet
    ratio = None if (ds is None or lap.noise_fixed) else float(lap.noise_sd) / ds
    return {
        "mode": {"converged": bool(lap.ok), "start": STARTS[int(lap.start)], "iterations": int(lap.iterations),
                 "newton_step_sd": val(lap.newton_sd), "least_squares_converged": bool(cal.converged),
                 "least_squares_reason": cal.reason},
        "goodness_of_fit": {
            "noise": "given" if lap.noise_fixed else "estimated", "dof": int(lap.dof),
            "chi2": val(f.chi2), "chi2_p_high": val(f.chi2_p_high), "chi2_p_low": val(f.chi2_p_low),
            "studentized_max": float(np.max(np.abs(t))) if np.all(np.isfinite(t)) else None,
            "outlier_index": int(f.outlier) if np.isfinite(val(f.outlier_p)) else None,
            "outlier_p": val(f.outlier_p), "outliers": outliers,
            "noise_datasheet": ds, "samples_per_position": samples_per_position, "noise_ratio": ratio,
        },
        "flags": list(lap.flags),
    }


def _laplace_summary(lap: Laplace):
    mode = _to_json_units(lap.mode)
    sd, lo, hi = (_to_json_units(a) for a in (lap.sd, lap.q025, lap.q975))
    params = {k: {"mean": float(mode[i]), "sd": float(sd[i]), "q025": float(lo[i]), "q500": float(mode[i]),
                  "q975": float(hi[i])} for i, k in enumerate(PARAM_KEYS)}
    if lap.noise_fixed:
        v = float(lap.noise_sd)
        noise = {"mean": v, "sd": 0.0, "q025": v, "q500": v, "q975": v}
    else:
        mean, sd_, q025, q500, q975 = (float(a) for a in _noise_marginal(lap.noise_sd, float(lap.dof)))
        noise = {"mean": mean, "sd": sd_, "q025": q025, "q500": q500, "q975": q975}
    return params, noise


def _want_progress(progress, est_seconds):
    """A progress bar: as asked, else only for a long run drawn on a terminal (never into a
    redirected log, where its carriage returns pile up)."""
    if progress is None:
        if est_seconds < PROGRESS_AFTER_S or not sys.stderr.isatty():
            return False
        import importlib.util

        return importlib.util.find_spec("tqdm") is not None
    if progress:
        import importlib.util

        if importlib.util.find_spec("tqdm") is None:
            raise ImportError("the progress bar needs tqdm: pip install 'jaxcal[progress]' (or pass progress=False)")
    return bool(progress)


def _hdf5_backend(path, walkers, ndim):
    import importlib.util

    if importlib.util.find_spec("h5py") is None:
        raise ImportError("the HDF5 backend needs h5py: pip install 'jaxcal[hdf5]'")
    import emcee

    b = emcee.backends.HDFBackend(os.fspath(path), name="jaxcal")
    b.reset(walkers, ndim)
    return b


def _moves(moves):
    import emcee

    if moves is None or moves == "de":
        return emcee.moves.DEMove()
    if moves == "stretch":
        return emcee.moves.StretchMove()
    if isinstance(moves, str):
        raise ValueError(f"unknown moves {moves!r}; use 'de', 'stretch' or emcee move objects")
    return moves


def run_sampler(y, reference, centre, lap: Laplace, *, noise_sd=None, prior: Prior, walkers: int = 32,
                steps: int = 5000, seed: int = 0, init_scale: float = 0.1, moves="de", progress=None,
                backend=None, warn: bool = True):
    """emcee on `log_posterior_batch` with walkers in a ball around `centre` (9,) (model
    units). Returns (sampler, chain (steps, walkers, ndim), τ (ndim,), burn-in, thin).
    See `posterior` for the arguments."""
    import emcee

    fixed = noise_sd is not None
    ndim = 9 if fixed else 10
    yj, rj = jnp.asarray(y, dtype=float), jnp.asarray(float(reference))
    sdj = jnp.asarray(noise_sd) if fixed else None

    def log_prob(x):  # emcee's (n, ndim) float64 arrays go in as they are (jnp.asarray costs ~15 µs)
        return np.asarray(log_posterior_batch(x, yj, rj, prior, sdj))

    rng = np.random.default_rng(seed)
    x0 = np.asarray(centre, dtype=float)
    width = init_scale * np.asarray(lap.scale)
    if not fixed:
        x0 = np.append(x0, math.log(float(lap.noise_sd)))
        width = np.append(width, init_scale / math.sqrt(2.0 * lap.dof))
    if not np.all(np.isfinite(width)) or np.any(width <= 0):
        raise InputError("the Laplace approximation at the least-squares optimum is not finite: the data do not "
                         "determine the nine parameters well enough to start the sampler")
    p0 = x0[None, :] + width[None, :] * rng.standard_normal((walkers, ndim))
    lp0 = log_prob(p0)
    if not np.all(np.isfinite(lp0)):
        from .flags import outside_prior

        bad = ~np.isfinite(lp0)
        lo, hi = np.asarray(prior.lower), np.asarray(prior.upper)
        where = outside_prior(x0[:9], lo, hi)
        if where:  # the centre itself: the start is the problem, not the ball
            raise InputError(f"the sampler's start has {'; '.join(where)}: the walkers cannot start there. "
                             "Start from a converged mode inside the prior (jaxcal.apps.posterior.posterior does)")
        keys = sorted({k for w in p0[bad] for k in (PARAM_KEYS[i] for i in range(9)
                                                     if not lo[i] <= w[i] <= hi[i])}, key=PARAM_KEYS.index)
        raise ValueError(f"{int(bad.sum())} starting walker(s) have zero posterior density"
                         + (f" ({', '.join(keys)} outside the prior bounds)" if keys else "")
                         + "; the start is within init_scale x the Laplace sd of a bound: reduce init_scale "
                         "or widen the prior")
    # Time the two shapes emcee uses (compiling them first), to decide on a progress bar.
    half = p0[: walkers // 2]
    log_prob(half)
    t0 = time.perf_counter()
    for _ in range(5):
        log_prob(half)
    per_call = (time.perf_counter() - t0) / 5
    est = steps * (2 * per_call + EMCEE_STEP_S)
    show = _want_progress(progress, est)
    be = None if backend is None else _hdf5_backend(backend, walkers, ndim)
    sampler = emcee.EnsembleSampler(walkers, ndim, log_prob, vectorize=True, backend=be, moves=_moves(moves))
    state = emcee.State(p0, log_prob=lp0, random_state=np.random.RandomState(seed).get_state())
    sampler.run_mcmc(state, steps, progress=show)
    chain = sampler.get_chain()
    tau = sampler.get_autocorr_time(tol=0)
    tau_max = float(np.max(tau))
    if warn and not steps >= MIN_TAU_MULTIPLE * tau_max:
        worst = (SAMPLE_KEYS if ndim == 10 else PARAM_KEYS)[int(np.argmax(tau))]
        warnings.warn(
            f"the chain of {steps} steps is only {steps / tau_max:.1f} autocorrelation times long "
            f"(tau up to {tau_max:.0f} steps, for {worst}); emcee's estimate needs at least "
            f"{MIN_TAU_MULTIPLE} tau: run at least {math.ceil(MIN_TAU_MULTIPLE * tau_max)} steps",
            RuntimeWarning, stacklevel=3,
        )
    burn = int(min(math.ceil(3 * tau_max), steps // 2)) if np.isfinite(tau_max) else steps // 2
    thin = max(1, int(np.min(tau) / 2)) if np.all(np.isfinite(tau)) else 1
    return sampler, chain, tau, burn, thin


def posterior(positions, reference, *, method: str = "mcmc", noise_sd: float | None = None, walkers: int = 32,
              steps: int = 5000, seed: int = 0, prior: Prior | str | None = None, sensor: str | None = None,
              units: str | None = None, init_scale: float = 0.1, moves="de", progress: bool | None = None,
              backend=None, laplace_draws: int = 4000, fit="lm", samples_per_position: int | None = None,
              warn: bool = True) -> Posterior:
    """The posterior of the nine SEM parameters (and the noise sd) of one unit.

    **Arguments:**
    - `positions`: (m, 3) raw readings; `reference`: |y| in the same units (> 0).
    - `method`: `mcmc` (emcee, the default) or `laplace` (the Laplace approximation only;
      the sampler fields of the summary are None).
    - `noise_sd`: the per-axis sd of one position, fixed; default: a parameter (log σ).
    - `walkers` (≥ 2 · ndim, ndim = 10, or 9 with `noise_sd`), `steps`, `seed`: the
      sampler; the seed fixes the starting ball, the moves and the Laplace draws.
    - `prior`: a `Prior`, `"flat"` (default) or `"datasheet"` (needs `sensor`; data in mg / mG).
    - `sensor`, `units`: recorded in the summary (and pick the data-sheet prior).
    - `init_scale`: the starting ball's size as a fraction of the Laplace sd.
    - `moves`: `"de"` (emcee's differential-evolution move, the default), `"stretch"`
      (emcee's default move) or any emcee moves specification.
    - `progress`: a tqdm progress bar; default: only for runs estimated > 3 s.
    - `backend`: a path: store the chain in an HDF5 file (`jaxcal[hdf5]`).
    - `laplace_draws`: samples drawn from the approximation for `method="laplace"`.
    - `fit`: the engine of the least-squares fit, one of the two starts of the search for
      the posterior's mode (a name or an engine object; default LM).
    - `samples_per_position`: K, when each position is a mean of K samples: the noise
      estimate is then compared with the data sheet's per-sample noise / √K (needs
      `sensor`, data in mg / mG); without it only an estimate above the single-sample
      figure is flagged.
    - `warn`: issue the `RuntimeWarning`s (short chain, MCMC vs Laplace, calibration notes,
      the goodness-of-fit flags).

    Both methods work at the converged mode of the posterior's density (`mode` module),
    searched from the least-squares fit and the geometric fits. Where there is none the
    unit is refused (`InputError`, whose message names the cause). The goodness-of-fit
    checks at the mode (χ² with the noise given, outliers, the noise against the data
    sheet) go into the summary's `flags` and, with `warn`, are issued as `RuntimeWarning`s.

    **Returns:** a `Posterior` (`samples`, `summary`, `laplace`, `calibration`, `chain`).
    Bad data raise `InputError` (NaN rows, non-positive reference, too few positions, no
    converged mode), bad settings `ValueError`.
    """
    from ...core import engines
    from .. import checks
    from ..calibration import fit_checked

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    fit_engine = engines.get(fit)
    noise_sd = checks.check_noise_sd(noise_sd)
    ndim = 9 if noise_sd is not None else 10
    if method == "mcmc":
        if not isinstance(walkers, (int, np.integer)) or walkers < 2 * ndim:
            raise ValueError(
                f"walkers={walkers} is too few for {ndim} parameters: emcee's ensemble moves need at least "
                f"2 · ndim = {2 * ndim} walkers (32 is a good default)"
            )
        if not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not init_scale > 0:
        raise ValueError(f"init_scale must be positive, got {init_scale}")
    y = checks.check_inputs(positions, reference)
    reference = float(reference)
    checks.check_dof(len(y), noise_sd is not None)
    if prior is None or prior == "flat":
        prior = Prior.flat(reference)
    elif prior == "datasheet":
        if sensor is None:
            raise ValueError("the data-sheet prior needs sensor='acc' or 'mag'")
        prior = Prior.datasheet(sensor, reference)
    elif not isinstance(prior, Prior):
        raise ValueError(f"prior must be a Prior, 'flat' or 'datasheet', got {prior!r}")

    if samples_per_position is not None and not (isinstance(samples_per_position, (int, np.integer))
                                                 and samples_per_position >= 1):
        raise ValueError(f"samples_per_position must be a positive integer, got {samples_per_position!r}")
    cal = fit_checked(y, reference, fit_engine, noise_sd=noise_sd, warn=False, refuse=False)
    # Data-sheet figures are in mg / mG: compare only data in those units (or unlabelled).
    ds_sensor = sensor if units in (None, "mg", "mG") else None
    lap = laplace_checked(y, reference, model.to_vector(cal.params), noise_sd=noise_sd, prior=prior,
                          sensor=ds_sensor, samples_per_position=samples_per_position, fit_converged=cal.converged)
    if not bool(lap.ok):
        raise InputError(lap.reason)
    if warn:
        for note in cal.diagnostics["warnings"]:
            if " outlier position(s): " in note:
                continue  # the posterior's own outlier test (lap.flags) speaks for it
            if not cal.converged and note.endswith(cal.reason):
                note = (f"the least-squares fit ({fit_engine.label}) did not converge ({cal.reason}); the "
                        f"posterior's mode was found from the {STARTS[int(lap.start)]} start")
            warnings.warn(note, RuntimeWarning, stacklevel=2)
        for flag in lap.flags:
            warnings.warn(flag, RuntimeWarning, stacklevel=2)
    centre = np.asarray(lap.mode)
    extra = _checks_record(lap, cal, samples_per_position)
    lap_sd_json = _to_json_units(lap.sd)
    laplace_sd = dict(zip(PARAM_KEYS, (float(x) for x in lap_sd_json)))

    if method == "laplace":
        params, noise = _laplace_summary(lap)
        samples = _laplace_draws(lap, laplace_draws, np.random.default_rng(seed))
        samples = np.column_stack([_to_json_units(samples), samples[:, 9]])
        summary = _record(sensor=sensor, units=units, reference=reference, method=method, params=params,
                          noise=noise, laplace_sd=laplace_sd, acceptance=None, tau=None, n_eff=None,
                          walkers=None, steps=None, seed=None, checks=extra)
        return Posterior(samples, summary, lap, cal)

    sampler, chain, tau, burn, thin = run_sampler(
        y, reference, centre, lap, noise_sd=noise_sd, prior=prior, walkers=int(walkers), steps=int(steps),
        seed=seed, init_scale=init_scale, moves=moves, progress=progress, backend=backend, warn=warn)
    flat = chain[burn::thin].reshape(-1, chain.shape[-1])
    sigma = np.full(len(flat), noise_sd) if noise_sd is not None else np.exp(flat[:, 9])
    samples = np.column_stack([_to_json_units(flat), sigma])
    params = {k: _stats(samples[:, i]) for i, k in enumerate(PARAM_KEYS)}
    if noise_sd is not None:
        noise = {"mean": noise_sd, "sd": 0.0, "q025": noise_sd, "q500": noise_sd, "q975": noise_sd}
    else:
        noise = _stats(samples[:, 9])
    acc = float(np.mean(sampler.acceptance_fraction))
    tau_max = float(np.max(tau))
    n_eff = int(walkers * (steps - burn) / tau_max) if tau_max > 0 and np.isfinite(tau_max) else None
    if warn:
        if not 0.1 < acc < 0.9:
            warnings.warn(f"mean acceptance fraction {acc:.3f} is outside (0.1, 0.9): the chain may not have mixed",
                          RuntimeWarning, stacklevel=2)
        off = {k: params[k]["sd"] / laplace_sd[k] - 1.0 for k in PARAM_KEYS if laplace_sd[k] > 0}
        bad = {k: v for k, v in off.items() if abs(v) > SD_TOLERANCE}
        if bad:
            txt = ", ".join(f"{k} {v:+.0%}" for k, v in bad.items())
            warnings.warn(f"MCMC and Laplace sd differ by more than {SD_TOLERANCE:.0%} ({txt}): the posterior is "
                          "not close to Gaussian, or the chain is too short", RuntimeWarning, stacklevel=2)
    summary = _record(
        sensor=sensor, units=units, reference=reference, method=method, params=params, noise=noise,
        laplace_sd=laplace_sd, acceptance=acc, tau=dict(zip(SAMPLE_KEYS, (float(t) for t in tau))),
        n_eff=n_eff, walkers=int(walkers), steps=int(steps), seed=int(seed), checks=extra)
    return Posterior(samples, summary, lap, cal, chain=chain, burn_in=burn, thin=thin)
