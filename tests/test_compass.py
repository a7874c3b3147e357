"""The compass as one system (issue 15): the model, the joint fit against the simulator's
truth, mounting and run detection, refusals, the JSON and the command line."""

import json
import math
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcal.apps import compass_report, compass_setup
from jaxcal.apps.compass import compass_attitude, fit_compass
from jaxcal.core import compass as cm
from jaxcal.core import compass_problem as cp
from jaxcal.core import model
from jaxcal.core.engines import solve
from jaxcal.errors import InputError
from jaxcal.files.compass_json import compass_from_record, load_compass, save_compass
from jaxcal.sim import simulator

TRIAD_DEG = [0.3, -0.2, 0.3]  # rotation vector of the magnetometer triad (0.47°)
BODY_DEG = [0.0, 1.0, -1.1]  # body misalignment, about the observable axes (1.5°)
NOISE = {"acc": 0.9, "mag": 0.125}  # per-axis sd of a 100-sample mean (data sheet / 10)


def wrap180(deg):
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def simulate(protocol="compass", seed=3, **kw):
    kw.setdefault("triad_rotation_vector_deg", TRIAD_DEG)
    kw.setdefault("body_rotation_deg", BODY_DEG)
    return simulator.simulate(sensor="both", protocol=protocol, seed=seed, **kw)


def truth_of(sim, offset_deg=0.0):
    """The simulator's unit as a `Compass` (acc axes = body axes, mag axes = acc axes)."""
    omega = Rotation.from_matrix(sim.triad_rotation.T).as_rotvec()  # R(ω) = R_magᵀ
    beta = Rotation.from_matrix(sim.body_rotation).as_rotvec()
    return cm.Compass(sim.truth["acc"], sim.truth["mag"], mag_rotation=omega, body_rotation=beta,
                      dip=math.radians(sim.field.inclination_deg), field=sim.field.magnitude, gravity=1000.0,
                      heading_offset=math.radians(offset_deg))


def true_runs(sim, k):
    """(pitch, magnetic heading) of each run's forward axis, radians."""
    out = []
    for r in range(k):
        i = np.flatnonzero(sim.run == r)[0]
        out.append([math.radians(sim.pitch_deg[i]), math.radians(sim.yaw_deg[i] - sim.field.declination_deg)])
    return np.array(out)


def z_scores(fit, truth, runs):
    t = np.asarray(cp.pack(truth, jnp.asarray(runs), fit.layout))
    d = fit.theta - t
    names = fit.names
    for i, n in enumerate(names):
        if n.endswith(".heading") or n == "heading_offset":
            d[i] = math.remainder(d[i], 2 * math.pi)
    sd = np.sqrt(np.diag(fit.cov))
    return {n: x / s for n, x, s in zip(names, d, sd) if s > 0}  # sd 0: held (a fixed dip)


@pytest.fixture(scope="module")
def session():
    return simulate()


@pytest.fixture(scope="module")
def fit(session):
    return fit_compass(session.acc, session.mag, gravity=1000.0, field=session.field.magnitude, run=session.run,
                       noise_sd=NOISE)


@pytest.fixture(scope="module")
def grid_truth(session):
    truth = truth_of(session)
    acc, mag = cm.readings(truth, compass_report.grid_rotations())
    return np.asarray(acc), np.asarray(mag), np.asarray(cm.attitude(truth, acc, mag)[2])


# --- the model ---------------------------------------------------------------------------

def test_rotation_matrix_is_rodrigues_and_smooth_at_zero():
    rng = np.random.default_rng(1)
    for v in [rng.normal(size=3), 1e-6 * rng.normal(size=3), np.zeros(3)]:
        np.testing.assert_allclose(np.asarray(cm.rotation_matrix(jnp.asarray(v))),
                                   Rotation.from_rotvec(v).as_matrix(), atol=1e-14)
    import jax

    J = jax.jacfwd(cm.rotation_matrix)(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(J)))
    np.testing.assert_allclose(np.asarray(J[:, :, 2]), np.asarray(cm.skew(jnp.array([0.0, 0.0, 1.0]))), atol=1e-15)


def test_attitude_of_the_models_own_readings_is_the_attitude(session):
    truth = truth_of(session, offset_deg=2.0)
    yaw, pitch, roll = np.array([10.0, 200.0, 300.0]), np.array([5.0, -30.0, 60.0]), np.array([0.0, 45.0, -120.0])
    acc, mag = cm.readings(truth, cm.euler_rotation(yaw, pitch, roll))
    p, r, h = (np.asarray(x) for x in cm.attitude(truth, acc, mag))
    np.testing.assert_allclose(p, pitch, atol=1e-9)
    np.testing.assert_allclose(wrap180(r - roll), 0, atol=1e-9)
    np.testing.assert_allclose(wrap180(h - yaw - 2.0), 0, atol=1e-9)
    np.testing.assert_allclose(np.degrees(np.asarray(cm.dip_residuals(truth, acc, mag))), 0, atol=1e-9)


def test_heading_sensitivity_does_not_vanish_at_north():
    # A heading a rounding error below 0 folds to 0.0; its derivative must stay that of the
    # heading (the bug behind the batch's heading-sd grid differing from the single fit's at
    # grid points of heading 0: which side of 0 the rounding fell on differed between them).
    import jax

    from jaxcal.core import tilt

    for x in (-1e-15, 0.0, 1e-15, 359.999):
        assert float(jax.grad(tilt._wrap360)(x)) == 1.0
    assert float(tilt._wrap360(-1e-15)) == 0.0
    acc = jnp.array([0.0, 0.0, -1.0])
    head = lambda e: tilt.attitude_vector(acc, jnp.array([1.0, e, 0.5]))[2]
    assert float(jax.grad(head)(-1e-17)) == pytest.approx(float(jax.grad(head)(1e-17)))


def test_the_simulator_is_the_model(session):
    # The simulator's readings, corrected with the true compass, give the true attitude.
    truth = truth_of(session)
    clean = simulate(noise_sd={"acc": 0.0, "mag": 0.0}, samples=1)
    p, _, h = (np.asarray(x) for x in cm.attitude(truth, clean.acc, clean.mag, clean.field.declination_deg))
    np.testing.assert_allclose(p, clean.pitch_deg, atol=1e-9)
    np.testing.assert_allclose(wrap180(h - clean.yaw_deg), 0, atol=1e-9)


# --- the fit -------------------------------------------------------------------------------

def test_recovery_of_every_parameter_within_4_crb_sd(fit, session):
    assert fit.converged
    z = z_scores(fit, truth_of(session), true_runs(session, 2))
    assert len(z) == 9 + 9 + 3 + 2 + 1 + 4
    bad = {k: round(v, 2) for k, v in z.items() if abs(v) > 4}
    assert not bad, bad
    assert 0.5 < fit.chi2_dof < 2.0
    assert fit.disturbed_positions == [] and fit.warnings == []


def test_predicted_heading_sd_is_reported(fit):
    assert fit.heading_sd_grid.shape == (16 * 9,)
    assert 0.01 < fit.heading_sd_rms <= fit.heading_sd_max < 0.2
    assert fit.heading_sd_rows.shape == (fit.n_positions,)


def _args_with_azimuths(fit, session):
    """The final fit's residual arguments, with known azimuths on the second run's rows (so
    that a position's six residuals are all used and correlated)."""
    lay = cp.Layout(fit_body=True, fit_offset=True, n_runs=2)
    c = fit.compass
    runs = jnp.asarray(np.radians(fit.run_directions_deg))
    th = cp.pack(c, runs, lay)
    has_az = jnp.asarray(session.run == 1)
    data = cp.Data(jnp.asarray(session.acc), jnp.asarray(session.mag), jnp.asarray(fit.run, jnp.int32),
                   jnp.radians(jnp.asarray(session.yaw_deg)), has_az, jnp.asarray([NOISE["acc"], NOISE["mag"]]),
                   jnp.asarray(math.radians(0.05)), jnp.asarray([0.0, 0.0]), jnp.asarray(cp.KINDS_ALL))
    return th, c, lay, data


def test_whitening_is_the_inverse_cholesky_factor_of_each_positions_covariance(fit, session):
    th, c, lay, data = _args_with_azimuths(fit, session)
    W = np.asarray(cp.whitening(th, c, lay, data))
    var = np.repeat([NOISE["acc"] ** 2, NOISE["mag"] ** 2], 3)
    runs = cp.unpack(th, c, lay)[1]
    checked = 0
    for i in (0, int(np.flatnonzero(session.run == 0)[0]), int(np.flatnonzero(session.run == 1)[0])):
        f = lambda am: cp._row(c, runs, am[:3], am[3:], data.run[i], data.azimuth[i], data.has_azimuth[i], data.kinds)
        J = np.asarray(jax.jacfwd(lambda am: f(am)[0])(jnp.concatenate([data.acc[i], data.mag[i]])))
        use = np.asarray(f(jnp.concatenate([data.acc[i], data.mag[i]]))[1])
        S = (J * var) @ J.T
        S[5, 5] += math.radians(0.05) ** 2 * bool(data.has_azimuth[i])
        k = np.flatnonzero(use)
        np.testing.assert_allclose(W[i][np.ix_(k, k)], np.linalg.inv(np.linalg.cholesky(S[np.ix_(k, k)])), rtol=1e-9,
                                   atol=1e-9 * np.abs(W[i]).max())
        checked += len(k)
    assert checked == 3 + 5 + 6  # a plain position, one in a run, one in a run with an azimuth


def test_heading_sd_is_the_first_order_propagation_of_the_covariance(fit, session):
    th, c, lay, data = _args_with_azimuths(fit, session)
    lay0 = cp.Layout(fit_body=True, fit_offset=True)
    th0 = th[:lay0.size]
    cov = np.diag(np.linspace(1.0, 3.0, lay0.size) * 1e-6)
    J = np.asarray(jax.jacfwd(lambda t: cm.attitude(cp.unpack(t, c, lay0)[0], data.acc, data.mag)[2])(th0))
    want = np.sqrt(np.sum((J @ cov) * J, axis=1))
    np.testing.assert_allclose(np.asarray(cp.heading_sd(th0, c, lay0, jnp.asarray(cov), data.acc, data.mag)), want,
                               rtol=1e-10)


@pytest.mark.slow  # a second compile of the fit, with another solver
def test_the_stages_light_damping_reaches_the_same_optimum_in_fewer_steps(fit, session):
    from jaxcal.apps.compass import STAGE_LAMBDA0, solver_of
    from jaxcal.core.engines.lm_solver import LAMBDA0, LevenbergMarquardt

    solver, name = solver_of("lm")
    assert name == "lm" and solver.lambda0 == STAGE_LAMBDA0 < LAMBDA0
    default = fit_compass(session.acc, session.mag, gravity=1000.0, field=session.field.magnitude, run=session.run,
                          noise_sd=NOISE, solver=LevenbergMarquardt(rtol=solver.rtol, atol=solver.atol))
    assert default.converged and default.steps > fit.steps
    np.testing.assert_allclose(fit.theta, default.theta, atol=1e-7)


def test_two_step_and_joint_on_the_same_data(fit, session, grid_truth):
    two = fit_compass(session.acc, session.mag, gravity=1000.0, field=session.field.magnitude, run=session.run,
                      noise_sd=NOISE, strategy="two-step")
    assert two.converged and two.strategy == "two-step"
    # The two-step SEMs are the per-sensor fits; the joint fit moves them by less than 4 sd.
    np.testing.assert_allclose(np.asarray(model.to_vector(two.compass.acc)), two.per_sensor["acc"], atol=1e-12)
    sd = np.sqrt(np.diag(fit.cov))[:18]
    assert np.all(np.abs(two.theta[:18] - fit.theta[:18]) < 4 * sd)
    assert fit.chi2_dof <= two.chi2_dof + 1e-9
    # Both see the triad rotation; the per-sensor (paper) calibration alone does not.
    acc, mag, h_true = grid_truth
    err = lambda f: np.sqrt(np.mean(wrap180(f.attitude(acc, mag)[2] - h_true) ** 2))
    paper = cm.Compass(model.from_vector(fit.per_sensor["acc"]), model.from_vector(fit.per_sensor["mag"]))
    err_paper = np.sqrt(np.mean(wrap180(np.asarray(cm.attitude(paper, acc, mag)[2]) - h_true) ** 2))
    assert err(fit) < 3 * fit.heading_sd_rms and err(two) < 5 * fit.heading_sd_rms
    assert err_paper > 5 * err(fit)


def test_runs_found_automatically_equal_the_given_ones(fit, session):
    p, r, h = fit.attitude(session.acc, session.mag)
    np.testing.assert_array_equal(compass_setup.detect_runs(p, r, h), session.run)


def test_runs_found_automatically_that_do_not_hold_the_forward_axis_are_dropped(session):
    # The paper's protocol turns a fixture about each axis with that axis held east: the
    # first twelve positions look like a pointer run, but placement errors of 2° move the
    # axis by far more than the noise. They must not be taken for one.
    C = np.concatenate([simulator.paper_rotations(12, np.random.default_rng(5)),
                        simulator.rotation(session.yaw_deg[36:], session.pitch_deg[36:], session.roll_deg[36:])])
    s = simulate(rotations=C)
    with pytest.warns(RuntimeWarning, match="found automatically were dropped"):
        f = fit_compass(s.acc, s.mag, gravity=1000.0, field=s.field.magnitude, run="auto", noise_sd=NOISE)
    np.testing.assert_array_equal(f.run, session.run)
    z = z_scores(f, truth_of(s), true_runs(session, 2))
    assert max(abs(v) for v in z.values()) < 4


def test_run_labels_of_a_column():
    np.testing.assert_array_equal(compass_setup.run_labels(["", "a", "a", "-1", "b", "nan", "a"]), [-1, 0, 0, -1, 1, -1, 0])
    np.testing.assert_array_equal(compass_setup.run_labels([3.0, 3.0, -1.0, 7.0]), [0, 0, -1, 1])


@pytest.mark.slow
def test_known_azimuths_give_body_alignment_and_heading_offset():
    sim = simulate("azimuth-sweep")
    f = fit_compass(sim.acc, sim.mag, gravity=1000.0, field=sim.field.magnitude, azimuth_deg=sim.azimuth_deg,
                    noise_sd=NOISE)
    assert f.converged and f.layout.fit_offset and f.layout.fit_body
    z = z_scores(f, truth_of(sim, offset_deg=sim.field.declination_deg), np.zeros((0, 2)))
    bad = {k: round(v, 2) for k, v in z.items() if abs(v) > 4}
    assert not bad, bad


# --- mounting --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def calibrated_acc(session):
    return np.asarray(model.apply(model.from_vector(solve("lm", jnp.asarray(session.acc), 1000.0).vector), session.acc))


@pytest.mark.parametrize("k", range(24))
def test_mounting_detection_finds_each_of_the_24_mappings(k, calibrated_acc):
    P = compass_setup.proper_mappings()[k]
    text = compass_setup.axes_text(P)
    sim = simulate(mag_axes=text)  # body = P · mag sensor, and the acc axes are the body's
    v = solve("lm", jnp.asarray(sim.mag), sim.field.magnitude).vector
    found = compass_setup.detect_mounting(calibrated_acc, np.asarray(model.apply(model.from_vector(v), sim.mag)))
    assert found["axes"] == text
    assert found["spread_deg"] < 1.0 < 10 * found["spread_deg"] < found["second_deg"]


def test_mag_axes_auto_in_the_fit_and_a_silent_mismounting_refused(session):
    sim = simulate(mag_axes="+Y-X+Z")
    f = fit_compass(sim.acc, sim.mag, gravity=1000.0, field=sim.field.magnitude, run=sim.run, noise_sd=NOISE,
                    mag_axes="auto")
    assert f.mounting["mag_to_acc_axes"] == "+Y-X+Z" and f.mounting["detected"]
    z = z_scores(f, truth_of(sim), true_runs(sim, 2))
    assert max(abs(v) for v in z.values()) < 4
    with pytest.raises(InputError, match=r"\+Y-X\+Z does"):
        fit_compass(sim.acc, sim.mag, gravity=1000.0, field=sim.field.magnitude, run=sim.run, noise_sd=NOISE)


def test_unpaired_rows_fit_no_mounting(session):
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="no other mounting fits|no axis mapping"):
        fit_compass(session.acc, session.mag[rng.permutation(len(session.mag))], gravity=1000.0,
                    field=session.field.magnitude)


# --- refusals and flags ---------------------------------------------------------------------

def test_body_alignment_without_runs_or_azimuths_is_refused(session):
    with pytest.raises(InputError, match="pointer runs"):
        fit_compass(session.acc, session.mag, gravity=1000.0, field=session.field.magnitude, body=True, noise_sd=NOISE)


def test_one_attitude_only_is_refused():
    rng = np.random.default_rng(2)
    acc = np.array([0.0, 0.0, -1000.0]) + rng.normal(scale=1.0, size=(40, 3))
    mag = np.array([200.0, 0.0, 440.0]) + rng.normal(scale=0.1, size=(40, 3))
    with pytest.raises(InputError, match="one attitude"):
        fit_compass(acc, mag, gravity=1000.0, field=481.25)


def test_unequal_rows_are_refused(session):
    with pytest.raises(InputError, match="paired"):
        fit_compass(session.acc, session.mag[:-1], gravity=1000.0, field=481.25)


def test_a_short_run_is_refused(session):
    run = session.run.copy()
    run[run == 1] = -1
    run[-2:] = 1  # run 1 is now two rows
    with pytest.raises(InputError, match="pointer run 1 has 2 row"):
        fit_compass(session.acc, session.mag, gravity=1000.0, field=session.field.magnitude, run=run, noise_sd=NOISE)


def test_a_disturbed_position_is_flagged(session):
    mag = session.mag.copy()
    east = np.cross(-session.acc[5], mag[5])
    R = Rotation.from_rotvec(np.radians(1.0) * east / np.linalg.norm(east)).as_matrix()
    mag[5] = R @ mag[5]  # the field at position 5 tilted by 1° (a tool nearby): its dip changes by 1°
    with pytest.warns(RuntimeWarning, match="disturbed"):
        f = fit_compass(session.acc, mag, gravity=1000.0, field=session.field.magnitude, run=session.run, noise_sd=NOISE)
    assert 5 in f.disturbed_positions
    assert f.to_json()["diagnostics"]["disturbed_positions"] == f.disturbed_positions


def test_azimuths_all_level_do_not_determine_the_body():
    sim = simulate("azimuth-sweep")
    level = np.array([(y, 0.0, 0.0) for y in np.arange(64) * 5.625])
    C = np.concatenate([simulator.rotation(sim.yaw_deg[:36], sim.pitch_deg[:36], sim.roll_deg[:36]),
                        simulator.rotation(level[:, 0], level[:, 1], level[:, 2])])
    s = simulate(rotations=C)
    az = np.concatenate([np.full(36, np.nan), level[:, 0]])
    with pytest.raises(InputError, match="do not determine body"):
        fit_compass(s.acc, s.mag, gravity=1000.0, field=s.field.magnitude, azimuth_deg=az, noise_sd=NOISE)


def test_bad_strategy_is_a_value_error(session):
    with pytest.raises(ValueError, match="strategy"):
        fit_compass(session.acc, session.mag, strategy="three-step")


# --- the JSON and the command line ------------------------------------------------------------

def test_json_round_trip(fit, session, tmp_path):
    rec = fit.to_json()
    assert list(rec)[:14] == ["format", "version", "acc", "mag", "mag_to_acc", "body", "dip_deg", "field", "nonlinear",
                              "heading_sd_deg", "converged", "method", "n_positions", "diagnostics"]
    assert rec["format"] == "jaxcal.compass" and rec["version"] == 1 and rec["nonlinear"] is None
    assert rec["acc"]["format"] == "jaxcal.calibration" and rec["mag"]["sensor"] == "mag"
    save_compass(tmp_path / "c.json", rec)
    back = load_compass(tmp_path / "c.json")
    assert back == json.loads(json.dumps(rec))
    c, theta, cov, lay = compass_from_record(back)
    np.testing.assert_array_equal(np.asarray(c.mag_mount), np.eye(3))
    p, r, h, sd = compass_attitude(back, session.acc, session.mag)
    p0, r0, h0 = fit.attitude(session.acc, session.mag)
    np.testing.assert_allclose(p, p0, atol=1e-10)
    np.testing.assert_allclose(wrap180(h - h0), 0, atol=1e-10)
    np.testing.assert_allclose(sd, fit.heading_sd(session.acc, session.mag), rtol=1e-9)
    np.testing.assert_allclose(sd, fit.heading_sd_rows, rtol=1e-9)


@pytest.mark.parametrize("edit, problem", [
    (lambda r: r.update(format="jaxcal.calibration"), "format"),
    (lambda r: r.pop("dip_deg"), "missing key"),
    (lambda r: r["mag_to_acc"].update(matrix=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "not a rotation"),
    (lambda r: r["acc"]["params"].pop("b_x"), "acc: params lack b_x"),
    (lambda r: r["mag"].update(format="jaxcal.compass"), "mag: format is 'jaxcal.compass'"),
    (lambda r: r.update(version=2), "version"),
])
def test_a_bad_compass_json_is_refused(fit, tmp_path, edit, problem):
    rec = json.loads(json.dumps(fit.to_json()))
    edit(rec)
    (tmp_path / "bad.json").write_text(json.dumps(rec))
    with pytest.raises(InputError, match=problem):
        load_compass(tmp_path / "bad.json")


def test_cli_compass_then_heading_equals_the_python_api(session, fit, write_columns, run_cli, tmp_path):
    cols = session.columns()
    del cols["run"]  # runs are found automatically
    path = write_columns("session.csv", cols)
    out = tmp_path / "c.json"
    code, text, err = run_cli("compass", path, "--acc-reference", 1000, "--mag-reference", 481.25, "--acc-noise-sd", 0.9,
                              "--mag-noise-sd", 0.125, "--json", out)
    assert code == 0, err
    assert "2 pointer run(s)" in text and "predicted heading sd" in text
    rec = load_compass(out)
    assert rec["diagnostics"]["n_runs"] == 2
    code, csv_text, err = run_cli("heading", path, "--compass", out, "--declination", 3.0)
    assert code == 0, err
    lines = csv_text.strip().splitlines()
    assert lines[0] == "position,pitch_deg,roll_deg,heading_deg,heading_sd_deg"
    got = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    p, r, h, sd = compass_attitude(rec, session.acc, session.mag, declination_deg=3.0)
    np.testing.assert_array_equal(got[:, 1:], np.column_stack([p, r, h, sd]))
    # ... and the fit behind it is the fit with the runs given.
    np.testing.assert_allclose(wrap180(h - fit.attitude(session.acc, session.mag, 3.0)[2]), 0, atol=1e-6)
    # `jaxcal apply` with the compass: both vectors in the body frame, and the attitude of
    # every row (no declination: that is the heading command's option).
    code, _, err = run_cli("apply", out, path, "--out", tmp_path / "applied.csv")
    assert code == 0, err
    from jaxcal.core import compass as cm
    from jaxcal.files import io

    t = io.read_table(tmp_path / "applied.csv")
    c = compass_from_record(rec, str(out))[0]
    a_b, m_b = cm.body_vectors(c, jnp.asarray(session.acc), jnp.asarray(session.mag))
    np.testing.assert_allclose(t.numeric(["acc_x", "acc_y", "acc_z"]), np.asarray(a_b), rtol=1e-12)
    np.testing.assert_allclose(t.numeric(["mag_x", "mag_y", "mag_z"]), np.asarray(m_b), rtol=1e-12)
    p0, r0, h0, sd0 = compass_attitude(rec, session.acc, session.mag)
    np.testing.assert_allclose(t.numeric(["pitch_deg", "roll_deg", "heading_deg", "heading_sd_deg"]),
                               np.column_stack([p0, r0, h0, sd0]), rtol=1e-12)


def test_cli_heading_compass_refuses_other_calibrations(fit, write_columns, run_cli, session, tmp_path):
    save_compass(tmp_path / "c.json", fit.to_json())
    path = write_columns("s.csv", session.columns())
    code, _, err = run_cli("heading", path, "--compass", tmp_path / "c.json", "--uncalibrated")
    assert code == 2 and "--uncalibrated" in err


def test_cli_compass_bad_options(write_columns, run_cli, session):
    path = write_columns("s.csv", session.columns())
    code, _, err = run_cli("compass", path, "--acc-reference", 1000, "--mag-reference", "lots")
    assert code == 2 and "--mag-reference" in err
    code, _, err = run_cli("compass", path, "--acc-reference", 1000, "--mag-reference", 481.25, "--dip", "95")
    assert code == 2 and "inclination" in err


# --- the simulator's compass protocols ------------------------------------------------------------

def test_simulator_compass_protocols():
    s = simulate("pointer-runs", runs=3, per_run=6)
    assert s.acc.shape == (18, 3) and list(np.bincount(s.run)) == [6, 6, 6]
    # Within a run the forward axis is fixed: yaw and pitch constant, roll in equal steps.
    for k in range(3):
        i = s.run == k
        assert np.ptp(s.pitch_deg[i]) < 1e-9 and np.ptp(wrap180(s.yaw_deg[i] - s.yaw_deg[i][0])) < 1e-9
    a = simulate("azimuth-sweep")
    assert np.isnan(a.azimuth_deg[:36]).all() and np.allclose(a.azimuth_deg[36:], a.yaw_deg[36:])
    assert "run" in simulate().columns() and "azimuth_deg" in a.columns()


def test_simulator_body_rotation_changes_readings_only_when_asked():
    a = simulator.simulate(sensor="both", protocol="random", seed=4)
    b = simulator.simulate(sensor="both", protocol="random", seed=4, body_rotation_deg=0.0)
    c = simulator.simulate(sensor="both", protocol="random", seed=4, body_rotation_deg=1.5)
    np.testing.assert_array_equal(a.acc, b.acc)
    assert not np.allclose(a.acc, c.acc)
    angle = np.degrees(Rotation.from_matrix(c.body_rotation).magnitude())
    assert abs(angle - 1.5) < 1e-12


# --- slow: statistical -------------------------------------------------------------------------

@pytest.mark.slow
def test_predicted_heading_sd_matches_the_spread_over_sessions(session, grid_truth):
    """The CRB propagated to the heading is within 20 % of the heading error's spread over
    repeated sessions of one unit (same attitudes, new noise)."""
    acc, mag, h_true = grid_truth
    C = simulator.rotation(session.yaw_deg, session.pitch_deg, session.roll_deg)
    errs, pred = [], []
    for s in range(100):
        sim = simulate(rotations=C, seed=1000 + s)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = fit_compass(sim.acc, sim.mag, gravity=1000.0, field=sim.field.magnitude, run=session.run, noise_sd=NOISE)
        errs.append(wrap180(f.attitude(acc, mag)[2] - h_true))
        pred.append(f.heading_sd_grid)
    errs, pred = np.array(errs), np.array(pred)
    empirical = math.sqrt(np.mean(errs**2))
    predicted = math.sqrt(np.mean(pred**2))
    assert abs(empirical / predicted - 1) < 0.20, (empirical, predicted)


@pytest.mark.slow
def test_nonlinear_terms_are_zero_within_4_sd_when_absent(session):
    f = fit_compass(session.acc, session.mag, gravity=1000.0, field=session.field.magnitude, run=session.run,
                    noise_sd=NOISE, nonlinear=True)
    assert f.converged and f.to_json()["nonlinear"] is not None
    z = z_scores(f, truth_of(session), true_runs(session, 2))
    assert max(abs(v) for v in z.values()) < 4


@pytest.mark.slow  # two more layouts to compile
def test_dip_fixed_and_given_an_igrf_prior(session, write_columns, run_cli, tmp_path):
    kw = dict(gravity=1000.0, field=session.field.magnitude, run=session.run, noise_sd=NOISE)
    f = fit_compass(session.acc, session.mag, dip=66.0, **kw)
    assert f.sd()["dip"] == 0.0 and abs(math.degrees(float(f.compass.dip)) - 66.0) < 1e-12
    g = fit_compass(session.acc, session.mag, dip_prior=(66.0, 0.5), **kw)
    assert g.dip_mode == "prior" and g.sd()["dip"] < 0.5
    for h in (f, g):
        z = z_scores(h, truth_of(session), true_runs(session, 2))
        assert max(abs(v) for v in z.values()) < 4
    # The IGRF prior from the command line (the paper's site: inclination about 66°).
    path = write_columns("s.csv", session.columns())
    code, out, err = run_cli("compass", path, "--acc-reference", 1000, "--mag-reference", "igrf", "--dip", "igrf",
                             "--lat", 50.1, "--lon", 14.39, "--date", "2011-09-09", "--acc-noise-sd", 0.9,
                             "--mag-noise-sd", 0.125, "--json", tmp_path / "c.json")
    assert code == 0, err
    assert "field from IGRF" in out and "(prior)" in out
    assert load_compass(tmp_path / "c.json")["diagnostics"]["dip_mode"] == "prior"


@pytest.mark.slow  # compiles the vmapped fit
def test_batch_equals_the_single_unit_fits():
    """Run in a fresh process: XLA's compiler crashed (SIGSEGV) compiling the vmapped fit late
    in a full-suite process, after hundreds of other programs; alone it compiles and passes."""
    import os
    import subprocess
    import sys

    from conftest import HANG_GUARD_S

    env = {**os.environ, "JAXCAL_ISOLATED_TEST": "1"}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "slow",
                           f"{__file__}::test_batch_equals_the_single_unit_fits_isolated"], env=env,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), capture_output=True,
                          text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0 and "1 passed" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("JAXCAL_ISOLATED_TEST"), reason="run in its own process by the test above")
def test_batch_equals_the_single_unit_fits_isolated(session, fit):
    from jaxcal.apps.compass_batch import BATCH_COLUMNS, fit_compass_batch

    other = simulate(seed=4)
    res = fit_compass_batch(np.stack([session.acc, other.acc]), np.stack([session.mag, other.mag]), gravity=1000.0,
                            field=session.field.magnitude, run=session.run, noise_sd=NOISE)
    assert res.converged.all() and res.names == fit.names
    np.testing.assert_allclose(res.theta[0], fit.theta, atol=1e-7)
    np.testing.assert_allclose(res.heading_sd_grid[0], fit.heading_sd_grid, rtol=1e-5)
    single = fit_compass(other.acc, other.mag, gravity=1000.0, field=session.field.magnitude, run=session.run,
                         noise_sd=NOISE)
    np.testing.assert_allclose(res.theta[1], single.theta, atol=1e-7)
    rows = res.rows()
    assert list(rows[0]) == list(BATCH_COLUMNS) and rows[0]["flags"] == ""
    assert res.flags(heading_sd_limit_deg=1e-3) == ["heading_sd", "heading_sd"]
