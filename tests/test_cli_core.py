"""The core command line: `jaxcal simulate`, `jaxcal heading`, help, and every error path
(exit code 2, one line on stderr, no traceback)."""

import csv
import io as stdio
import json
import pathlib

import numpy as np
import pytest

from jaxcal import cli
from jaxcal.apps import heading
from jaxcal.files import io
from jaxcal.core import model
from jaxcal.sim import simulator

NO_NOISE = {"acc": 0.0, "mag": 0.0}


def wrap180(deg):
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def read_csv_text(text):
    """(header, rows of strings) of CSV text."""
    rows = list(csv.reader(stdio.StringIO(text)))
    return rows[0], rows[1:]


def column(text, name):
    header, rows = read_csv_text(text)
    i = header.index(name)
    return np.array([float(r[i]) for r in rows])


def assert_usage_error(code, out, err, command, *fragments):
    """Exit 2, nothing on stdout, exactly one line on stderr naming the problem, no traceback.
    `command` None: the message comes from the top-level parser (`jaxcal: error: ...`)."""
    assert code == 2, (code, out, err)
    assert out == ""
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    prog = "jaxcal" if command is None else f"jaxcal {command}"
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def cal_record(sim, s):
    """A calibration JSON holding the simulator's true parameters of sensor `s`."""
    return io.calibration_record(sensor=s, units=io.SENSOR_UNITS[s], reference=sim.reference[s], method="truth",
                                 params=model.to_dict(sim.truth[s]), sigma_before=0.0, sigma_after=0.0,
                                 rmse_before=0.0, rmse_after=0.0, converged=True, iterations=0,
                                 n_positions=sim.acc.shape[0])


@pytest.fixture
def sweep(tmp_path, write_columns):
    """A noise-free heading-sweep session (Table I errors) and calibration JSONs of its true
    parameters, for sensor axes `axes`. Returns (csv path, acc json, mag json, sim)."""

    def make(axes="+X+Y+Z", drop_position=False):
        sim = simulator.simulate(sensor="both", protocol="heading-sweep", noise_sd=NO_NOISE, samples=1, axes=axes)
        cols = sim.columns()
        if drop_position:
            del cols["position"]
        tag = axes.replace("+", "p").replace("-", "m")
        path = write_columns(f"sweep_{tag}.csv", cols)
        paths = []
        for s in ("acc", "mag"):
            p = tmp_path / f"{s}_{tag}.json"
            io.save_json(p, cal_record(sim, s))
            paths.append(p)
        return path, paths[0], paths[1], sim

    return make


# --- help and usage -----------------------------------------------------------------------

def test_top_level_help(run_cli):
    code, out, err = run_cli("--help")
    assert code == 0
    for name in ("simulate", "heading", "calibrate", "demo"):
        assert name in out


@pytest.mark.parametrize("command", cli.COMMANDS)
def test_each_subcommand_has_help(run_cli, command):
    code, out, err = run_cli(command, "--help")
    assert code == 0 and out.startswith("usage: jaxcal " + command), (code, out[:200], err)


def test_version(run_cli):
    code, out, _ = run_cli("--version")
    assert code == 0 and out.startswith("jaxcal ")


def test_no_command_is_a_usage_error(run_cli):
    code, out, err = run_cli()
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err


# --- simulate --------------------------------------------------------------------------------

@pytest.mark.parametrize("sensor, n", [("acc", 36), ("mag", 21), ("both", 36)])
def test_simulate_writes_the_api_session_and_the_truth(run_cli, tmp_path, sensor, n):
    out_csv, truth = tmp_path / "s.csv", tmp_path / "t.json"
    code, out, err = run_cli("simulate", "--sensor", sensor, "--seed", 11, "--out", out_csv, "--truth", truth)
    assert code == 0, err
    assert f"{n} positions x 100 samples" in out
    table = io.read_table(out_csv)
    sensors = ("acc", "mag") if sensor == "both" else (sensor,)
    want = ["position"] + [f"{s}_{a}" for s in sensors for a in "xyz"] + ["yaw_deg", "pitch_deg", "roll_deg"]
    assert table.header == want
    assert len(table.rows) == n
    sim = simulator.simulate(sensor=sensor, seed=11)  # the CLI is the Python API, digit for digit
    for s in sensors:
        np.testing.assert_array_equal(table.numeric([f"{s}_x", f"{s}_y", f"{s}_z"]), getattr(sim, s))
    rec = json.loads(truth.read_text())
    assert rec["format"] == "jaxcal.truth" and rec["seed"] == 11 and rec["preset"] == "adis16405-table1"
    assert set(rec["sensors"]) == set(sensors)
    for s in sensors:
        assert rec["sensors"][s]["params"] == pytest.approx(simulator.TABLE1[s], rel=1e-12, abs=1e-15)
        assert rec["sensors"][s]["reference"] == {"acc": 1000.0, "mag": 481.25}[s]
    assert rec["field"]["magnitude_mG"] == 481.25


@pytest.mark.parametrize("form", ["separate", "equals"])
def test_simulate_axes_starting_with_minus(run_cli, tmp_path, form):
    # `--axes -Y+X+Z` must not be taken for an option.
    out_csv = tmp_path / "s.csv"
    axes = ["--axes", "-Y+X+Z"] if form == "separate" else ["--axes=-Y+X+Z"]
    code, out, err = run_cli("simulate", "--sensor", "acc", *axes, "--samples", 1, "--out", out_csv)
    assert code == 0, err
    want = simulator.simulate(sensor="acc", axes="-Y+X+Z", samples=1).acc
    np.testing.assert_array_equal(io.read_table(out_csv).numeric(["acc_x", "acc_y", "acc_z"]), want)
    assert not np.allclose(want, simulator.simulate(sensor="acc", samples=1).acc)


def test_simulate_random_preset_truth_follows_the_seed(run_cli, tmp_path):
    recs = []
    for seed in (3, 3, 4):
        truth = tmp_path / f"t{seed}.json"
        code, _, err = run_cli("simulate", "--preset", "adis16405-random", "--seed", seed, "--samples", 1,
                               "--out", tmp_path / "s.csv", "--truth", truth)
        assert code == 0, err
        recs.append(json.loads(truth.read_text())["sensors"]["mag"]["params"])
    assert recs[0] == recs[1] != recs[2]
    want = model.to_dict(simulator.simulate(preset="adis16405-random", seed=3, samples=1).truth["mag"])
    assert recs[0] == pytest.approx(want, rel=1e-15)


def test_simulate_per_sample_groups_back_to_the_means(run_cli, tmp_path):
    out_csv = tmp_path / "s.csv"
    code, out, err = run_cli("simulate", "--sensor", "acc", "--protocol", "random", "--positions", 12,
                             "--samples", 5, "--per-sample", "--seed", 2, "--out", out_csv)
    assert code == 0, err
    assert "12 positions x 5 samples" in out
    assert len(io.read_table(out_csv).rows) == 60
    pos = io.read_positions(out_csv)
    assert pos.sensor == "acc" and pos.xyz.shape == (12, 3) and np.all(pos.samples_per_position == 5)
    means = simulator.simulate(sensor="acc", protocol="random", positions=12, samples=5, seed=2).acc
    np.testing.assert_allclose(pos.xyz, means, rtol=0, atol=1e-9)


def test_simulate_heading_sweep_then_uncalibrated_heading(run_cli, tmp_path):
    out_csv = tmp_path / "hs.csv"
    code, _, err = run_cli("simulate", "--sensor", "both", "--protocol", "heading-sweep", "--out", out_csv)
    assert code == 0, err
    code, out, err = run_cli("heading", out_csv, "--uncalibrated", "--declination", 3)
    assert code == 0, err
    header, rows = read_csv_text(out)
    assert header == ["position", "pitch_deg", "roll_deg", "heading_deg"] and len(rows) == 64
    # Position ids come back as they were written (0, 1, ...), not as 0.0, 1.0, ...
    assert [r[0] for r in rows] == [str(i) for i in range(64)]
    yaw = io.read_table(out_csv).numeric(["yaw_deg"])[:, 0]
    err_deg = wrap180(column(out, "heading_deg") - yaw)
    # Uncalibrated Table I errors cost a degree or two (Table II: 1.3-2.0 deg rms).
    assert 0.5 < np.sqrt(np.mean(err_deg**2)) < 5.0
    # The CLI is the Python API on the raw readings.
    acc, mag, _, _ = io.read_pairs(out_csv)
    _, _, psi = heading.attitude(acc, mag, declination_deg=3.0)
    np.testing.assert_allclose(column(out, "heading_deg"), psi, rtol=0, atol=1e-9)


# --- heading ---------------------------------------------------------------------------------

def test_heading_with_true_calibration_equals_truth(run_cli, sweep):
    path, acc_cal, mag_cal, sim = sweep()
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--declination", 3)
    assert code == 0, err
    assert err == ""
    np.testing.assert_allclose(column(out, "pitch_deg"), sim.pitch_deg, rtol=0, atol=1e-9)
    np.testing.assert_allclose(wrap180(column(out, "roll_deg") - sim.roll_deg), 0.0, atol=1e-9)
    np.testing.assert_allclose(wrap180(column(out, "heading_deg") - sim.yaw_deg), 0.0, atol=1e-9)
    # Without calibration the same file is off.
    code, out, _ = run_cli("heading", path, "--uncalibrated", "--declination", 3)
    assert np.sqrt(np.mean(wrap180(column(out, "heading_deg") - sim.yaw_deg) ** 2)) > 0.3


def test_heading_convention_paper(run_cli, sweep):
    path, acc_cal, mag_cal, sim = sweep(axes=heading.PAPER_AXES)
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--declination", 3,
                             "--convention", "paper")
    assert code == 0, err
    np.testing.assert_allclose(wrap180(column(out, "heading_deg") - sim.yaw_deg), 0.0, atol=1e-9)
    np.testing.assert_allclose(column(out, "pitch_deg"), sim.pitch_deg, rtol=0, atol=1e-9)
    code, out_axes, _ = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--declination", 3,
                                "--axes", heading.PAPER_AXES)
    np.testing.assert_allclose(wrap180(column(out_axes, "heading_deg") - column(out, "heading_deg")), 0.0, atol=1e-9)
    code, out_ned, _ = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--declination", 3)
    assert np.sqrt(np.mean(wrap180(column(out_ned, "heading_deg") - sim.yaw_deg) ** 2)) > 30.0


def test_heading_axes(run_cli, sweep):
    path, acc_cal, mag_cal, sim = sweep(axes="-Y+X+Z")
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--declination", 3,
                             "--axes", "-Y+X+Z")
    assert code == 0, err
    np.testing.assert_allclose(wrap180(column(out, "heading_deg") - sim.yaw_deg), 0.0, atol=1e-9)
    np.testing.assert_allclose(wrap180(column(out, "roll_deg") - sim.roll_deg), 0.0, atol=1e-9)
    code, out, _ = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--declination", 3)
    assert np.sqrt(np.mean(wrap180(column(out, "heading_deg") - sim.yaw_deg) ** 2)) > 30.0


def test_heading_declination_adds_east_positive(run_cli, sweep):
    path, acc_cal, mag_cal, sim = sweep()
    base = [path, "--acc-cal", acc_cal, "--mag-cal", mag_cal]
    _, out0, _ = run_cli("heading", *base)
    _, out_e, _ = run_cli("heading", *base, "--declination", 10)
    _, out_w, _ = run_cli("heading", *base, "--declination=-7.5")
    h0 = column(out0, "heading_deg")
    np.testing.assert_allclose(wrap180(column(out_e, "heading_deg") - (h0 + 10.0)), 0.0, atol=1e-9)
    np.testing.assert_allclose(wrap180(column(out_w, "heading_deg") - (h0 - 7.5)), 0.0, atol=1e-9)
    # The simulated field is 3 deg east: without --declination the magnetic heading is yaw − 3.
    np.testing.assert_allclose(wrap180(h0 - (sim.yaw_deg - 3.0)), 0.0, atol=1e-9)
    for out in (out0, out_e, out_w):
        h = column(out, "heading_deg")
        assert np.all((h >= 0.0) & (h < 360.0))


def test_heading_out_file(run_cli, sweep, tmp_path):
    path, acc_cal, mag_cal, _ = sweep()
    _, to_stdout, _ = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal)
    out_csv = tmp_path / "h.csv"
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--out", out_csv)
    assert code == 0, err
    assert "pitch_deg" not in out  # the table went to the file
    assert out_csv.read_text().splitlines() == to_stdout.splitlines()


def test_heading_one_row_per_input_row_without_positions(run_cli, sweep):
    path, acc_cal, mag_cal, sim = sweep(drop_position=True)
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--declination", 3)
    assert code == 0, err
    header, rows = read_csv_text(out)
    assert header == ["pitch_deg", "roll_deg", "heading_deg"] and len(rows) == 64
    np.testing.assert_allclose(wrap180(column(out, "heading_deg") - sim.yaw_deg), 0.0, atol=1e-9)


def test_heading_averages_positions(run_cli, write_text):
    text = ("position,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n"
            "7,0,0,-1000,0,-190,400\n" "7,0,0,-1000,0,-210,400\n" "3,0,0,-1000,200,0,400\n")
    code, out, err = run_cli("heading", write_text("p.csv", text), "--uncalibrated")
    assert code == 0, err
    header, rows = read_csv_text(out)
    assert [r[0] for r in rows] == ["7", "3"]
    np.testing.assert_allclose(column(out, "heading_deg"), [90.0, 0.0], atol=1e-12)


def test_heading_with_one_calibration_warns(run_cli, sweep):
    path, acc_cal, mag_cal, _ = sweep()
    code, out, err = run_cli("heading", path, "--mag-cal", mag_cal)
    assert code == 0
    assert "warning: no accelerometer calibration given" in err
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal)
    assert code == 0 and "warning: no magnetometer calibration given" in err


def test_heading_degenerate_row_warns_and_gives_nan(run_cli, write_text):
    text = ("acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n"
            "0,0,-1000,200,0,400\n" "0,0,-1000,0,0,480\n" "0,0,-1000,0,-200,400\n")
    code, out, err = run_cli("heading", write_text("d.csv", text), "--uncalibrated")
    assert code == 0
    assert "warning: heading undefined for 1 row(s) (1)" in err and "Traceback" not in err
    h = column(out, "heading_deg")
    assert np.isnan(h[1]) and h[0] == pytest.approx(0.0, abs=1e-12) and h[2] == pytest.approx(90.0, abs=1e-12)


def test_heading_nan_row_and_drop_invalid(run_cli, write_text):
    text = ("acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n"
            "0,0,-1000,200,0,400\n" "0,nan,-1000,200,0,400\n" "0,0,-1000,0,-200,400\n")
    path = write_text("n.csv", text)
    code, out, err = run_cli("heading", path, "--uncalibrated")
    assert_usage_error(code, out, err, "heading", "line 3 has a NaN", "--drop-invalid")
    code, out, err = run_cli("heading", path, "--uncalibrated", "--drop-invalid")
    assert code == 0
    assert "1 invalid row(s) left out" in err
    h = column(out, "heading_deg")
    assert len(h) == 3 and np.isnan(h[1]) and h[2] == pytest.approx(90.0, abs=1e-12)


# --- heading: error paths -----------------------------------------------------------------

def test_heading_missing_file(run_cli, tmp_path):
    code, out, err = run_cli("heading", tmp_path / "none.csv", "--uncalibrated")
    assert_usage_error(code, out, err, "heading", "none.csv: no such file")


def test_heading_bad_axes(run_cli, sweep):
    path, *_ = sweep()
    code, out, err = run_cli("heading", path, "--uncalibrated", "--axes", "+X+X+Z")
    assert_usage_error(code, out, err, "heading", "'+X+X+Z'", "exactly once")
    code, out, err = run_cli("heading", path, "--uncalibrated", "--axes", "-X+Y+Z")
    assert_usage_error(code, out, err, "heading", "reflection")


def test_heading_uncalibrated_and_a_cal_file(run_cli, sweep):
    path, acc_cal, _, _ = sweep()
    code, out, err = run_cli("heading", path, "--uncalibrated", "--acc-cal", acc_cal)
    assert_usage_error(code, out, err, "heading", "--uncalibrated or calibration files, not both")


def test_heading_neither_cal_nor_uncalibrated(run_cli, sweep):
    path, *_ = sweep()
    code, out, err = run_cli("heading", path)
    assert_usage_error(code, out, err, "heading", "--acc-cal", "--mag-cal", "--uncalibrated")


def test_heading_cal_of_the_wrong_sensor(run_cli, sweep):
    path, acc_cal, mag_cal, _ = sweep()
    code, out, err = run_cli("heading", path, "--acc-cal", mag_cal, "--mag-cal", acc_cal)
    assert_usage_error(code, out, err, "heading", "calibration of sensor 'mag'", "given for acc")


def test_heading_cal_in_the_wrong_units(run_cli, sweep, tmp_path):
    path, acc_cal, mag_cal, _ = sweep()
    rec = json.loads(acc_cal.read_text())
    rec["units"] = "m/s^2"
    bad = tmp_path / "acc_ms2.json"
    bad.write_text(json.dumps(rec))
    code, out, err = run_cli("heading", path, "--acc-cal", bad, "--mag-cal", mag_cal)
    assert_usage_error(code, out, err, "heading", "is in m/s^2", "acc_* columns are in mg")


def test_heading_cal_with_a_missing_key(run_cli, sweep, tmp_path):
    path, acc_cal, mag_cal, _ = sweep()
    rec = json.loads(mag_cal.read_text())
    del rec["params"]["alpha_zy_deg"]
    bad = tmp_path / "mag_bad.json"
    bad.write_text(json.dumps(rec))
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", bad)
    assert_usage_error(code, out, err, "heading", "params lack alpha_zy_deg")


def test_heading_cal_file_missing(run_cli, sweep, tmp_path):
    path, acc_cal, _, _ = sweep()
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", tmp_path / "nope.json")
    assert_usage_error(code, out, err, "heading", "nope.json: no such file")


def test_heading_file_without_mag_columns(run_cli, write_text):
    path = write_text("a.csv", "acc_x,acc_y,acc_z\n0,0,-1000\n")
    code, out, err = run_cli("heading", path, "--uncalibrated")
    assert_usage_error(code, out, err, "heading", "heading needs columns mag_x, mag_y, mag_z")


@pytest.mark.parametrize("args, fragment", [
    (["--declination", "abc"], "--declination"),
    (["--axes", "-Y+X+Z", "--convention", "paper"], "not allowed with"),
    (["--convention", "enu"], "invalid choice"),
])
def test_heading_bad_argparse_input(run_cli, sweep, args, fragment):
    path, *_ = sweep()
    code, out, err = run_cli("heading", path, "--uncalibrated", *args)
    assert_usage_error(code, out, err, "heading", fragment)


def test_heading_unknown_option(run_cli, sweep):
    path, *_ = sweep()
    code, out, err = run_cli("heading", path, "--uncalibrated", "--bogus")
    assert_usage_error(code, out, err, None, "unrecognized arguments: --bogus")


def test_heading_without_a_file_argument(run_cli):
    code, out, err = run_cli("heading", "--uncalibrated")
    assert_usage_error(code, out, err, "heading", "required")


# --- simulate: error paths ----------------------------------------------------------------

@pytest.mark.parametrize("args, fragment", [
    (["--protocol", "heading-sweep", "--positions", "10"], "fixed set of 64"),
    (["--protocol", "paper", "--positions", "31"], "multiple of 3"),
    (["--protocol", "paper", "--positions", "-3"], "at least 3"),
    (["--protocol", "random", "--positions", "0"], "at least 1"),
    (["--samples", "0"], "at least 1"),
    (["--axes", "XYZ"], "not of the form"),
])
def test_simulate_bad_values(run_cli, tmp_path, args, fragment):
    code, out, err = run_cli("simulate", *args, "--out", tmp_path / "s.csv")
    assert_usage_error(code, out, err, "simulate", fragment)
    assert not (tmp_path / "s.csv").exists()


@pytest.mark.parametrize("args, fragment", [
    (["--protocol", "spiral"], "invalid choice"),
    (["--sensor", "gyro"], "invalid choice"),
    (["--seed", "x"], "invalid int value"),
    ([], "--out"),
])
def test_simulate_bad_argparse_input(run_cli, tmp_path, args, fragment):
    out_args = [] if not args else ["--out", tmp_path / "s.csv"]
    code, out, err = run_cli("simulate", *args, *out_args)
    assert_usage_error(code, out, err, "simulate", fragment)


def test_simulate_out_into_a_missing_directory(run_cli, tmp_path):
    code, out, err = run_cli("simulate", "--out", tmp_path / "no" / "such" / "dir" / "s.csv")
    assert_usage_error(code, out, err, "simulate", "No such file or directory")


# --- the installed console script -------------------------------------------------------------

def test_console_script_smoke(run_console, sweep, tmp_path):
    # One JAX start-up per subprocess costs seconds: the input file comes from the Python API.
    path, acc_cal, mag_cal, sim = sweep(axes="-Y+X+Z")
    r = run_console("heading", path, "--acc-cal", acc_cal, "--mag-cal", mag_cal, "--axes", "-Y+X+Z",
                    "--declination", 3, "--out", "h.csv")
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and r.stderr == ""
    header, rows = read_csv_text((tmp_path / "h.csv").read_text())
    assert header == ["position", "pitch_deg", "roll_deg", "heading_deg"] and len(rows) == 64
    h = np.array([float(r[3]) for r in rows])
    np.testing.assert_allclose(wrap180(h - sim.yaw_deg), 0.0, atol=1e-9)


def test_console_script_error_has_no_traceback(run_console):
    r = run_console("heading", "missing.csv", "--uncalibrated")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == ["jaxcal heading: error: missing.csv: no such file"]


def test_a_reader_that_leaves_early_ends_the_command_quietly(write_columns, tmp_path):
    """`jaxcal heading ... | head -1`: the reader closes the pipe after one line; the command
    ends with 0 and says nothing on stderr (no "Broken pipe" error)."""
    import shutil
    import subprocess

    from conftest import HANG_GUARD_S

    rng = np.random.default_rng(0)
    n = 6000  # more output than a pipe buffers, so the writer meets the closed pipe
    acc = rng.normal(size=(n, 3)) + [0, 0, -1000.0]
    mag = rng.normal(size=(n, 3)) + [200.0, 0, 400.0]
    path = write_columns("many.csv", {f"{s}_{a}": v[:, i] for s, v in (("acc", acc), ("mag", mag))
                                      for i, a in enumerate("xyz")})
    exe = shutil.which("jaxcal") or pytest.fail("the jaxcal console script is not installed")
    proc = subprocess.Popen([exe, "heading", str(path), "--uncalibrated"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    assert proc.stdout.readline().startswith("pitch_deg")
    proc.stdout.close()
    _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 0 and "Broken pipe" not in err and "Error" not in err, err


def test_a_calibration_that_names_no_sensor_needs_force_for_heading(run_cli, sweep, write_columns, tmp_path):
    """A JSON from an x,y,z file (`sensor` null) taken as --acc-cal once gave a heading of
    357.7 deg instead of 0.27: it is refused unless --force says it is that sensor's."""
    path, acc_cal, mag_cal, sim = sweep()
    rec = json.loads(open(acc_cal).read())
    rec["sensor"], rec["units"] = None, None
    anon = tmp_path / "anon.json"
    anon.write_text(json.dumps(rec))
    code, out, err = run_cli("heading", path, "--acc-cal", anon, "--mag-cal", mag_cal)
    assert code == 2 and "names no sensor" in err and "--force" in err
    code, out, err = run_cli("heading", path, "--acc-cal", anon, "--mag-cal", mag_cal, "--force")
    assert code == 0, err
    rec = json.loads(pathlib.Path(mag_cal).read_text())
    rec["sensor"], rec["units"] = None, None
    anon_mag = tmp_path / "anon_mag.json"
    anon_mag.write_text(json.dumps(rec))
    code, out, err = run_cli("heading", path, "--acc-cal", acc_cal, "--mag-cal", anon_mag)
    assert code == 2 and "cannot be checked to be the mag calibration" in err and "--force" in err, err


def test_swapped_acc_and_mag_columns_are_warned(run_cli, write_columns, tmp_path):
    """acc_z and mag_z swapped once calibrated silently (RMSE 35 mg): the angle between
    gravity and the field of a paired file then varies far beyond noise, and both
    calibrate and heading say so; the sound file gives no such warning."""
    sim = simulator.simulate(preset="adis16405-table1", sensor="both", protocol="paper", seed=1)
    cols = {f"{s}_{a}": getattr(sim, s)[:, i] for s in ("acc", "mag") for i, a in enumerate("xyz")}
    good = write_columns("good.csv", cols)
    code, _, err = run_cli("calibrate", good, "--sensor", "acc", "--reference", 1000, "--json", tmp_path / "acc.json")
    assert code == 0 and "angle between gravity and the field" not in err, err
    code, _, err = run_cli("calibrate", good, "--sensor", "mag", "--reference", 481.25, "--json", tmp_path / "mag.json")
    assert code == 0 and "angle between gravity and the field" not in err, err
    cals = ("--acc-cal", tmp_path / "acc.json", "--mag-cal", tmp_path / "mag.json")
    code, _, err = run_cli("heading", good, *cals)
    assert code == 0 and "angle between gravity and the field" not in err, err
    cols["acc_z"], cols["mag_z"] = cols["mag_z"], cols["acc_z"]
    bad = write_columns("swapped.csv", cols)
    code, _, err = run_cli("calibrate", bad, "--sensor", "acc", "--reference", 1000)
    assert "angle between gravity and the field varies by" in err and "swapped" in err, err
    code, _, err = run_cli("heading", bad, *cals)
    assert code == 0 and "angle between gravity and the field varies by" in err and "swapped" in err, err


def test_a_position_whose_field_is_bent_is_flagged_by_its_field_gravity_angle(run_cli, write_columns, tmp_path):
    """Iron near one position of a paired file turns the field there without changing its
    norm: the norm test cannot see it; the field–gravity angle flags that one position (in
    the warning, the summary and the JSON), and the sound file flags none."""
    sim = simulator.simulate(preset="adis16405-table1", sensor="both", protocol="paper", seed=1)
    cols = {f"{s}_{a}": getattr(sim, s)[:, i].copy() for s in ("acc", "mag") for i, a in enumerate("xyz")}
    good = write_columns("good.csv", cols)
    code, out, err = run_cli("calibrate", good, "--sensor", "mag", "--reference", 481.25, "--json", tmp_path / "g.json")
    assert code == 0 and "field–gravity angle" not in err + out, err
    assert json.loads((tmp_path / "g.json").read_text())["diagnostics"]["outliers"] == []
    m = sim.mag[7]
    axis = np.cross(m, sim.acc[7])
    axis /= np.linalg.norm(axis)
    t = np.radians(3.0)  # Rodrigues: m turned by 3 degrees about an axis normal to it, norm kept
    bent = m * np.cos(t) + np.cross(axis, m) * np.sin(t)
    for i, a in enumerate("xyz"):
        cols[f"mag_{a}"][7] = bent[i]
    path = write_columns("bent.csv", cols)
    code, out, err = run_cli("calibrate", path, "--sensor", "mag", "--reference", 481.25, "--json", tmp_path / "b.json")
    assert code == 0, err
    assert "1 position(s) with the field–gravity angle off: 7" in err, err
    assert "outlier: position 7 (field–gravity angle" in out, out
    flagged = json.loads((tmp_path / "b.json").read_text())["diagnostics"]["outliers"]
    assert [o["position"] for o in flagged] == [7] and "robust sd" in flagged[0]["reason"]
