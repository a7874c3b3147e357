"""Parameter uncertainty: the posterior of the nine SEM parameters (emcee), its Laplace
approximation, and the heading uncertainty it implies.

    post = jaxcal.apps.posterior(positions, reference)              # emcee, 32 walkers × 5000 steps
    post.summary                                               # the `jaxcal.apps.posterior` JSON dict
    post.samples                                               # (S, 10): PARAM_KEYS + noise_sd, JSON units

## The model

The likelihood is that of the shared Thin-Shell residuals (`model.residuals`):
r_i = |ŷ_i|² − |y|² is taken as Gaussian with sd `noise_sd · f_i(θ)`, where
f_i = 2 |Mᵀ ŷ_i| (`diagnostics.residual_sd_factor`) is the first-order sd of r_i per unit of
per-axis reading noise. `noise_sd` is the per-axis sd of one **position** (a mean of K
samples has the per-sample sd / √K). The density keeps the −Σ log(noise_sd · f_i) term,
so it is the proper density of the residuals under that variance model (its θ-dependence
through f_i is tiny). The noise sd is a parameter, sampled as log σ, unless fixed.

Priors (`Prior`, all overridable):

* **flat** (the default, `Prior.flat(reference)`): uniform within wide bounds — angles
  within ±30°, scale factors in [0.2, 5], biases within ±2 |y| — which a real sensor never
  reaches, so the posterior is the likelihood's.
* **datasheet** (`Prior.datasheet(sensor, reference)`): the same bounds plus independent
  Gaussians from the ADIS16405 data sheet (`jaxcal.sim.simulator.DATASHEET`): angles
  N(0, non-orthogonality), scale factors N(mid, half-range) of actual / nominal
  sensitivity, biases N(0, initial bias 1σ) — in mg / mG; `unit_scale` converts, `widen`
  multiplies every sd.
* **noise**: log σ ~ Normal(log(1e-3 |y|), 3²) — weakly informative (a factor 20 per sd,
  centred on a typical sensor's 0.1 % of full field), negligible against the likelihood
  (whose curvature in log σ is ≈ 2(m − 9)).

`Prior.replace(bounds={key: (lo, hi)}, gaussian={key: (mean, sd)}, noise=(median, log_sd))`
overrides any of these, with the JSON keys and units (angles in degrees).

## Laplace

The approximation is taken only at a **converged mode of the posterior's own density**
(`mode`, issue 18): a damped Gauss–Newton search maximises the log-posterior — the weighted
residuals rᵢ / (σ fᵢ), not eq. 7's Σ rᵢ², which on a cap of directions keeps falling away
from the truth — from the least-squares optimum and the sphere fit, and keeps the best
converged maximum inside the prior bounds (converged: the Newton step below 10⁻³ posterior
sd and the Hessian negative definite). Where there is none, `ok` is False and `reason` names
the cause and the parameter ("the posterior's density rises up to a prior bound — the search
climbed to b_z = −2003, outside the prior's [−2000, 2000] …"); `posterior` raises
`InputError` (exit code 2 in the CLI). The covariance is −H⁻¹, H the JAX Hessian of the
log-posterior in θ at the mode (with the noise sd at its residual estimate σ̂,
`diagnostics.noise_sd_estimate`, m − 9 dof). When the noise sd is estimated, σ is then
integrated out analytically as in the locally linear model with a flat prior on log σ: θ
is Student t with ν = m − 9 dof and scale √diag(−H⁻¹) (reported sd = scale · √(ν/(ν − 2));
intervals from the t quantiles), and σ² ~ ν σ̂² / χ²_ν. (A plain joint Gaussian would be
≈ 30 % too narrow for 21 positions.) With a fixed noise sd the approximation is the Gaussian
N(mode, −H⁻¹). `laplace` is `laplace_batch`'s program at n = 1: one code path.

## Goodness of fit (`flags`)

At the mode (thresholds and their reasons in `flags`): with the noise given, χ² = Σ (rᵢ /
(σ fᵢ))² against χ²_{m−9} (a misfit, with its p-value); per position, sequential
studentized-residual tests (an outlier, with its index — against the given noise, or the
other positions' noise when it is estimated); with the noise estimated and `sensor` given,
the estimate against the data sheet's noise (per sample / √K for a mean of K samples;
without K only an estimate above one sample's noise can be flagged); the approximation's
own check (the log-posterior's drop to each interval end against the Gaussian's); an
interval cut by a prior bound; no degree of freedom left. The findings are `Laplace.flags`,
the JSON's `flags` (with `mode` and `goodness_of_fit`, keys added after the contract's),
`RuntimeWarning`s from `posterior` and `laplace`, and "flag:" lines on the CLI's stderr.

## Sampler

emcee's `EnsembleSampler` with `vectorize=True`: walkers start in a ball of
`init_scale` × the Laplace sd around the converged mode; the seed fixes the ball and,
through `emcee.State(random_state=...)`, the moves. The integrated autocorrelation time τ
is estimated on the whole chain, for every sampled quantity (the JSON's `autocorr_time`
has `noise_sd`, the τ of log σ, when the noise is sampled); a chain shorter than 50 τ gives
a `RuntimeWarning` with the numbers. Burn-in is 3 τ_max (at most half the chain), thinning
τ_min / 2; `n_effective` = walkers × (steps − burn-in) / τ_max. A warning is raised when
any posterior sd differs from the Laplace sd by more than 25 %.

## Samples file (`--samples OUT.npz`)

`np.load(path)` gives: `format` ("jaxcal.posterior.samples"), `version` (1), `sensor`,
`units` ("" when unknown), `reference`, `method` ("mcmc" or "laplace"), `keys` (the nine
`PARAM_KEYS` then "noise_sd") and `samples` (S, 10) float64 in the calibration JSON's
units (angles in degrees). MCMC: the chain after burn-in and thinning, flattened; Laplace:
draws from the approximation (seeded).

## Heading

`heading_uncertainty(acc, mag, acc_samples, mag_samples)` pairs posterior draws of the two
sensors' SEMs, computes the heading of each row of raw readings for every pair, and reports
per row the circular sd and the 95 % interval (endpoints in [0, 360); q025 > q975 means the
interval contains north). Only the calibration uncertainty is propagated, not the noise of
the rows themselves.
"""

# The package, by concern: `prior` (Prior), `density` (the log-posterior, pure JAX),
# `mode` (the mode search and the goodness of fit, pure JAX), `flags` (their findings in
# words), `laplace` (the approximation, single and batched), `sampler` (emcee and `posterior`),
# `samples` (the NPZ file), `heading` (heading uncertainty), `plot` (the corner plot).
from .density import log_likelihood as log_likelihood
from .density import log_posterior as log_posterior
from .density import log_posterior_batch as log_posterior_batch
from .density import log_prior_noise as log_prior_noise
from .density import log_prior_params as log_prior_params
from .heading import heading_samples as heading_samples
from .heading import heading_uncertainty as heading_uncertainty
from .laplace import Laplace as Laplace
from .laplace import _batch_fit as _batch_fit
from .laplace import _noise_marginal as _noise_marginal
from .laplace import laplace as laplace
from .laplace import laplace_batch as laplace_batch
from .mode import MODE_TOL as MODE_TOL
from .mode import STATUS as STATUS
from .mode import Fit as Fit
from .plot import corner_plot as corner_plot
from .prior import Prior as Prior
from .sampler import METHODS as METHODS
from .sampler import POSTERIOR_FORMAT as POSTERIOR_FORMAT
from .sampler import Posterior as Posterior
from .sampler import posterior as posterior
from .sampler import run_sampler as run_sampler
from .samples import SAMPLE_KEYS as SAMPLE_KEYS
from .samples import SAMPLES_FORMAT as SAMPLES_FORMAT
from .samples import load_samples as load_samples
