"""Tilt and tilt-compensated heading (`jaxcal.apps.heading`) against the simulator's truth."""

import math
import warnings

import numpy as np
import pytest

from jaxcal.apps import heading
from jaxcal.core import model
from jaxcal.sim import simulator

N_ATTITUDES = 1500


def wrap180(deg):
    """Angle differences folded into [−180, 180), so 359.9° vs 0.1° counts as 0.2°."""
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def attitudes():
    """Random attitudes with |pitch| <= 85°, yaw and roll over the full circle."""
    rng = np.random.default_rng(20)
    yaw = rng.uniform(0.0, 360.0, N_ATTITUDES)
    pitch = rng.uniform(-85.0, 85.0, N_ATTITUDES)
    roll = rng.uniform(-180.0, 180.0, N_ATTITUDES)
    return yaw, pitch, roll


def calibrated_session(attitudes, axes):
    """Noise-free Table I readings at `attitudes`, mapped to sensor axes `axes`, corrected
    with the true parameters: the vectors a calibrated compass would see."""
    yaw, pitch, roll = attitudes
    sim = simulator.simulate(sensor="both", rotations=simulator.rotation(yaw, pitch, roll), axes=axes,
                             noise_sd={"acc": 0.0, "mag": 0.0}, samples=1)
    acc = np.asarray(model.apply(sim.truth["acc"], sim.acc))
    mag = np.asarray(model.apply(sim.truth["mag"], sim.mag))
    return sim, acc, mag


def assert_matches_truth(sim, pitch, roll, psi, tol=1e-9):
    assert np.max(np.abs(pitch - sim.pitch_deg)) < tol
    assert np.max(np.abs(wrap180(roll - sim.roll_deg))) < tol
    assert np.max(np.abs(wrap180(psi - sim.yaw_deg))) < tol


# --- against the truth --------------------------------------------------------------------

@pytest.mark.parametrize("axes", ["+X+Y+Z", "-Y+X+Z", "+Z-Y+X"])
def test_vector_form_equals_truth(attitudes, axes):
    sim, acc, mag = calibrated_session(attitudes, axes)
    pitch, roll, psi = heading.attitude(acc, mag, axes=axes, declination_deg=sim.field.declination_deg)
    assert_matches_truth(sim, pitch, roll, psi)


def test_default_axes_are_identity(attitudes):
    sim, acc, mag = calibrated_session(attitudes, "+X+Y+Z")
    a = heading.attitude(acc, mag, declination_deg=3.0)
    b = heading.attitude(acc, mag, axes="+X+Y+Z", declination_deg=3.0)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_wrong_axes_give_wrong_heading(attitudes):
    # Guards the test above: the mapping really matters.
    sim, acc, mag = calibrated_session(attitudes, "-Y+X+Z")
    _, _, psi = heading.attitude(acc, mag, declination_deg=sim.field.declination_deg)
    assert np.sqrt(np.mean(wrap180(psi - sim.yaw_deg) ** 2)) > 30.0


def test_paper_convention_equals_truth(attitudes):
    sim, acc, mag = calibrated_session(attitudes, heading.PAPER_AXES)
    pitch, roll, psi = heading.attitude(acc, mag, convention="paper", declination_deg=sim.field.declination_deg)
    assert_matches_truth(sim, pitch, roll, psi)


def test_paper_equals_vector_form_with_paper_axes():
    rng = np.random.default_rng(21)
    acc = rng.normal(scale=1000.0, size=(2000, 3))  # any vectors, not only simulated ones
    mag = rng.normal(scale=500.0, size=(2000, 3))
    for d in (0.0, 7.5, -12.0):
        a = heading.attitude(acc, mag, convention="paper", declination_deg=d)
        b = heading.attitude(acc, mag, axes=heading.PAPER_AXES, declination_deg=d)
        np.testing.assert_allclose(a[0], b[0], atol=1e-9)
        np.testing.assert_allclose(wrap180(a[1] - b[1]), 0.0, atol=1e-9)
        np.testing.assert_allclose(wrap180(a[2] - b[2]), 0.0, atol=1e-9)


def test_paper_axes_is_x_left_y_forward_z_down():
    A = heading.parse_axes(heading.PAPER_AXES)  # body = A · sensor
    np.testing.assert_array_equal(A @ [0, 1, 0], [1, 0, 0])  # sensor y → body forward
    np.testing.assert_array_equal(A @ [1, 0, 0], [0, -1, 0])  # sensor x → body left
    np.testing.assert_array_equal(A @ [0, 0, 1], [0, 0, 1])


def test_paper_pitch_is_nose_up_positive():
    # x left, y forward, z down; nose 30° up: the forward axis senses +g·sin 30° (specific force).
    acc = np.array([0.0, 1000.0 * math.sin(math.radians(30)), -1000.0 * math.cos(math.radians(30))])
    pitch, roll, _ = heading.attitude(acc, np.array([0.0, 200.0, 400.0]), convention="paper")
    assert float(pitch) == pytest.approx(30.0, abs=1e-12)
    assert float(roll) == pytest.approx(0.0, abs=1e-12)


# --- the frame's sign conventions, by hand ----------------------------------------------

def test_level_unit_facing_east():
    # x forward, y right, z down; level, facing magnetic east: the field's horizontal part
    # points to the left (−y), its vertical part down.
    pitch, roll, psi = heading.attitude([0.0, 0.0, -1000.0], [0.0, -200.0, 400.0])
    assert float(pitch) == pytest.approx(0.0, abs=1e-12)
    assert float(roll) == pytest.approx(0.0, abs=1e-12)
    assert float(psi) == pytest.approx(90.0, abs=1e-12)


def test_nose_up_and_right_side_down_are_positive():
    s = math.sin(math.radians(10))
    c = math.cos(math.radians(10))
    # Nose 10° up: the forward axis points up, so it senses +g·sin 10° of specific force.
    pitch, roll, _ = heading.attitude([1000 * s, 0.0, -1000 * c], [200.0, 0.0, 400.0])
    assert float(pitch) == pytest.approx(10.0, abs=1e-12) and float(roll) == pytest.approx(0.0, abs=1e-12)
    # Right side 10° down: the right axis points down, senses −g·sin 10°.
    pitch, roll, _ = heading.attitude([0.0, -1000 * s, -1000 * c], [200.0, 0.0, 400.0])
    assert float(roll) == pytest.approx(10.0, abs=1e-12) and float(pitch) == pytest.approx(0.0, abs=1e-12)


# --- declination and range ----------------------------------------------------------------

def test_declination_adds_modulo_360():
    rng = np.random.default_rng(22)
    acc = rng.normal(scale=1000.0, size=(500, 3))
    mag = rng.normal(scale=500.0, size=(500, 3))
    for conv in ("ned", "paper"):
        _, _, psi0 = heading.attitude(acc, mag, convention=conv)
        for d in (3.0, -12.5, 170.0, 400.0):
            _, _, psi = heading.attitude(acc, mag, convention=conv, declination_deg=d)
            np.testing.assert_allclose(wrap180(psi - np.mod(psi0 + d, 360.0)), 0.0, atol=1e-9)


def test_declination_is_east_positive():
    # Level, facing magnetic north. With the field 10° east of true north, the true heading is 10°.
    _, _, psi = heading.attitude([0.0, 0.0, -1000.0], [200.0, 0.0, 400.0], declination_deg=10.0)
    assert float(psi) == pytest.approx(10.0, abs=1e-12)
    # Simulator: facing true north with the field 3° east, the magnetic heading is 357°.
    sim = simulator.simulate(sensor="both", rotations=simulator.rotation([0.0], [0.0], [0.0]),
                             params={"acc": model.Params.identity(), "mag": model.Params.identity()},
                             noise_sd={"acc": 0.0, "mag": 0.0}, samples=1)
    assert sim.field.declination_deg == 3.0
    _, _, psi = heading.attitude(sim.acc, sim.mag)
    assert float(psi[0]) == pytest.approx(357.0, abs=1e-9)
    _, _, psi = heading.attitude(sim.acc, sim.mag, declination_deg=3.0)
    assert float(wrap180(psi[0])) == pytest.approx(0.0, abs=1e-9)


def test_heading_in_0_360():
    rng = np.random.default_rng(23)
    acc = rng.normal(scale=1000.0, size=(3000, 3))
    mag = rng.normal(scale=500.0, size=(3000, 3))
    for conv in ("ned", "paper"):
        for d in (0.0, -30.0, 359.0):
            _, _, psi = heading.attitude(acc, mag, convention=conv, declination_deg=d)
            assert np.all((psi >= 0.0) & (psi < 360.0))


@pytest.mark.parametrize("convention", ["ned", "paper"])
def test_heading_just_west_of_north_is_below_360(convention):
    # A heading a hair below 0 must not come back as 360.0 (np.mod(-1e-15, 360) == 360.0).
    acc = np.array([[0.0, 0.0, -1000.0]] * 3)
    if convention == "ned":
        mag = np.array([[200.0, 1e-13, 400.0], [200.0, 0.0, 400.0], [200.0, 0.0, 400.0]])
    else:  # x left, y forward: the field a hair to the right
        mag = np.array([[-1e-13, 200.0, 400.0], [0.0, 200.0, 400.0], [0.0, 200.0, 400.0]])
    _, _, psi = heading.attitude(acc, mag, convention=convention, declination_deg=0.0)
    _, _, psi_d = heading.attitude(acc, mag, convention=convention, declination_deg=-1e-14)
    for p in (psi, psi_d):
        assert np.all((p >= 0.0) & (p < 360.0)), p
        assert np.all(np.abs(wrap180(p)) < 1e-9)


# --- why eq. 4 is corrected ---------------------------------------------------------------

def printed_eq4(acc, mag):
    """Eqs. 2, 3 and the printed (uncorrected) eq. 4, with atan2, on paper-frame vectors."""
    ax, ay, az = acc.T
    fx, fy, fz = mag.T
    theta = np.arctan2(-ay, np.hypot(ax, az))
    phi = np.arctan2(ax, -az)
    num = fy * np.cos(phi) + fz * np.sin(phi)
    den = fx * np.cos(phi) + fy * np.sin(phi) * np.sin(theta) - fz * np.cos(phi) * np.sin(theta)
    return np.mod(np.degrees(np.arctan2(num, den)), 360.0)


def test_printed_eq4_gives_wrong_headings(attitudes):
    """The printed eq. 4 is an x-forward formula, while eqs. 2–3 need y forward: in the frame
    where eqs. 2–3 hold it is wrong by tens of degrees, even when level. The corrected form
    (the `paper` convention) is right to 1e-9° on the same data."""
    sim, acc, mag = calibrated_session(attitudes, heading.PAPER_AXES)
    err = wrap180(printed_eq4(acc, mag) + sim.field.declination_deg - sim.yaw_deg)
    assert np.sqrt(np.mean(err**2)) > 20.0
    _, _, psi = heading.attitude(acc, mag, convention="paper", declination_deg=sim.field.declination_deg)
    assert np.max(np.abs(wrap180(psi - sim.yaw_deg))) < 1e-9

    yaw = np.arange(16) * 22.5  # level
    sim, acc, mag = calibrated_session((yaw, np.zeros(16), np.zeros(16)), heading.PAPER_AXES)
    err = wrap180(printed_eq4(acc, mag) + sim.field.declination_deg - sim.yaw_deg)
    assert np.sqrt(np.mean(err**2)) > 20.0


# --- degenerate input ---------------------------------------------------------------------

LEVEL_ACC = [0.0, 0.0, -1000.0]
FIELD = [200.0, 50.0, 400.0]

DEGENERATE = {
    "zero acc": ([0.0, 0.0, 0.0], FIELD),
    "zero mag": (LEVEL_ACC, [0.0, 0.0, 0.0]),
    "field parallel to gravity": (LEVEL_ACC, [0.0, 0.0, 480.0]),
    "field antiparallel to gravity": (LEVEL_ACC, [0.0, 0.0, -480.0]),
}


@pytest.mark.parametrize("case", list(DEGENERATE))
@pytest.mark.parametrize("convention", ["ned", "paper"])
def test_degenerate_input_gives_nan_and_warns(case, convention):
    acc, mag = DEGENERATE[case]
    good_acc, good_mag = LEVEL_ACC, FIELD
    with pytest.warns(RuntimeWarning, match=r"heading undefined for 1 row\(s\) \(1\)"):
        pitch, roll, psi = heading.attitude(np.array([good_acc, acc, good_acc]), np.array([good_mag, mag, good_mag]),
                                            convention=convention)
    assert np.isnan(psi[1])
    assert np.all(np.isfinite(psi[[0, 2]])) and np.all(np.isfinite(pitch[[0, 2]]))
    if case == "zero acc":
        assert np.isnan(pitch[1]) and np.isnan(roll[1])
    else:  # the tilt is still defined
        assert pitch[1] == pytest.approx(0.0, abs=1e-12) and roll[1] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("convention", ["ned", "paper"])
def test_forward_axis_vertical_gives_nan_and_warns(convention):
    # Nose straight up: the forward axis senses +1 g of specific force.
    acc = [1000.0, 0.0, 0.0] if convention == "ned" else [0.0, 1000.0, 0.0]
    with pytest.warns(RuntimeWarning, match="forward axis vertical"):
        pitch, roll, psi = heading.attitude(np.array([acc]), np.array([FIELD]), convention=convention)
    assert pitch[0] == pytest.approx(90.0, abs=1e-12)
    assert np.isnan(roll[0]) and np.isnan(psi[0])


def test_no_warning_on_good_input():
    rng = np.random.default_rng(24)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, psi = heading.attitude(rng.normal(size=(100, 3)), rng.normal(size=(100, 3)))
    assert np.all(np.isfinite(psi))


def test_attitude_vector_is_nan_without_the_host_side():
    # The pure-JAX form carries NaN (no Python `if` on traced values); `attitude` warns.
    pitch, roll, psi = (np.asarray(x) for x in heading.attitude_vector(np.zeros(3), np.array(FIELD)))
    assert np.isnan(pitch) and np.isnan(roll) and np.isnan(psi)


# --- axis strings and arguments -------------------------------------------------------------

def test_parse_axes_examples():
    np.testing.assert_array_equal(heading.parse_axes("+X+Y+Z"), np.eye(3))
    # -Y+X+Z: body x = sensor −y, body y = sensor +x, body z = sensor +z.
    np.testing.assert_array_equal(heading.parse_axes("-Y+X+Z"), [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    A = heading.parse_axes("+Z-Y+X")
    np.testing.assert_array_equal(A, [[0, 0, 1], [0, -1, 0], [1, 0, 0]])
    assert np.linalg.det(A) == pytest.approx(1.0)


@pytest.mark.parametrize("spec, problem", [
    ("+X+X+Z", "each of X, Y and Z exactly once"),
    ("XYZ", "not of the form"),
    ("+X+Y", "not of the form"),
    ("+X+Y+W", "not of the form"),
    ("-X+Y+Z", "reflection"),
    ("+Y+X+Z", "reflection"),
])
def test_bad_axis_strings_raise_value_error_naming_the_problem(spec, problem):
    with pytest.raises(ValueError, match=problem) as e:
        heading.parse_axes(spec)
    assert repr(spec) in str(e.value)
    with pytest.raises(ValueError, match=problem):
        heading.attitude([0.0, 0.0, -1000.0], FIELD, axes=spec)


def test_attitude_argument_errors():
    with pytest.raises(ValueError, match="unknown convention"):
        heading.attitude([0.0, 0.0, -1000.0], FIELD, convention="enu")
    with pytest.raises(ValueError, match="do not also pass axes"):
        heading.attitude([0.0, 0.0, -1000.0], FIELD, convention="paper", axes="+X+Y+Z")
    with pytest.raises(ValueError, match="one shape"):
        heading.attitude(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="one shape"):
        heading.attitude(np.zeros((4, 2)), np.zeros((4, 2)))


def test_attitude_is_traceable_and_its_gradient_is_the_finite_difference():
    """`jaxcal.attitude` under jit and grad (issue 19): JAX arrays out, no host warning,
    the same numbers as on concrete input, and d heading / d mag by finite differences."""
    import jax
    import jax.numpy as jnp

    sim = simulator.simulate(preset="adis16405-table1", sensor="both", protocol="heading-sweep", seed=2)
    acc, mag = sim.acc[:5], sim.mag[:5]
    p0, r0, h0 = heading.attitude(acc, mag, axes="-Y+X+Z", declination_deg=3.0)
    traced = jax.jit(lambda a, m: heading.attitude(a, m, axes="-Y+X+Z", declination_deg=3.0))(acc, mag)
    for got, want in zip(traced, (p0, r0, h0)):
        assert isinstance(got, jax.Array)
        np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-12)
    g = jax.grad(lambda m: heading.attitude(acc[:1], m, axes="-Y+X+Z")[2][0])(jnp.asarray(mag[:1]))
    for k in range(3):
        d = np.zeros((1, 3))
        d[0, k] = 1e-4
        fd = (heading.attitude(acc[:1], mag[:1] + d, axes="-Y+X+Z")[2][0]
              - heading.attitude(acc[:1], mag[:1] - d, axes="-Y+X+Z")[2][0]) / 2e-4
        assert float(g[0, k]) == pytest.approx(fd, rel=1e-6, abs=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # traced NaN rows: no host-side warning
        out = jax.jit(lambda a, m: heading.attitude(a, m)[2])(np.zeros((1, 3)), mag[:1])
    assert np.isnan(np.asarray(out)).all()
