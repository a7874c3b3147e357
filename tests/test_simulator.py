"""The simulator: reproducibility, the Table I preset, protocols, noise and unmodelled errors."""

import math

import numpy as np
import pytest

from jaxcal.files import io
from jaxcal.core import model
from jaxcal.sim import simulator

NO_NOISE = {"acc": 0.0, "mag": 0.0}

# Table I of the paper, typed in from ../shared/reference/paper-notes.md.
TABLE1_MAG = {"alpha_yx_deg": 0.1355, "alpha_zx_deg": -0.6628, "alpha_zy_deg": -0.0818,
              "sf_x": 1.0049, "sf_y": 1.0050, "sf_z": 1.0004, "b_x": -0.71, "b_y": -0.83, "b_z": 0.23}
TABLE1_ACC = {"alpha_yx_deg": -0.0230, "alpha_zx_deg": 0.0351, "alpha_zy_deg": -0.1639,
              "sf_x": 0.9996, "sf_y": 1.0019, "sf_z": 0.9983, "b_x": -13.54, "b_y": -6.71, "b_z": -4.02}


def angle_deg(u, v):
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    c = np.sum(u * v, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


# --- reproducibility ----------------------------------------------------------------------

@pytest.mark.parametrize("preset", simulator.PRESETS)
def test_same_seed_same_data_different_seed_different_data(preset):
    kw = dict(preset=preset, sensor="both", protocol="random", positions=20)
    a = simulator.simulate(seed=5, **kw)
    b = simulator.simulate(seed=5, **kw)
    c = simulator.simulate(seed=6, **kw)
    for s in ("acc", "mag"):
        np.testing.assert_array_equal(getattr(a, s), getattr(b, s))
        np.testing.assert_array_equal(model.to_vector(a.truth[s]), model.to_vector(b.truth[s]))
        assert np.min(np.abs(getattr(a, s) - getattr(c, s))) > 0.0
    np.testing.assert_array_equal(a.yaw_deg, b.yaw_deg)
    assert not np.allclose(a.yaw_deg, c.yaw_deg)
    if preset == "adis16405-random":
        assert not np.allclose(model.to_vector(a.truth["mag"]), model.to_vector(c.truth["mag"]))


def test_random_unit_does_not_depend_on_the_sensor_asked_for():
    for seed in (0, 1):
        both = simulator.simulate(preset="adis16405-random", sensor="both", seed=seed, samples=1)
        for s in ("acc", "mag"):
            one = simulator.simulate(preset="adis16405-random", sensor=s, seed=seed, samples=1)
            np.testing.assert_array_equal(model.to_vector(one.truth[s]), model.to_vector(both.truth[s]))
            assert list(one.truth) == [s]


# --- presets -------------------------------------------------------------------------------

def test_table1_preset_has_the_table1_parameters():
    sim = simulator.simulate(preset="adis16405-table1", sensor="both", samples=1)
    for s, table in (("mag", TABLE1_MAG), ("acc", TABLE1_ACC)):
        got = model.to_dict(sim.truth[s])
        assert set(got) == set(table)
        for k, v in table.items():
            assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-15), (s, k)
        p = sim.truth[s]  # radians inside
        assert float(p.alpha_zx) == pytest.approx(math.radians(table["alpha_zx_deg"]), rel=1e-12)
    assert sim.reference == {"acc": 1000.0, "mag": 481.25}  # 1 g in mg; 0.48125 G in mG
    assert sim.noise_sd == {"acc": 9.0, "mag": 1.25}  # ADIS16405 output noise per sample


def test_random_preset_draws_within_datasheet_tolerances():
    rng = np.random.default_rng(30)
    for s, (lo, nom, hi), nonorth, bias_sd in (("acc", (3.285, 3.33, 3.38), 0.2, 50.0),
                                               ("mag", (0.49, 0.5, 0.51), 0.25, 4.0)):
        v = np.array([np.asarray(model.to_vector(simulator.random_unit(s, rng))) for _ in range(600)])
        angles, sf, bias = np.degrees(v[:, :3]), v[:, 3:6], v[:, 6:9]
        # Scale factor = actual sensitivity / nominal: raw (counts × nominal) × SF = true.
        assert np.all((sf >= lo / nom) & (sf <= hi / nom)), s
        assert sf.min() < lo / nom + 0.002 and sf.max() > hi / nom - 0.002  # the whole range is used
        assert np.std(angles) == pytest.approx(nonorth, rel=0.1)
        assert np.std(bias) == pytest.approx(bias_sd, rel=0.1)
        assert abs(np.mean(bias)) < 0.1 * bias_sd and abs(np.mean(angles)) < 0.1 * nonorth
        assert np.all(np.abs(angles) < 6 * nonorth) and np.all(np.abs(bias) < 6 * bias_sd)


def test_random_preset_via_simulate_differs_from_table1():
    sim = simulator.simulate(preset="adis16405-random", sensor="mag", seed=3, samples=1)
    assert not np.allclose(model.to_vector(sim.truth["mag"]), model.to_vector(simulator.table1_params("mag")))


def test_params_override_the_preset():
    p = model.Params(0.01, 0.0, 0.0, [1.1, 1.0, 1.0], [5.0, 0.0, 0.0])
    sim = simulator.simulate(sensor="mag", params={"mag": p}, samples=1)
    np.testing.assert_array_equal(model.to_vector(sim.truth["mag"]), model.to_vector(p))


# --- protocols -------------------------------------------------------------------------------

def test_paper_protocol_counts():
    assert simulator.simulate(sensor="acc", protocol="paper", samples=1).acc.shape == (36, 3)
    assert simulator.simulate(sensor="mag", protocol="paper", samples=1).mag.shape == (21, 3)
    both = simulator.simulate(sensor="both", protocol="paper", samples=1)
    assert both.acc.shape == both.mag.shape == (36, 3)
    assert simulator.simulate(sensor="mag", protocol="paper", positions=30, samples=1).mag.shape == (30, 3)


@pytest.mark.parametrize("sensor, per_axis", [("acc", 12), ("mag", 7)])
def test_paper_protocol_rotates_about_each_axis_held_east(sensor, per_axis):
    sim = simulator.simulate(sensor=sensor, protocol="paper", samples=1, seed=1)
    C = simulator.rotation(sim.yaw_deg, sim.pitch_deg, sim.roll_deg)
    east = np.array([0.0, 1.0, 0.0])
    for k in range(3):  # positions k·n ... (k+1)·n − 1 turn about body axis k
        group = C[k * per_axis:(k + 1) * per_axis]
        assert np.all(angle_deg(group[:, :, k], east) < 12.0)  # a hand-turned fixture: a few degrees off
        # Gravity goes round the full circle in the body frame: every quadrant is visited.
        down_body = group[:, 2, :]  # third row of C = nav down in body coordinates
        others = [j for j in range(3) if j != k]
        phase = np.degrees(np.arctan2(down_body[:, others[1]], down_body[:, others[0]]))
        assert len(set(np.floor(np.mod(phase, 360.0) / 90.0).astype(int))) == 4


def test_heading_sweep_protocol():
    sim = simulator.simulate(sensor="both", protocol="heading-sweep", samples=1)
    assert sim.acc.shape == (64, 3)
    tilts = sorted({(round(p, 9), round(r, 9)) for p, r in zip(sim.pitch_deg, sim.roll_deg)})
    assert tilts == [(0.0, 0.0), (0.0, 20.0), (20.0, 0.0), (20.0, 20.0)]
    for p, r in tilts:
        sel = (np.abs(sim.pitch_deg - p) < 1e-9) & (np.abs(sim.roll_deg - r) < 1e-9)
        yaw = np.sort(sim.yaw_deg[sel])
        np.testing.assert_allclose(yaw, np.arange(16) * 22.5, atol=1e-9)


def test_random_protocol_and_positions():
    sim = simulator.simulate(sensor="acc", protocol="random", positions=50, samples=1)
    assert sim.acc.shape == (50, 3)
    assert simulator.simulate(sensor="acc", protocol="random", samples=1).acc.shape == (36, 3)
    # Random attitudes cover the sphere: gravity has both signs on every body axis.
    down = simulator.rotation(sim.yaw_deg, sim.pitch_deg, sim.roll_deg)[:, 2, :]
    assert np.all(down.max(axis=0) > 0.3) and np.all(down.min(axis=0) < -0.3)


def test_rotations_given_directly():
    C = simulator.rotation([10.0, 200.0], [5.0, -30.0], [0.0, 45.0])
    sim = simulator.simulate(sensor="mag", rotations=C, samples=1)
    np.testing.assert_allclose(sim.yaw_deg, [10.0, 200.0], atol=1e-12)
    np.testing.assert_allclose(sim.pitch_deg, [5.0, -30.0], atol=1e-12)
    np.testing.assert_allclose(sim.roll_deg, [0.0, 45.0], atol=1e-12)


@pytest.mark.parametrize("kw, problem", [
    (dict(protocol="paper", positions=31), "multiple of 3"),
    (dict(protocol="paper", positions=0), "at least 3"),
    (dict(protocol="paper", positions=-3), "at least 3"),
    (dict(protocol="random", positions=0), "at least 1"),
    (dict(protocol="random", positions=-2), "at least 1"),
    (dict(protocol="heading-sweep", positions=10), "fixed set of 64"),
    (dict(protocol="spiral"), "unknown protocol"),
    (dict(preset="adis16448"), "unknown preset"),
    (dict(sensor="gyro"), "unknown sensor"),
    (dict(samples=0), "at least 1"),
    (dict(axes="+X+X+Z"), "exactly once"),
])
def test_bad_arguments_raise_value_error(kw, problem):
    with pytest.raises(ValueError, match=problem):
        simulator.simulate(**kw)


# --- physics -------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", simulator.PRESETS)
@pytest.mark.parametrize("axes", ["+X+Y+Z", "+Z-Y+X"])
def test_true_params_restore_the_reference_magnitude(preset, axes):
    sim = simulator.simulate(preset=preset, sensor="both", protocol="random", positions=60, seed=2,
                             noise_sd=NO_NOISE, samples=3, axes=axes)
    for s in ("acc", "mag"):
        raw = getattr(sim, s)
        corrected = np.linalg.norm(np.asarray(model.apply(sim.truth[s], raw)), axis=1)
        np.testing.assert_allclose(corrected, sim.reference[s], rtol=0, atol=1e-9)
        assert np.max(np.abs(np.linalg.norm(raw, axis=1) - sim.reference[s])) > 1.0  # raw is off


def test_level_unit_facing_north_reads_the_field_and_minus_one_g():
    ident = {"acc": model.Params.identity(), "mag": model.Params.identity()}
    sim = simulator.simulate(sensor="both", rotations=simulator.rotation([0.0], [0.0], [0.0]), params=ident,
                             noise_sd=NO_NOISE, samples=1)
    np.testing.assert_allclose(sim.acc[0], [0.0, 0.0, -1000.0], atol=1e-12)  # specific force, z down
    np.testing.assert_allclose(sim.mag[0], sim.field.ned(), atol=1e-12)


def test_field_ned():
    f = simulator.Field(magnitude=500.0, inclination_deg=60.0, declination_deg=-5.0)
    v = f.ned()
    assert np.linalg.norm(v) == pytest.approx(500.0, rel=1e-14)
    assert math.degrees(math.asin(v[2] / 500.0)) == pytest.approx(60.0, abs=1e-12)  # positive down
    assert math.degrees(math.atan2(v[1], v[0])) == pytest.approx(-5.0, abs=1e-12)  # positive east
    d = simulator.Field()
    assert d.magnitude == 481.25


def test_rotation_and_euler():
    rng = np.random.default_rng(31)
    yaw, pitch, roll = rng.uniform(0, 360, 500), rng.uniform(-89, 89, 500), rng.uniform(-180, 180, 500)
    C = simulator.rotation(yaw, pitch, roll)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", C, C), np.broadcast_to(np.eye(3), C.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(C), 1.0, atol=1e-14)
    y2, p2, r2 = simulator.euler(C)
    np.testing.assert_allclose((y2 - yaw + 180) % 360 - 180, 0.0, atol=1e-9)
    np.testing.assert_allclose(p2, pitch, atol=1e-9)
    np.testing.assert_allclose((r2 - roll + 180) % 360 - 180, 0.0, atol=1e-9)
    # The sign conventions: yaw 90° points body x east; pitch up lifts body x; roll right
    # side down lowers body y (NED: z down).
    np.testing.assert_allclose(simulator.rotation(90.0, 0.0, 0.0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    assert (simulator.rotation(0.0, 30.0, 0.0) @ [1, 0, 0])[2] == pytest.approx(-0.5)
    assert (simulator.rotation(0.0, 0.0, 30.0) @ [0, 1, 0])[2] == pytest.approx(0.5)


def test_euler_yaw_in_0_360():
    y, _, _ = simulator.euler(simulator.rotation([-1e-15, 0.0, 359.999999], [0.0, 10.0, 0.0], [0.0, 0.0, 5.0]))
    assert np.all((y >= 0.0) & (y < 360.0)), y


# --- noise ---------------------------------------------------------------------------------

@pytest.mark.parametrize("samples", [4, 100])
def test_noise_of_the_position_means_is_sd_over_sqrt_k(samples):
    kw = dict(sensor="both", protocol="random", positions=300, seed=4, samples=samples)
    noisy = simulator.simulate(**kw)
    clean = simulator.simulate(noise_sd=NO_NOISE, **kw)  # the same seed draws the same attitudes
    np.testing.assert_array_equal(noisy.yaw_deg, clean.yaw_deg)
    for s, sd in (("acc", 9.0), ("mag", 1.25)):
        err = getattr(noisy, s) - getattr(clean, s)
        assert np.std(err) == pytest.approx(sd / math.sqrt(samples), rel=0.1), s
        assert abs(np.mean(err)) < 0.2 * sd / math.sqrt(samples)


def test_noise_sd_override():
    kw = dict(sensor="mag", protocol="random", positions=300, seed=4, samples=1)
    clean = simulator.simulate(noise_sd=NO_NOISE, **kw)
    noisy = simulator.simulate(noise_sd={"mag": 10.0}, **kw)
    assert noisy.noise_sd == {"mag": 10.0}
    assert np.std(noisy.mag - clean.mag) == pytest.approx(10.0, rel=0.1)


def test_per_sample_rows_average_to_the_means():
    kw = dict(sensor="both", protocol="paper", seed=7, samples=8)
    means = simulator.simulate(**kw)
    per = simulator.simulate(per_sample=True, **kw)
    m = means.acc.shape[0]
    assert per.acc.shape == (m * 8, 3) and per.mag.shape == (m * 8, 3)
    np.testing.assert_array_equal(per.position, np.repeat(np.arange(m), 8))
    for s in ("acc", "mag"):
        ids, avg, counts = io.group_mean(per.position, getattr(per, s))
        np.testing.assert_array_equal(ids, np.arange(m))
        assert np.all(counts == 8)
        np.testing.assert_allclose(avg, getattr(means, s), rtol=0, atol=1e-9)
        assert np.std(getattr(per, s)[::8] - getattr(means, s)) > 1.0  # single samples are noisier
    cols = per.columns()
    assert len(cols["yaw_deg"]) == m * 8
    np.testing.assert_array_equal(cols["yaw_deg"], np.repeat(means.yaw_deg, 8))


def test_columns():
    sim = simulator.simulate(sensor="acc", samples=1)
    cols = sim.columns()
    assert list(cols) == ["position", "acc_x", "acc_y", "acc_z", "yaw_deg", "pitch_deg", "roll_deg"]
    np.testing.assert_array_equal(np.stack([cols["acc_x"], cols["acc_y"], cols["acc_z"]], axis=1), sim.acc)
    both = simulator.simulate(sensor="both", samples=1).columns()
    assert [k for k in both if k.startswith("mag_")] == ["mag_x", "mag_y", "mag_z"]


# --- unmodelled errors ---------------------------------------------------------------------

def test_nonlinearity_changes_the_output_only_when_non_zero():
    kw = dict(sensor="both", protocol="random", positions=40, seed=8, noise_sd=NO_NOISE, samples=1)
    base = simulator.simulate(**kw)
    zero = simulator.simulate(nonlinearity=0.0, **kw)
    bent = simulator.simulate(nonlinearity=0.005, **kw)
    for s in ("acc", "mag"):
        np.testing.assert_array_equal(getattr(zero, s), getattr(base, s))
        err = np.linalg.norm(np.asarray(model.apply(bent.truth[s], getattr(bent, s))), axis=1) - bent.reference[s]
        # y + c·y|y|/|y_ref| on each axis: the magnitude is off by up to c·|y_ref|, and the
        # nine-parameter model does not absorb it.
        assert 0.1 * 0.005 * bent.reference[s] < np.max(np.abs(err)) <= 0.005 * bent.reference[s] * 1.01


def test_triad_rotation_changes_the_output_only_when_non_zero():
    kw = dict(sensor="both", protocol="random", positions=40, seed=9, noise_sd=NO_NOISE, samples=1)
    base = simulator.simulate(**kw)
    zero = simulator.simulate(triad_rotation_deg=0.0, **kw)
    turned = simulator.simulate(triad_rotation_deg=2.0, **kw)
    np.testing.assert_array_equal(zero.mag, base.mag)
    np.testing.assert_array_equal(turned.acc, base.acc)  # only the magnetometer triad turns
    true_mag = np.asarray(model.apply(base.truth["mag"], base.mag))
    turned_mag = np.asarray(model.apply(turned.truth["mag"], turned.mag))
    np.testing.assert_allclose(np.linalg.norm(turned_mag, axis=1), 481.25, atol=1e-9)  # a rotation keeps |y|
    # One fixed rotation R (turned = R · true) by the stated angle.
    X, *_ = np.linalg.lstsq(true_mag, turned_mag, rcond=None)
    R = X.T
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-10)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-10)
    assert math.degrees(math.acos((np.trace(R) - 1.0) / 2.0)) == pytest.approx(2.0, abs=1e-7)
    assert np.all(angle_deg(true_mag, turned_mag) <= 2.0 + 1e-9)
