"""What the mode search and the goodness of fit say, in words (host side): the reason a unit
is refused, and the flags that question a fit that was not.

Thresholds, and why:

* `GOF_ALPHA` = 1e-3: a χ² (noise given) beyond its 0.999 quantile, or below its 0.001
  quantile, is flagged. On good data a unit is flagged 0.1 % of the time per tail; a
  position displaced by 20 σ adds ≈ (1 − h)·400 to a χ² whose sd is √(2ν) ≈ 5–7.
* `OUTLIER_ALPHA` = 1e-3: a position whose studentized residual has a Bonferroni-adjusted
  p-value (× m) below it. With the noise given that is |z| > 4.1 σ for 21 positions, 4.3 σ
  for 36; with it estimated the yardstick is the other positions' noise sd (t_{ν−1}),
  which the outlier cannot inflate — 6.9 for 21 positions, 5.0 for 36.
* `GAUSS_TOL` = 0.3: the approximation checks itself (see below).
* `NOISE_FACTOR` = 2, `NOISE_ALPHA` = 1e-3: an estimated noise sd whose 99.9 % one-sided
  bound lies beyond 2× (or below ½×) the data sheet's noise of one position. The data
  sheet gives typical figures, so a factor 2 is allowed before the data are questioned.
  The data sheet states the noise of one *sample*; a position that is the mean of K samples
  has sd per-sample / √K. Without K (`samples_per_position`) the check can only say that a
  noise estimate is above the single-sample figure — no mean of samples is noisier than one
  sample — so it cannot see an outlier that inflates the estimate of a 100-sample mean by
  4× (0.9 → 3.6 mg is still below 9 mg); the outlier check does.
"""

from __future__ import annotations

import math

import numpy as np

from ...core.model import JSON_SCALE, PARAM_KEYS
from .mode import MODE_TOL, OUTLIER_ALPHA, STATUS

GOF_ALPHA = 1e-3
NOISE_FACTOR = 2.0
NOISE_ALPHA = 1e-3
#: The Laplace approximation's self-check (`laplace._gauss_check`): the log-posterior's drop
#: to each interval end over the drop the approximation assumes may differ from 1 by this
#: much in log (a factor 1.35, the interval end ≈ 15 % off). On good sessions it is below
#: 0.002; on ±40° caps above 2.
GAUSS_TOL = 0.3
#: At most this many outlying positions are named in one flag.
MAX_NAMED = 5
DATASHEET_UNITS = {"acc": "mg", "mag": "mG"}


def _fmt(key, value):
    return f"{key} = {value:.4g}"


def outside_prior(vector, lower, upper) -> list[str]:
    """'sf_z = 0.153, outside the prior's [0.2, 5]' for every parameter of `vector` (model
    units) outside the bounds (JSON units in the text)."""
    v, lo, hi = (np.asarray(a, dtype=float) * JSON_SCALE for a in (vector, lower, upper))
    return [f"{_fmt(k, v[i])}, outside the prior's [{lo[i]:.4g}, {hi[i]:.4g}]" for i, k in enumerate(PARAM_KEYS)
            if not lo[i] <= v[i] <= hi[i]]


def _outside_keys(vector, lower, upper):
    v = np.asarray(vector, dtype=float)
    return [k for i, k in enumerate(PARAM_KEYS) if not lower[i] <= v[i] <= upper[i]]


def refusal(code, mode, step, steps, lower, upper, start_vector, fit_converged) -> str:
    """Why a unit has no Laplace approximation (search code `code` ≠ 0), naming the cause."""
    name = STATUS[int(code)]
    if name == "max_steps":
        why = (f"the search for the posterior's mode did not converge in {int(steps)} steps (its Newton step is "
               f"still {float(step):.3g} posterior sd, above {MODE_TOL:g})")
        past = outside_prior(mode, lower, upper)
        if past:
            why += (f" and it climbed past a prior bound: its best point has {'; '.join(past)} — the density keeps "
                    "rising there, the data do not determine "
                    f"{', '.join(_outside_keys(mode, lower, upper))}")
    elif name == "not_negative_definite":
        why = ("the log-posterior's Hessian is not negative definite at the best point found: the data do not "
               "determine the nine parameters")
    elif name == "past_prior_bound":
        keys = _outside_keys(mode, lower, upper)
        why = (f"the posterior's density rises up to a prior bound — the search climbed to "
               f"{'; '.join(outside_prior(mode, lower, upper))} — so the data do not determine {', '.join(keys)}")
    else:
        why = "the log-posterior is not finite at any start (the least-squares fit or the sphere fit)"
    text = f"no converged mode of the posterior: {why}"
    bad = outside_prior(start_vector, lower, upper)
    if bad:
        keys = _outside_keys(start_vector, lower, upper)
        cause = ("the fit did not converge" if fit_converged is False else
                 f"the data do not determine {', '.join(keys)}" if fit_converged else
                 f"the fit did not converge or the data do not determine {', '.join(keys)}")
        text += f"; the least-squares start has {'; '.join(bad)}: {cause}"
    return text + HINT


#: What to do about a refused unit.
HINT = (". Add positions that turn the sensor about all three axes (a cap of directions does not determine the "
        "scale factors and biases), or use the data-sheet prior (prior='datasheet', --prior datasheet)")


def datasheet_noise(sensor, samples_per_position):
    """(the data sheet's noise sd of one position or, without K, of one sample; K or None)."""
    from ...sim.simulator import DATASHEET

    if sensor not in DATASHEET:
        return None, None
    per_sample = DATASHEET[sensor]["noise_sd"]
    if samples_per_position is None:
        return per_sample, None
    return per_sample / math.sqrt(samples_per_position), int(samples_per_position)


def noise_flags(sd_hat, nu, sensor, samples_per_position) -> list[str]:
    """Flags of an estimated noise sd against the data sheet (see the module docstring)."""
    from scipy.stats import chi2

    expect, K = datasheet_noise(sensor, samples_per_position)
    if expect is None or not math.isfinite(sd_hat):
        return []
    u = DATASHEET_UNITS[sensor]
    ratio = sd_hat / expect
    what = (f"the data sheet's {sensor} noise for a mean of {K} samples, {expect:.3g} {u}" if K else
            f"the data sheet's {sensor} noise of one sample, {expect:.3g} {u} (a mean of K samples has 1/sqrt(K) "
            "of it: give samples_per_position / --samples-per-position K to check more closely)")
    out = []
    if nu * (sd_hat / (NOISE_FACTOR * expect)) ** 2 > chi2.ppf(1 - NOISE_ALPHA, nu):
        out.append(f"noise sd estimate {sd_hat:.3g} {u} is {ratio:.2g} x {what}: an outlier, an unmodelled error, "
                   "motion during positions, or data not in mg / mG; the intervals are then wider than the sensor "
                   "warrants, or wrong")
    elif K and nu * (NOISE_FACTOR * sd_hat / expect) ** 2 < chi2.ppf(NOISE_ALPHA, nu):
        out.append(f"noise sd estimate {sd_hat:.3g} {u} is only {ratio:.2g} x {what}: is K right, or were the "
                   "readings filtered?")
    return out


def unit_flags(fit, i, m, fixed, noise_sd, q025, q975, lower, upper, sensor, samples_per_position,
               gauss=None) -> list[str]:
    """The goodness-of-fit flags of unit `i` of a batch (see the module docstring)."""
    nu = m - 9
    out = []
    if nu == 0:
        out.append(f"unchecked: {m} positions leave no degree of freedom, the fit passes through every position, so "
                   "nothing can test it — an outlier or a wrong noise sd would go unseen; add positions")
    if fixed:
        chi2, hi, lo = float(fit.chi2[i]), float(fit.chi2_p_high[i]), float(fit.chi2_p_low[i])
        if hi < GOF_ALPHA:
            out.append(f"misfit: the residuals give chi2 = {chi2:.1f} on {nu} dof with the given noise sd "
                       f"{noise_sd:.4g} (p = {hi:.2g}): an outlier, an unmodelled error, or a noise sd too small; "
                       "the intervals assume the model and this noise")
        elif lo < GOF_ALPHA:
            out.append(f"the residuals give chi2 = {chi2:.1f} on {nu} dof with the given noise sd {noise_sd:.4g} "
                       f"(p = {lo:.2g} of one so small): the noise sd is probably too large, the intervals too wide")
    p_each = np.asarray(fit.outlier_p_each[i])
    bad = np.flatnonzero(p_each < OUTLIER_ALPHA)
    if bad.size:
        bad = bad[np.argsort(p_each[bad])]
        t = np.asarray(fit.studentized[i])
        named = ", ".join(f"{j} ({t[j]:+.1f}, p = {p_each[j]:.2g})" for j in bad[:MAX_NAMED])
        more = f" and {bad.size - MAX_NAMED} more" if bad.size > MAX_NAMED else ""
        yard = "the given noise sd" if fixed else "the other positions' noise"
        out.append(f"outlier: position(s) {named}{more} (0-based; studentized residual against {yard}, p adjusted "
                   f"for {m} positions) lie off the fitted ellipsoid; re-take or remove them, the intervals assume "
                   "none")
    if not fixed:
        out += noise_flags(float(noise_sd), nu, sensor, samples_per_position)
    if gauss is not None:
        g = np.asarray(gauss[i])
        dev = np.abs(np.log(np.where(g > 0, g, 1e-300)))
        bad = [j for j in range(9) if not np.all(dev[:, j] <= GAUSS_TOL)]
        if bad:
            worst = ", ".join(f"{PARAM_KEYS[j]} {g[0, j]:.2g}/{g[1, j]:.2g}" for j in bad[:MAX_NAMED])
            out.append(f"not Gaussian: at the ends of the 95 % intervals the log-posterior drops by a different amount "
                       f"than the Laplace approximation assumes (ratio lower/upper end, 1 = Gaussian: {worst}); its "
                       "intervals are not the posterior's. A long MCMC run samples the posterior itself; a posterior "
                       "this far from Gaussian usually means the positions do not determine the parameters well (a "
                       "cap of directions, too few positions): add positions or use the data-sheet prior")
    lo_, hi_ = np.asarray(q025[i]), np.asarray(q975[i])
    cut = [k for j, k in enumerate(PARAM_KEYS) if lo_[j] < lower[j] or hi_[j] > upper[j]]
    if cut:
        out.append(f"the 95 % interval of {', '.join(cut)} crosses the prior's bound: the posterior is cut there and "
                   "the Laplace interval is not its interval")
    return out


def describe(lap, v0, prior, fit_ok, sensor, samples_per_position):
    """`lap` (a batch) with `reason`, `flags`, `flagged` and `noise_datasheet` filled in."""
    n, m = np.asarray(lap.mode).shape[0], lap.dof + 9
    lower, upper = np.asarray(prior.lower, dtype=float), np.asarray(prior.upper, dtype=float)
    per_unit = lower.ndim == 2
    ok, code = np.asarray(lap.ok), np.asarray(lap.status)
    mode, step, k = np.asarray(lap.mode), np.asarray(lap.newton_sd), np.asarray(lap.iterations)
    sd = np.asarray(lap.noise_sd)
    reasons, flags = [], []
    for i in range(n):
        lo, hi = (lower[i], upper[i]) if per_unit else (lower, upper)
        fc = None if fit_ok is None else bool(fit_ok[i])
        if ok[i]:
            reasons.append("")
            flags.append(tuple(unit_flags(lap.fit, i, m, lap.noise_fixed, float(sd[i]), lap.q025, lap.q975, lo, hi,
                                          sensor, samples_per_position, lap.gauss_ratio)))
        else:
            reasons.append(refusal(code[i], mode[i], step[i], k[i], lo, hi, v0[i], fc))
            flags.append(())
    expect = datasheet_noise(sensor, samples_per_position)[0]
    return lap._replace(reason=tuple(reasons), flags=tuple(flags), flagged=np.array([bool(f) for f in flags]),
                        noise_datasheet=expect)
