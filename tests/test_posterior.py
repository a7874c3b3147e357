"""Parameter uncertainty (issue 4): the log-posterior, Laplace, emcee, heading propagation and
the `jaxcal posterior` / `jaxcal heading --*-posterior` command lines.

The statistical test (marked slow: `-m slow`) checks the coverage of the 95 % intervals over
simulated units whose truth is known; the rest are quick."""

from __future__ import annotations

import json
import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal.apps.posterior import (
    SAMPLE_KEYS,
    Prior,
    heading_uncertainty,
    laplace,
    laplace_batch,
    load_samples,
    log_posterior,
    log_posterior_batch,
    posterior,
)
from jaxcal.core import diagnostics as dg
from jaxcal.core import model
from jaxcal.core.model import PARAM_KEYS
from jaxcal.errors import InputError
from jaxcal.sim.simulator import simulate

CONTRACT_KEYS = ["format", "version", "sensor", "units", "reference", "method", "params", "noise_sd",
                 "laplace_sd", "acceptance_fraction", "autocorr_time", "n_effective", "walkers", "steps", "seed"]
#: Issue 18's keys, after the contract's (added; none renamed).
CHECK_KEYS = ["mode", "goodness_of_fit", "flags"]
SAMPLER_FIELDS = ["acceptance_fraction", "autocorr_time", "n_effective", "walkers", "steps", "seed"]
STAT_KEYS = {"mean", "sd", "q025", "q500", "q975"}
K = 100  # samples per position: a position mean has sd noise_sd / sqrt(K)


def position_sd(sim, sensor):
    return sim.noise_sd[sensor] / math.sqrt(sim.samples)


@pytest.fixture(scope="module")
def mag():
    return simulate(preset="adis16405-random", sensor="mag", seed=11)


# The quick tests use one shape, 21 positions (the paper's magnetometer protocol, or random
# attitudes), so that each jitted function compiles once.
M_GOOD = 21


@pytest.fixture(scope="module")
def acc_good():
    """Well-conditioned data: 21 random attitudes."""
    return simulate(preset="adis16405-random", sensor="acc", protocol="random", positions=M_GOOD, seed=4)


# --- the log-posterior ------------------------------------------------------------------------

def test_log_posterior_is_the_gaussian_of_the_shared_residuals(mag):
    v = np.asarray(model.to_vector(mag.truth["mag"]))
    sd = 0.2
    prior = Prior.flat(481.25)
    r = np.asarray(model.residuals(mag.truth["mag"], mag.mag, 481.25))
    s = sd * np.asarray(dg.residual_sd_factor(jnp.asarray(v), jnp.asarray(mag.mag)))
    expect = np.sum(-0.5 * (r / s) ** 2 - np.log(s) - 0.5 * math.log(2 * math.pi))
    expect += -0.5 * ((math.log(sd) - math.log(0.48125)) / 3.0) ** 2
    x = np.append(v, math.log(sd))
    got = float(log_posterior(jnp.asarray(x), jnp.asarray(mag.mag), 481.25, prior))
    assert got == pytest.approx(expect, rel=1e-12)
    # vectorised form (emcee's vectorize=True): (n, ndim) -> (n,); fixed noise: 9 columns
    xs = np.stack([x, x + 1e-7])
    batch = np.asarray(log_posterior_batch(jnp.asarray(xs), jnp.asarray(mag.mag), 481.25, prior, None))
    assert batch.shape == (2,) and batch[0] == pytest.approx(got, rel=1e-12)
    fixed = float(log_posterior(jnp.asarray(v), jnp.asarray(mag.mag), 481.25, prior, sd))
    assert fixed == pytest.approx(got + 0.5 * ((math.log(sd) - math.log(0.48125)) / 3.0) ** 2, rel=1e-12)
    # outside the flat bounds: -inf, never NaN
    out = v.copy()
    out[3] = -1.0
    assert float(log_posterior(jnp.asarray(np.append(out, 0.0)), jnp.asarray(mag.mag), 481.25, prior)) == -np.inf


def test_prior_overrides_and_datasheet():
    p = Prior.flat(1000.0).replace(bounds={"alpha_yx_deg": (-1.0, 2.0)}, gaussian={"b_x": (5.0, 2.0)},
                                   noise=(0.9, 1.0))
    assert float(p.lower[0]) == pytest.approx(math.radians(-1.0))
    assert float(p.upper[0]) == pytest.approx(math.radians(2.0))
    assert float(p.mean[6]) == 5.0 and float(p.inv_sd[6]) == 0.5
    assert float(p.noise_log_mean) == pytest.approx(math.log(0.9))
    d = Prior.datasheet("mag", 481.25)
    assert float(d.inv_sd[0]) == pytest.approx(1 / math.radians(0.25))  # data-sheet non-orthogonality
    assert float(d.mean[3]) == pytest.approx(1.0) and float(d.inv_sd[3]) == pytest.approx(50.0)  # ±2 %
    assert float(d.inv_sd[6]) == pytest.approx(1 / 4.0)  # bias 1 sigma, mG
    with pytest.raises(ValueError, match="unknown parameter"):
        Prior.flat(1.0).replace(bounds={"b_w": (0, 1)})
    with pytest.raises(ValueError, match="lo < hi"):
        Prior.flat(1.0).replace(bounds={"b_x": (1, 0)})


# --- Laplace ------------------------------------------------------------------------------------

def test_laplace_with_fixed_noise_is_the_crb(mag):
    """With the noise known and a flat prior, −H⁻¹ at the optimum is the Cramér–Rao bound
    (up to the second-order and log-factor terms the Gauss–Newton CRB leaves out)."""
    sd = position_sd(mag, "mag")
    cal = jaxcal.calibrate(mag.mag, 481.25, noise_sd=sd, warn=False)
    v = model.to_vector(cal.params)
    lap = laplace(mag.mag, 481.25, v, noise_sd=sd)
    crb = np.sqrt(np.diag(np.asarray(dg.crb_covariance(lap.mode, jnp.asarray(mag.mag), 481.25, sd))))
    assert bool(lap.ok) and lap.noise_fixed
    np.testing.assert_allclose(np.asarray(lap.sd), crb, rtol=0.01)
    # the weighted mode is the (unweighted) least-squares optimum to a small fraction of an sd
    assert np.all(np.abs(np.asarray(lap.mode) - np.asarray(v)) < 0.05 * crb)
    # 95 % Normal interval
    np.testing.assert_allclose(np.asarray(lap.q975 - lap.mode), 1.959964 * np.asarray(lap.sd), rtol=1e-6)


def test_laplace_estimated_noise_is_student_t(mag):
    cal = jaxcal.calibrate(mag.mag, 481.25, warn=False)
    lap = laplace(mag.mag, 481.25, model.to_vector(cal.params))
    nu = 21 - 9
    assert lap.dof == nu and not lap.noise_fixed
    assert float(lap.noise_sd) == pytest.approx(float(dg.noise_sd_estimate(lap.mode, jnp.asarray(mag.mag), 481.25)))
    np.testing.assert_allclose(np.asarray(lap.sd), np.asarray(lap.scale) * math.sqrt(nu / (nu - 2)), rtol=1e-12)
    # t_{12, 0.975} = 2.178813
    np.testing.assert_allclose(np.asarray(lap.q975 - lap.mode) / np.asarray(lap.scale), 2.178813, rtol=1e-6)


def test_laplace_batch_equals_single_units():
    sims = [simulate(preset="adis16405-random", sensor="mag", seed=s) for s in range(3)]
    y = np.stack([s.mag for s in sims])
    # (the default path, fitting the units with the vmapped LM engine, runs in the coverage test)
    vectors = np.stack([np.asarray(model.to_vector(jaxcal.calibrate(s.mag, 481.25, warn=False).params)) for s in sims])
    b = laplace_batch(y, 481.25, vectors=vectors)
    assert b.mode.shape == (3, 9) and b.cov.shape == (3, 9, 9) and bool(np.all(b.ok))
    for i, s in enumerate(sims):
        one = laplace(s.mag, 481.25, vectors[i])
        np.testing.assert_allclose(np.asarray(b.sd[i]), np.asarray(one.sd), rtol=1e-8)
        np.testing.assert_allclose(np.asarray(b.mode[i]), np.asarray(one.mode), rtol=1e-10, atol=1e-12)


def test_laplace_batch_errors():
    y = np.stack([simulate(preset="adis16405-random", sensor="mag", seed=s).mag for s in range(2)])
    with pytest.raises(ValueError, match=r"\(n, m, 3\)"):
        laplace_batch(y[0], 481.25)
    bad = y.copy()
    bad[1, 3, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        laplace_batch(bad, 481.25)
    with pytest.raises(InputError, match="positive"):
        laplace_batch(y, np.array([481.25, -1.0]))
    with pytest.raises(InputError, match="at least 12"):
        laplace_batch(y[:, :11], 481.25)


# --- the sampler --------------------------------------------------------------------------------

def test_mcmc_sd_agree_with_laplace_on_well_conditioned_data(acc_good):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no short-chain, acceptance or Laplace warnings
        # (21 random attitudes need not meet the paper's 3-per-quadrant rule: not this test's point)
        warnings.filterwarnings("ignore", message="weak coverage", category=RuntimeWarning)
        # τ of log σ is ≈ 65 steps with the DE move, so 50 τ needs > 3250 steps: 4000 leaves room
        # for the estimate's own scatter (at 3000 the warning came and went with 1e-11 changes
        # of the start).
        post = posterior(acc_good.acc, 1000.0, walkers=32, steps=4000, seed=0, sensor="acc", units="mg",
                         progress=False)
    s = post.summary
    for k in PARAM_KEYS:
        assert s["params"][k]["sd"] == pytest.approx(s["laplace_sd"][k], rel=0.10), k
    assert 0.1 < s["acceptance_fraction"] < 0.9
    assert s["steps"] >= 50 * max(s["autocorr_time"].values())
    assert s["n_effective"] > 1000
    assert post.samples.shape[1] == 10 and post.chain.shape == (4000, 32, 10)
    # the truth is inside the 95 % intervals of this unit's nine parameters (seeded)
    truth = model.to_dict(acc_good.truth["acc"])
    inside = [s["params"][k]["q025"] <= truth[k] <= s["params"][k]["q975"] for k in PARAM_KEYS]
    assert sum(inside) >= 8
    # the noise sd posterior covers the position noise sd
    assert s["noise_sd"]["q025"] < position_sd(acc_good, "acc") < s["noise_sd"]["q975"]


def test_mcmc_is_reproducible_and_writes_hdf5(mag, tmp_path):
    kw = dict(walkers=20, steps=60, seed=3, warn=False, progress=False)
    a = posterior(mag.mag, 481.25, **kw)
    b = posterior(mag.mag, 481.25, backend=tmp_path / "chain.h5", **kw)
    np.testing.assert_array_equal(a.chain, b.chain)
    c = posterior(mag.mag, 481.25, **{**kw, "seed": 4})
    assert not np.array_equal(a.chain, c.chain)
    import emcee

    stored = emcee.backends.HDFBackend(str(tmp_path / "chain.h5"), name="jaxcal", read_only=True)
    np.testing.assert_array_equal(stored.get_chain(), a.chain)


def test_short_chain_warns_with_the_numbers(mag):
    with pytest.warns(RuntimeWarning, match=r"only [0-9.]+ autocorrelation times .* run at least \d+ steps"):
        posterior(mag.mag, 481.25, walkers=20, steps=100, seed=0, progress=False)


def test_fixed_noise_has_nine_dimensions(mag):
    sd = position_sd(mag, "mag")
    post = posterior(mag.mag, 481.25, noise_sd=sd, walkers=18, steps=50, seed=0, warn=False, progress=False)
    assert post.chain.shape[-1] == 9
    assert post.summary["noise_sd"] == {"mean": sd, "sd": 0.0, "q025": sd, "q500": sd, "q975": sd}
    assert np.all(post.samples[:, 9] == sd)


def test_errors(mag):
    with pytest.raises(ValueError, match="too few.*at least 2 · ndim = 20"):
        posterior(mag.mag, 481.25, walkers=19)
    with pytest.raises(ValueError, match="at least 2 · ndim = 18"):
        posterior(mag.mag, 481.25, walkers=17, noise_sd=0.1)
    bad = mag.mag.copy()
    bad[4, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        posterior(bad, 481.25)
    with pytest.raises(InputError, match="positive"):
        posterior(mag.mag, 0.0)
    with pytest.raises(InputError, match="positive"):
        posterior(mag.mag, -481.25, method="laplace")
    with pytest.raises(InputError, match="at least 12 positions"):
        posterior(mag.mag[:11], 481.25, method="laplace")
    with pytest.raises(ValueError, match="noise_sd must be a positive"):
        posterior(mag.mag, 481.25, noise_sd=-1.0)
    with pytest.raises(ValueError, match="unknown method"):
        posterior(mag.mag, 481.25, method="nuts")
    with pytest.raises(ValueError, match="sensor"):
        posterior(mag.mag, 481.25, prior="datasheet", method="laplace")


def test_laplace_method_summary(mag):
    post = posterior(mag.mag, 481.25, method="laplace", sensor="mag", units="mG", seed=2)
    s = post.summary
    assert list(s) == CONTRACT_KEYS + CHECK_KEYS
    assert all(s[k] is None for k in SAMPLER_FIELDS)
    assert s["method"] == "laplace" and s["sensor"] == "mag"
    for k in PARAM_KEYS:
        assert set(s["params"][k]) == STAT_KEYS
        assert s["params"][k]["sd"] == s["laplace_sd"][k]
    # the Laplace draws reproduce the approximation
    assert post.samples.shape == (4000, 10)
    for i, k in enumerate(PARAM_KEYS):
        assert np.std(post.samples[:, i]) == pytest.approx(s["params"][k]["sd"], rel=0.08)
    assert np.median(post.samples[:, 9]) == pytest.approx(s["noise_sd"]["q500"], rel=0.05)


def test_datasheet_and_overridden_priors(acc_good):
    """The data-sheet tolerances are wider than what 21 positions determine: they narrow the
    posterior a little; a tight Gaussian override pins its parameter."""
    flat = posterior(acc_good.acc, 1000.0, method="laplace")
    ds = posterior(acc_good.acc, 1000.0, method="laplace", prior="datasheet", sensor="acc")
    for k in PARAM_KEYS:
        ratio = ds.summary["params"][k]["sd"] / flat.summary["params"][k]["sd"]
        assert 0.85 < ratio < 1.02, (k, ratio)  # (σ̂ grows a little where the prior moves the mode)
    pinned = posterior(acc_good.acc, 1000.0, method="laplace",
                       prior=Prior.flat(1000.0).replace(gaussian={"b_x": (5.0, 1e-3)}))
    assert pinned.summary["params"]["b_x"]["mean"] == pytest.approx(5.0, abs=1e-2)
    assert pinned.summary["params"]["b_x"]["sd"] < 1.2e-3


# --- heading uncertainty ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sweep():
    """Both sensors of one unit: calibration sessions and a heading sweep of the same unit."""
    cal = simulate(preset="adis16405-random", sensor="both", protocol="random", positions=M_GOOD, seed=21)
    sw = simulate(preset="adis16405-random", sensor="both", protocol="heading-sweep", seed=21)
    a = posterior(cal.acc, 1000.0, method="laplace", sensor="acc", units="mg", seed=0)
    m = posterior(cal.mag, 481.25, method="laplace", sensor="mag", units="mG", seed=1)
    return sw, a, m


def _means(post):
    return {k: post.summary["params"][k]["mean"] for k in PARAM_KEYS}


def test_heading_uncertainty_point_mass_is_the_heading(sweep):
    """Posterior samples that are all one SEM give that SEM's heading, with sd 0."""
    sw, a, m = sweep
    va = np.tile([_means(a)[k] for k in PARAM_KEYS], (5, 1))
    vm = np.tile([_means(m)[k] for k in PARAM_KEYS], (5, 1))
    out = heading_uncertainty(sw.acc, sw.mag, va, vm, declination_deg=3.0)
    acc_c = np.asarray(model.apply(model.from_dict(_means(a)), sw.acc))
    mag_c = np.asarray(model.apply(model.from_dict(_means(m)), sw.mag))
    _, _, psi = jaxcal.attitude(acc_c, mag_c, declination_deg=3.0)
    np.testing.assert_allclose(out["heading_sd_deg"], 0.0, atol=1e-9)
    for q in ("heading_q025_deg", "heading_q975_deg"):
        np.testing.assert_allclose(np.mod(out[q] - psi + 180, 360) - 180, 0.0, atol=1e-9)


def test_heading_uncertainty_from_posteriors(sweep):
    sw, a, m = sweep
    out = heading_uncertainty(sw.acc, sw.mag, a, m, declination_deg=sw.field.declination_deg)
    sd = out["heading_sd_deg"]
    assert sd.shape == (64,) and np.all(np.isfinite(sd)) and np.all(sd > 0) and np.all(sd < 1.0)
    lo, hi = out["heading_q025_deg"], out["heading_q975_deg"]
    assert np.all((lo >= 0) & (lo < 360) & (hi >= 0) & (hi < 360))
    width = np.mod(hi - lo, 360)
    np.testing.assert_allclose(width / sd, 2 * 1.96, rtol=0.25)  # ≈ Gaussian, not wrapped around
    # the same numbers from the samples arrays (draws are paired with the same seed)
    again = heading_uncertainty(sw.acc, sw.mag, a.samples, m.samples, declination_deg=sw.field.declination_deg)
    np.testing.assert_array_equal(again["heading_sd_deg"], sd)
    # a row with no reading (NaN, as `jaxcal heading --drop-invalid` leaves it) stays NaN
    acc = sw.acc.copy()
    acc[2] = np.nan
    gap = heading_uncertainty(acc, sw.mag, a, m, declination_deg=sw.field.declination_deg)
    assert all(np.isnan(gap[c][2]) for c in gap)
    np.testing.assert_array_equal(np.delete(gap["heading_sd_deg"], 2), np.delete(sd, 2))


def test_heading_interval_across_north(sweep):
    """A row whose heading is north: the interval straddles 0 (q025 > q975), the sd stays small."""
    sw, a, m = sweep
    acc_c = np.asarray(model.apply(model.from_dict(_means(a)), sw.acc))
    mag_c = np.asarray(model.apply(model.from_dict(_means(m)), sw.mag))
    _, _, psi = jaxcal.attitude(acc_c, mag_c)
    row = 5
    out = heading_uncertainty(sw.acc, sw.mag, a, m, declination_deg=-psi[row])
    assert 0 < out["heading_sd_deg"][row] < 1.0
    assert out["heading_q025_deg"][row] > 359.0 and out["heading_q975_deg"][row] < 1.0


def test_heading_samples_errors(sweep):
    sw, a, m = sweep
    with pytest.raises(ValueError, match="paper convention"):
        heading_uncertainty(sw.acc, sw.mag, a, m, convention="paper", axes="+X+Y+Z")
    with pytest.raises(ValueError, match=r"\(S, 9\+\)"):
        heading_uncertainty(sw.acc, sw.mag, np.zeros((3, 4)), m)


# --- command lines ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def session_csv(tmp_path_factory):
    from jaxcal.files.io import write_csv

    d = tmp_path_factory.mktemp("post")
    sim = simulate(preset="adis16405-random", sensor="both", protocol="random", positions=M_GOOD, seed=5)
    path = d / "both.csv"
    write_csv(path, sim.columns())
    return path


def test_cli_laplace_round_trip(run_cli, session_csv, tmp_path):
    out, npz = tmp_path / "acc.json", tmp_path / "acc.npz"
    code, stdout, err = run_cli("posterior", session_csv, "--sensor", "acc", "--reference", "1000",
                                "--method", "laplace", "--json", out, "--samples", npz)
    assert code == 0, err
    rec = json.loads(out.read_text())
    assert list(rec) == CONTRACT_KEYS + CHECK_KEYS
    assert rec["format"] == "jaxcal.posterior" and rec["version"] == 1
    assert rec["sensor"] == "acc" and rec["units"] == "mg" and rec["reference"] == 1000.0 and rec["method"] == "laplace"
    assert list(rec["params"]) == list(PARAM_KEYS) and list(rec["laplace_sd"]) == list(PARAM_KEYS)
    assert all(set(v) == STAT_KEYS for v in rec["params"].values()) and set(rec["noise_sd"]) == STAT_KEYS
    assert all(rec[k] is None for k in SAMPLER_FIELDS)
    z = load_samples(npz, "acc")
    assert z["keys"] == SAMPLE_KEYS and z["samples"].shape[1] == 10 and z["method"] == "laplace"
    assert "alpha_yx_deg" in stdout


def test_cli_mcmc_round_trip(run_cli, session_csv, tmp_path):
    out, npz, png = tmp_path / "mag.json", tmp_path / "mag.npz", tmp_path / "corner.png"
    code, stdout, err = run_cli("posterior", session_csv, "--sensor", "mag", "--reference", "481.25",
                                "--walkers", "24", "--steps", "400", "--seed", "7", "--json", out,
                                "--samples", npz, "--plot", png)
    assert code == 0, err
    assert "autocorrelation times" in err  # 400 steps is short: the warning says so
    rec = json.loads(out.read_text())
    assert list(rec) == CONTRACT_KEYS + CHECK_KEYS
    assert rec["method"] == "mcmc" and rec["walkers"] == 24 and rec["steps"] == 400 and rec["seed"] == 7
    assert 0 < rec["acceptance_fraction"] < 1 and isinstance(rec["n_effective"], int)
    assert list(rec["autocorr_time"]) == list(PARAM_KEYS) + ["noise_sd"]  # τ of every sampled quantity
    assert all(set(v) == STAT_KEYS for v in rec["params"].values())
    z = load_samples(npz, "mag")
    assert z["samples"].shape[1] == 10 and z["sensor"] == "mag" and z["units"] == "mG"
    assert np.mean(z["samples"][:, 3]) == pytest.approx(rec["params"]["sf_x"]["mean"])
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_cli_errors(run_cli, session_csv, tmp_path, write_text):
    out = tmp_path / "x.json"
    code, _, err = run_cli("posterior", session_csv, "--sensor", "mag", "--reference", "481.25",
                           "--walkers", "8", "--json", out)
    assert code == 2 and "walkers" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("posterior", session_csv, "--sensor", "mag", "--reference", "-1", "--json", out)
    assert code == 2 and "positive" in err
    code, _, err = run_cli("posterior", session_csv, "--sensor", "mag", "--reference", "abc", "--json", out)
    assert code == 2 and "not a number" in err
    lines = ["x,y,z"] + [f"{i},1,2" for i in range(11)] + ["nan,1,2"]
    code, _, err = run_cli("posterior", write_text("nan.csv", "\n".join(lines) + "\n"), "--sensor", "mag",
                           "--reference", "2", "--json", out)
    assert code == 2 and "NaN" in err
    assert not out.exists()


def test_cli_heading_columns(run_cli, tmp_path):
    """`jaxcal heading --acc-posterior --mag-posterior` adds the three uncertainty columns."""
    from jaxcal.files.io import write_csv

    sim = simulate(preset="adis16405-random", sensor="both", protocol="random", positions=M_GOOD, seed=31)
    write_csv(tmp_path / "cal.csv", sim.columns())
    for s, ref in (("acc", "1000"), ("mag", "481.25")):
        code, _, err = run_cli("calibrate", tmp_path / "cal.csv", "--sensor", s, "--reference", ref,
                               "--json", tmp_path / f"{s}.json")
        assert code == 0, err
        code, _, err = run_cli("posterior", tmp_path / "cal.csv", "--sensor", s, "--reference", ref,
                               "--method", "laplace", "--json", tmp_path / f"{s}_post.json",
                               "--samples", tmp_path / f"{s}.npz")
        assert code == 0, err
    sw = simulate(preset="adis16405-random", sensor="both", protocol="heading-sweep", seed=31)
    write_csv(tmp_path / "sweep.csv", sw.columns())
    base = ["heading", tmp_path / "sweep.csv", "--acc-cal", tmp_path / "acc.json", "--mag-cal", tmp_path / "mag.json",
            "--declination", "3"]
    code, out, err = run_cli(*base, "--acc-posterior", tmp_path / "acc.npz", "--mag-posterior", tmp_path / "mag.npz")
    assert code == 0, err
    header, *rows = out.strip().splitlines()
    names = header.split(",")
    for c in ("heading_deg", "heading_sd_deg", "heading_q025_deg", "heading_q975_deg"):
        assert c in names
    table = np.array([[float(v) for v in r.split(",")] for r in rows])
    sd = table[:, names.index("heading_sd_deg")]
    assert len(rows) == 64 and np.all((sd > 0) & (sd < 1.0))
    # the columns are those of heading_uncertainty on the raw readings
    a, m = load_samples(tmp_path / "acc.npz")["samples"], load_samples(tmp_path / "mag.npz")["samples"]
    np.testing.assert_allclose(sd, heading_uncertainty(sw.acc, sw.mag, a, m, declination_deg=3.0)["heading_sd_deg"],
                               rtol=1e-9)
    # without the options the output is unchanged; with one only, or swapped, a clear error
    code, out, _ = run_cli(*base)
    assert code == 0 and "heading_sd_deg" not in out
    code, _, err = run_cli(*base, "--acc-posterior", tmp_path / "acc.npz")
    assert code == 2 and "both" in err
    code, _, err = run_cli(*base, "--acc-posterior", tmp_path / "mag.npz", "--mag-posterior", tmp_path / "acc.npz")
    assert code == 2 and "sensor" in err


# --- coverage (statistical) -------------------------------------------------------------------

def _units(sensor, seeds):
    sims = [simulate(preset="adis16405-random", sensor=sensor, seed=int(s)) for s in seeds]
    y = np.stack([getattr(s, sensor) for s in sims])
    truth = np.stack([np.asarray(model.to_vector(s.truth[sensor])) for s in sims])
    return sims, y, truth


def _covered(lo, hi, truth):
    return (np.asarray(lo) <= truth) & (truth <= np.asarray(hi))


@pytest.mark.slow
def test_coverage_of_95_percent_intervals():
    """Simulated ADIS16405 units drawn from the data-sheet tolerances (paper protocol: 21 mag /
    36 acc positions, each the mean of 100 samples): the 95 % intervals contain the true
    parameter 93–97 % of the time, pooled over the nine parameters. Laplace for 600 unit fits
    (noise estimated; and noise fixed at the true position sd, per-sample sd / √100), emcee
    for 16 of the units (4000 steps: the chain must be 50 τ of every sampled quantity)."""
    hits, laps, data = {}, {}, {}
    # Laplace, noise estimated (Student t): 200 mag + 200 acc units
    for sensor, ref, seeds in (("mag", 481.25, range(1000, 1200)), ("acc", 1000.0, range(2000, 2200))):
        sims, y, truth = _units(sensor, seeds)
        lap = laplace_batch(y, ref)
        assert bool(np.all(lap.ok))
        # issue 18: good sessions are answered, and flagged rarely (each check's alpha is 1e-3)
        assert np.mean(np.asarray(lap.flagged)) <= 0.02, [f for f in lap.flags if f]
        hits[f"laplace {sensor}"] = _covered(lap.q025, lap.q975, truth)
        laps[sensor], data[sensor] = lap, (seeds, y, truth, ref)
        # the noise sd's interval (σ² ~ ν σ̂² / χ²_ν) covers the position sd too
        from jaxcal.apps.posterior import _noise_marginal

        true_sd = position_sd(sims[0], sensor)
        q = [_noise_marginal(float(s), float(lap.dof)) for s in np.asarray(lap.noise_sd)[:60]]
        cov_noise = np.mean([float(a[2]) <= true_sd <= float(a[4]) for a in q])
        assert 0.86 <= cov_noise <= 1.0, (sensor, cov_noise)
    # Laplace, noise fixed at the position sd (Normal): 200 further mag units
    sims, y, truth = _units("mag", range(3000, 3200))
    lap = laplace_batch(y, 481.25, noise_sd=position_sd(sims[0], "mag"))
    assert bool(np.all(lap.ok))
    hits["laplace mag fixed"] = _covered(lap.q025, lap.q975, truth)
    # emcee on a subset: the first 8 mag and 8 acc units above
    to_model = np.r_[[math.pi / 180] * 3, [1.0] * 6]
    mc = []
    for sensor in ("mag", "acc"):
        seeds, y, truth, ref = data[sensor]
        lap = laps[sensor]
        for i in range(8):
            # 4000 steps: τ of the noise sd (≈ 55–65 steps, counted since issue 18) needs 50 τ
            post = posterior(y[i], ref, walkers=32, steps=4000, seed=int(seeds[i]), warn=False, progress=False)
            s = post.summary
            lo = np.array([s["params"][k]["q025"] for k in PARAM_KEYS]) * to_model
            hi = np.array([s["params"][k]["q975"] for k in PARAM_KEYS]) * to_model
            mc.append(_covered(lo, hi, truth[i]))
            # unit by unit the MCMC interval is the Laplace one, to MCMC error
            width = np.asarray(lap.q975[i] - lap.q025[i])
            assert np.all(np.abs(lo - np.asarray(lap.q025[i])) < 0.15 * width), (sensor, i)
            assert np.all(np.abs(hi - np.asarray(lap.q975[i])) < 0.15 * width), (sensor, i)
            assert s["steps"] >= 50 * max(s["autocorr_time"].values())
    hits["mcmc"] = np.array(mc)
    rates = {k: float(np.mean(v)) for k, v in hits.items()}
    pooled = float(np.mean(np.concatenate([v.ravel() for v in hits.values()])))
    print("coverage of 95 % intervals:", {k: f"{100 * v:.1f} %" for k, v in rates.items()},
          f"pooled {100 * pooled:.2f} % over {sum(v.size for v in hits.values())} intervals")
    assert 0.93 <= pooled <= 0.97
    for k, v in rates.items():
        lo = 0.88 if k == "mcmc" else 0.92  # smaller sets: wider bands (binomial ~3.5 sd)
        assert lo <= v <= 0.985, (k, v)
