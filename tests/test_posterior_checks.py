"""Uncertainty that stays honest where the fit is hard (issue 18): the Laplace approximation and
the sampler only at a converged mode of the posterior's density, refusals that name the
cause, and the goodness-of-fit flags (chi2, outliers, the noise against the data sheet, the
approximation's own check). The statistical test (marked slow: `-m slow`) measures the refusals
and flags over 200 simulated units per hard case; the rest are quick.

The data shapes are those of `test_posterior.py` (21 positions; 36 and 200 units in the
statistical test), so that the compiled programs are shared within one session."""

from __future__ import annotations

import functools
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal.apps.posterior import SAMPLE_KEYS, Prior, laplace, laplace_batch, posterior
from jaxcal.core import model
from jaxcal.core.model import PARAM_KEYS
from jaxcal.errors import InputError
from jaxcal.sim.simulator import simulate

K = 100  # samples per position: a position mean has sd noise_sd / sqrt(K)
M_GOOD = 21


def position_sd(sim, sensor):
    return sim.noise_sd[sensor] / math.sqrt(sim.samples)


@pytest.fixture(scope="module")
def mag():
    return simulate(preset="adis16405-random", sensor="mag", seed=11)


def _cap_acc(seed, m=M_GOOD, deg=40.0):
    """m accelerometer positions whose gravity direction lies within `deg` of the sensor's +z."""
    from jaxcal.sim.simulator import _random_rotations

    rng = np.random.default_rng(seed)
    rot = []
    while len(rot) < m:
        C = _random_rotations(rng, 64)
        up = np.einsum("nji,j->ni", C, np.array([0.0, 0.0, -1.0]))
        rot.extend(C[up[:, 2] >= math.cos(math.radians(deg))])
    return simulate(preset="adis16405-random", sensor="acc", rotations=np.array(rot[:m]), seed=seed)


@pytest.fixture(scope="module")
def cap():
    """A 40° cap of 21 accelerometer positions: eq. 7's optimum runs away (b_z ≈ −5 g) and the
    posterior's density rises up to the flat prior's bounds."""
    return _cap_acc(102)


@pytest.fixture(scope="module")
def displaced(mag):
    """The magnetometer session with position 7 displaced radially by 20 position sd."""
    y = mag.mag.copy()
    b = np.asarray(mag.truth["mag"].bias)
    d = y[7] - b
    y[7] += 20 * position_sd(mag, "mag") * d / np.linalg.norm(d)
    return y


def _least_squares(y, reference):
    """The LM least-squares point, unrefused: `calibrate` now refuses a cap (issue 14's
    identifiability check); the posterior's own refusal of it is what these tests check."""
    from jaxcal.apps.calibration import fit_checked
    from jaxcal.core.engines import LM

    return fit_checked(np.asarray(y, dtype=float), float(reference), LM(), warn=False, refuse=False)


def test_cap_is_refused_with_the_cause(cap):
    cal = _least_squares(cap.acc, 1000.0)
    v = np.asarray(model.to_vector(cal.params))
    with pytest.warns(RuntimeWarning, match="no converged mode"):
        lap = laplace(cap.acc, 1000.0, v)
    assert not bool(lap.ok) and lap.reason.startswith("no converged mode of the posterior")
    assert "prior bound" in lap.reason and "do not determine b_z" in lap.reason
    # the batch flags the same unit, with the same words (one code path: laplace is the batch at n = 1)
    b = laplace_batch(cap.acc[None], 1000.0, vectors=v[None])
    assert not bool(b.ok[0]) and b.reason[0] == lap.reason
    np.testing.assert_array_equal(np.asarray(b.mode[0]), np.asarray(lap.mode))
    for method in ("laplace", "mcmc"):
        with pytest.raises(InputError, match="no converged mode.*b_z"):
            posterior(cap.acc, 1000.0, method=method, progress=False)


def test_cap_with_a_mode_is_flagged_not_gaussian():
    """Another cap whose posterior does have a mode inside the bounds: far from Gaussian, and
    flagged so (the approximation's own check at its interval ends)."""
    c = _cap_acc(100)
    with pytest.warns(RuntimeWarning, match="not Gaussian"):
        lap = laplace(c.acc, 1000.0, model.to_vector(_least_squares(c.acc, 1000.0).params))
    assert bool(lap.ok) and bool(lap.flagged)
    assert np.max(np.abs(np.log(np.asarray(lap.gauss_ratio)))) > 1.0
    b = laplace_batch(c.acc[None], 1000.0)
    assert bool(b.flagged[0]) and any(f.startswith("not Gaussian") for f in b.flags[0])


def test_cap_cli_exits_2(run_cli, cap, write_columns, tmp_path):
    path = write_columns("cap.csv", {"acc_x": cap.acc[:, 0], "acc_y": cap.acc[:, 1], "acc_z": cap.acc[:, 2]})
    code, _, err = run_cli("posterior", path, "--sensor", "acc", "--reference", "1000", "--method", "laplace",
                           "--json", tmp_path / "cap.json")
    assert code == 2 and "no converged mode" in err and "b_z" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "cap.json").exists()


def test_mode_is_found_from_a_poor_start(mag):
    """A start far from the optimum (scale factors 1.3, biases 60 mG off) converges to the
    same mode as the least-squares start, to the search's tolerance."""
    from jaxcal.apps.posterior.mode import MODE_TOL

    good = np.asarray(model.to_vector(jaxcal.calibrate(mag.mag, 481.25, warn=False).params))
    poor = good.copy()
    poor[3:6] *= 1.3
    poor[6:9] += 60.0
    a = laplace(mag.mag, 481.25, good)
    b = laplace(mag.mag, 481.25, poor)
    assert bool(a.ok) and bool(b.ok) and b.reason == "" and float(b.newton_sd) <= MODE_TOL
    assert np.all(np.abs(np.asarray(b.mode) - np.asarray(a.mode)) < 0.01 * np.asarray(a.sd))
    # the mode search alone, from the poor start only, gets there too
    from jaxcal.apps.posterior.mode import _pieces, search
    from jaxcal.core import problem as pb

    pieces = functools.partial(_pieces, y=jnp.asarray(mag.mag), reference=481.25, prior=Prior.flat(481.25),
                               noise_sd=jnp.nan, fixed=False)
    u, _, step, k, _, _ = search(pb.normalise(jnp.asarray(poor), 481.25), pieces, 21)
    assert float(step) <= MODE_TOL and int(k) > 3
    assert np.all(np.abs(np.asarray(pb.denormalise(u, 481.25)) - np.asarray(a.mode)) < 0.01 * np.asarray(a.sd))


def test_good_session_is_not_flagged(mag):
    lap = laplace(mag.mag, 481.25, model.to_vector(jaxcal.calibrate(mag.mag, 481.25, warn=False).params),
                  sensor="mag", samples_per_position=K)
    assert bool(lap.ok) and lap.flags == () and not bool(lap.flagged)
    assert float(lap.fit.outlier_p) > 0.01 and lap.noise_datasheet == pytest.approx(0.125)


def test_chi2_misfit_is_flagged_with_the_given_noise(mag, displaced):
    sd = position_sd(mag, "mag")
    v = model.to_vector(jaxcal.calibrate(displaced, 481.25, warn=False).params)
    with pytest.warns(RuntimeWarning, match=r"misfit: the residuals give chi2 = \d+\.\d on 12 dof .* \(p = "):
        lap = laplace(displaced, 481.25, v, noise_sd=sd)
    assert bool(lap.ok) and bool(lap.flagged)
    assert float(lap.fit.chi2) > 100 and float(lap.fit.chi2_p_high) < 1e-10
    # the same data without the displacement: not flagged
    clean = laplace(mag.mag, 481.25, v, noise_sd=sd, warn=False)
    assert not bool(clean.flagged) and 0.001 < float(clean.fit.chi2_p_high) < 0.999


def test_outlier_index_is_flagged(mag, displaced):
    v = model.to_vector(jaxcal.calibrate(displaced, 481.25, warn=False).params)
    for noise_sd in (position_sd(mag, "mag"), None):
        lap = laplace(displaced, 481.25, v, noise_sd=noise_sd, warn=False)
        assert int(lap.fit.outlier) == 7 and float(lap.fit.outlier_p) < 1e-3, noise_sd
        assert any(f.startswith("outlier: position(s) 7 (") for f in lap.flags), lap.flags
        others = np.delete(np.asarray(lap.fit.outlier_p_each), 7)
        assert np.all(others > 1e-3)
    # the posterior JSON carries it, and the API warns
    with pytest.warns(RuntimeWarning, match=r"outlier: position\(s\) 7"):
        post = posterior(displaced, 481.25, method="laplace", sensor="mag", units="mG")
    g = post.summary["goodness_of_fit"]
    assert g["outlier_index"] == 7 and g["outliers"] == [7] and g["noise"] == "estimated"
    assert any("outlier" in f for f in post.summary["flags"])


def test_noise_against_the_datasheet(mag, displaced):
    v = model.to_vector(jaxcal.calibrate(displaced, 481.25, warn=False).params)
    # K known: the outlier inflates the estimate ≈ 4 × the data sheet's 1.25 / √100 mG
    lap = laplace(displaced, 481.25, v, sensor="mag", samples_per_position=K, warn=False)
    noise = [f for f in lap.flags if f.startswith("noise sd estimate")]
    assert len(noise) == 1 and "for a mean of 100 samples, 0.125 mG" in noise[0]
    assert float(lap.noise_sd) / 0.125 > 3
    # K unknown: only an estimate above one sample's noise could be flagged; this one is not
    lap = laplace(displaced, 481.25, v, sensor="mag", warn=False)
    assert not any(f.startswith("noise sd estimate") for f in lap.flags)
    # a clean session said to be single samples: the estimate is far below the data sheet's
    good = model.to_vector(jaxcal.calibrate(mag.mag, 481.25, warn=False).params)
    lap = laplace(mag.mag, 481.25, good, sensor="mag", samples_per_position=1, warn=False)
    assert any("is only 0.09 x the data sheet's mag noise for a mean of 1 samples" in f for f in lap.flags), lap.flags
    with pytest.raises(ValueError, match="samples_per_position"):
        posterior(mag.mag, 481.25, method="laplace", samples_per_position=0)


def test_start_outside_the_prior_names_the_parameter(cap):
    from jaxcal.apps.posterior import run_sampler

    v = np.array(model.to_vector(_least_squares(cap.acc, 1000.0).params))
    v[5] = 0.153  # sf_z below the flat prior's 0.2
    lap = laplace(cap.acc, 1000.0, v, warn=False)
    assert not bool(lap.ok)
    assert "the least-squares start has sf_z = 0.153, outside the prior's [0.2, 5]" in lap.reason
    good = laplace(cap.acc, 1000.0, v, prior=Prior.datasheet("acc", 1000.0), warn=False)
    with pytest.raises(InputError, match=r"sampler's start has sf_z = 0.153, outside the prior's \[0.2, 5\]"):
        run_sampler(cap.acc, 1000.0, v, good, prior=Prior.flat(1000.0), walkers=20, steps=10)


def test_cap_with_the_datasheet_prior_has_a_mode(cap):
    """The data-sheet prior makes the cap's posterior proper: the mode converges, near the truth."""
    v = model.to_vector(_least_squares(cap.acc, 1000.0).params)
    lap = laplace(cap.acc, 1000.0, v, prior=Prior.datasheet("acc", 1000.0), warn=False)
    assert bool(lap.ok), lap.reason
    truth = np.asarray(model.to_vector(cap.truth["acc"]))
    assert np.all(np.abs(np.asarray(lap.mode) - truth) < 4 * np.asarray(lap.sd))


def test_tau_includes_the_noise_sd(mag):
    post = posterior(mag.mag, 481.25, walkers=20, steps=60, seed=3, warn=False, progress=False)
    tau = post.summary["autocorr_time"]
    assert list(tau) == list(SAMPLE_KEYS) and tau["noise_sd"] > 0
    assert post.summary["n_effective"] == int(20 * (60 - post.burn_in) / max(tau.values()))
    fixed = posterior(mag.mag, 481.25, noise_sd=0.125, walkers=18, steps=50, seed=0, warn=False, progress=False)
    assert list(fixed.summary["autocorr_time"]) == list(PARAM_KEYS)
    assert post.summary["mode"]["converged"] and post.summary["mode"]["start"] in ("least-squares", "sphere")


def test_cli_flags_on_stderr(run_cli, mag, displaced, write_columns, tmp_path):
    cols = {"mag_x": displaced[:, 0], "mag_y": displaced[:, 1], "mag_z": displaced[:, 2]}
    path = write_columns("out.csv", cols)
    out = tmp_path / "p.json"
    code, _, err = run_cli("posterior", path, "--sensor", "mag", "--reference", "481.25", "--method", "laplace",
                           "--samples-per-position", "100", "--json", out)
    assert code == 0, err
    assert "jaxcal posterior: flag: outlier: position(s) 7" in err
    assert "jaxcal posterior: flag: noise sd estimate" in err
    rec = json.loads(out.read_text())
    assert rec["goodness_of_fit"]["outliers"] == [7] and rec["goodness_of_fit"]["samples_per_position"] == 100
    assert len(rec["flags"]) == 2
    code, _, err = run_cli("posterior", path, "--sensor", "mag", "--reference", "481.25", "--method", "laplace",
                           "--noise-sd", str(position_sd(mag, "mag")), "--json", out)
    assert code == 0 and "flag: misfit" in err


@pytest.mark.slow
def test_hard_cases_are_refused_or_flagged():
    """Issue 18's hard cases, 200 units each (the shapes of the coverage test above, so no new
    compilation): 36 accelerometer positions on a 40° cap, or with pitch and roll within
    ±40°, are refused or flagged on ≥ 99 % of the units; one magnetometer position displaced
    radially by 20 position sd is flagged on every unit, with the noise estimated and
    given, and the flagged outlier is the displaced position on ≥ 95 %."""
    from jaxcal.sim.simulator import rotation

    n = 200
    said = {}
    caps = [_cap_acc(4000 + i, m=36) for i in range(n)]
    rng = np.random.default_rng(5)
    tilts = [simulate(preset="adis16405-random", sensor="acc", seed=5000 + i,
                      rotations=rotation(rng.uniform(0, 360, 36), rng.uniform(-40, 40, 36), rng.uniform(-40, 40, 36)))
             for i in range(n)]
    for name, sims in (("cap", caps), ("tilt", tilts)):
        lap = laplace_batch(np.stack([s.acc for s in sims]), 1000.0)
        said[name] = np.mean(~np.asarray(lap.ok) | np.asarray(lap.flagged))
    sims = [simulate(preset="adis16405-random", sensor="mag", seed=s) for s in range(6000, 6000 + n)]
    y = np.stack([s.mag for s in sims])
    truth = np.stack([np.asarray(model.to_vector(s.truth["mag"])) for s in sims])
    idx = rng.integers(21, size=n)
    for i in range(n):
        d = y[i, idx[i]] - truth[i, 6:9]
        y[i, idx[i]] += 20 * position_sd(sims[0], "mag") * d / np.linalg.norm(d)
    for name, sd in (("outlier", None), ("outlier, noise given", position_sd(sims[0], "mag"))):
        lap = laplace_batch(y, 481.25, noise_sd=sd)
        said[name] = np.mean(~np.asarray(lap.ok) | np.asarray(lap.flagged))
        found = np.asarray(lap.fit.outlier) == idx
        assert np.mean(found & (np.asarray(lap.fit.outlier_p) < 1e-3)) >= 0.95, name
    print("refused or flagged:", {k: f"{100 * v:.1f} %" for k, v in said.items()})
    for k, v in said.items():
        assert v >= 0.99, (k, v)


def test_cli_posterior_infers_the_sensor_and_takes_no_progress(run_cli, tmp_path):
    """As calibrate does, posterior takes the one sensor of a file without --sensor; and
    --no-progress (or a redirected stderr) never draws a bar (issue 19)."""
    from jaxcal.sim.demo import data_file

    code, out, err = run_cli("posterior", data_file("adis16405_mag.csv"), "--reference", "481.25", "--method",
                             "laplace", "--json", tmp_path / "p.json", "--no-progress")
    assert code == 0, err
    assert "sensor mag" in out and "\r" not in err


def test_cli_posterior_bar_only_on_a_terminal_and_never_with_no_progress(run_cli, tmp_path, monkeypatch):
    """An MCMC run long enough for a bar (the threshold set to 0 s): none into a captured
    (redirected) stderr, none on a terminal with --no-progress, one when asked for — so the
    check can see a bar (tqdm's carriage returns, the 20 KB of a redirected log in issue 19)."""
    import sys

    from jaxcal.apps.posterior import sampler
    from jaxcal.sim.demo import data_file

    monkeypatch.setattr(sampler, "PROGRESS_AFTER_S", 0.0)
    args = ("posterior", data_file("adis16405_mag.csv"), "--reference", "481.25", "--walkers", 20, "--steps", 30,
            "--json", tmp_path / "p.json")
    code, _, err = run_cli(*args)
    assert code == 0 and "\r" not in err, err
    code, _, err = run_cli(*args, "--progress")
    assert code == 0 and "\r" in err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    code, _, err = run_cli(*args, "--no-progress")
    assert code == 0 and "\r" not in err


def test_progress_bars_only_on_a_terminal(monkeypatch):
    import sys

    from jaxcal.apps.posterior import sampler

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    assert sampler._want_progress(None, 1e6) is False  # a long run into a log: no bar
    assert sampler._want_progress(False, 1e6) is False
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert sampler._want_progress(None, 0.1) is False  # a short run: no bar
