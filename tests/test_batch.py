"""Batch calibration (issue 5): the batch equals `calibrate` unit by unit for every method,
padded units equal unpadded ones, bad units are flagged without touching the others, the
three input formats, the QA flags, the Dask path, sharding over two devices, and the CLI.

Compiling is most of this file's time: the tests share chunk shapes ((8, 36, 3) for LM) so
that one compiled program serves most of them."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import HANG_GUARD_S

import jaxcal
from jaxcal.apps import batch
from jaxcal.core import model
from jaxcal.sim import simulator
from jaxcal.apps.batch import FLAGS, QA, calibrate_batch, pad_units, read_batch
from jaxcal.files.io import load_calibration, read_positions, write_csv

from jaxcal.core.engines import ENGINES

from _problems import engine_for, engines_quick_first, normalised, poorly_conditioned

HEADER = ("unit,method,converged,reason,sigma_before,sigma_after,rmse_before,rmse_after,alpha_yx_deg,"
          "alpha_zx_deg,alpha_zy_deg,sf_x,sf_y,sf_z,b_x,b_y,b_z,n_positions,flags").split(",")


def _acc(seed, **kw):
    return simulator.simulate(preset="adis16405-random", sensor="acc", seed=seed, **kw).acc


def _mag(seed):
    return simulator.simulate(preset="adis16405-random", sensor="mag", seed=seed).mag  # 21 positions


def _single(y, ref, method, mode="default"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # coverage notes on 21 positions
        return jaxcal.calibrate(y, ref, method=engine_for(method, mode))


# --- batch == calibrate ------------------------------------------------------------------

#: Agreement with `calibrate`, in normalised parameters. LM, GN, Dogleg, BFGS and the
#: ellipsoid fit run on the compressed problem, whose ten residuals do not depend on how the
#: rows are padded (measured: 2.7e-12 for LM, ≤ 4.4e-16 for the others); default Thin-Shell
#: ends with Gauss–Newton steps (`thinshell.finish`): ≤ 2.2e-16 over 260 units. The faithful
#: mode (the search as printed, no finish) compares σ values only: even about a fixed point
#: (`model.sigma_about`, rounding ε of σ) they place a flat minimum to ~√ε of the
#: parameters, and the batched and single-unit programs round differently (XLA contracts
#: a·b + c into FMAs where it fuses them, and sums in a shape-dependent order), so they land
#: at different points of that ball: over 260 units (160 mag, 100 acc) a median 7e-12, all
#: but one within 1e-10, that one at 1.3e-10 (with `model.sigma`, 20 units: median 6e-11,
#: max 2.3e-10). These five are within it.
TOL = {"lm": 1e-10, "gn": 1e-10, "dogleg": 1e-10, "ellipsoid": 1e-10, "bfgs": 1e-10, "thinshell": 1e-10,
       "faithful": 1e-10}


@pytest.fixture(scope="module")
def padded_units():
    """Five magnetometer units of 21 positions (|F| = 481.25 mG) inside an (5, 36, 3) batch:
    each unit's rows at 21 random slots (in order), the other 15 NaN and masked out."""
    rng = np.random.default_rng(5)
    ys = [_mag(s) for s in (3, 4, 5, 6, 7)]
    y = np.full((5, 36, 3), np.nan)
    mask = np.zeros((5, 36), bool)
    for i, a in enumerate(ys):
        slots = np.sort(rng.choice(36, size=21, replace=False))
        y[i, slots], mask[i, slots] = a, True
    return ys, y, mask


@pytest.mark.parametrize("method", engines_quick_first(["lm", "gn", "dogleg", "bfgs", "ellipsoid", "thinshell", "faithful"]))
def test_batch_equals_calibrate_and_masked_rows_are_ignored(padded_units, method):
    """Each padded unit of the batch against `calibrate` on its 21 positions alone: the batch
    computes what `calibrate` computes, and the masked (NaN) rows change nothing."""
    ys, y, mask = padded_units
    ref = 481.25
    mode = "faithful" if method == "faithful" else "default"
    m = "thinshell" if method == "faithful" else method
    r = calibrate_batch(y, ref, mask=mask, method=engine_for(m, mode))
    singles = [_single(a, ref, m, mode) for a in ys]
    v = np.array([model.to_vector(c.params) for c in singles])
    diff = np.abs(normalised(r.vector, ref) - normalised(v, ref))
    assert diff.max() <= TOL[method], diff.max(axis=1)
    for k in ("sigma_before", "sigma_after", "rmse_before", "rmse_after"):
        np.testing.assert_allclose(getattr(r, k), [getattr(c, k) for c in singles], rtol=1e-10, err_msg=k)
    assert list(r.n_positions) == [21] * 5
    assert list(r.converged) == [c.converged for c in singles]
    assert list(r.reasons()) == [c.reason for c in singles]
    # The per-unit JSON is calibrate's JSON (plus unit and flags).
    for i in (0, 3):
        a = r.record(i, sensor="mag", units="mG")
        b = singles[i].to_json(sensor="mag", units="mG", unit=str(i), flags=r.flag_names(i))
        assert a.keys() == b.keys()
        same = [k for k in a if not isinstance(a[k], (float, dict)) and k != "iterations"]
        assert {k: a[k] for k in same} == {k: b[k] for k in same}
        assert a["diagnostics"]["coverage_after"] == b["diagnostics"]["coverage_after"]
        assert a["diagnostics"]["warnings"] == b["diagnostics"]["warnings"]
        np.testing.assert_allclose(a["crb_sd"]["b_x"], b["crb_sd"]["b_x"], rtol=1e-6)


@pytest.mark.parametrize("method", engines_quick_first(["lm", "thinshell"]))
def test_batch_equals_calibrate_on_poorly_conditioned_units(method):
    """Where Σ r² is flat (±40° caps, condition number ≈ 400), a last step whose gain is
    rounding noise was taken in one program and refused in the other (LM: 8e-9 apart on
    these seeds before `LevenbergMarquardt` took the step at the floor), and Thin-Shell's
    comparisons wandered 1e-8 (before `model.sigma_about` and `thinshell.finish`)."""
    seeds = (16, 22, 26, 27)
    ys = [poorly_conditioned(s).acc for s in seeds]
    r = calibrate_batch(np.stack(ys), 1000.0, method=method)
    singles = [_single(a, 1000.0, method) for a in ys]
    assert r.converged.all() and all(c.converged for c in singles)
    v = np.array([model.to_vector(c.params) for c in singles])
    diff = np.abs(normalised(r.vector, 1000.0) - normalised(v, 1000.0))
    assert diff.max() <= 1e-10, diff.max(axis=1)


def test_a_list_of_units_is_padded_and_a_unit_does_not_depend_on_its_neighbours():
    ys = [_acc(1), _mag(3)[:15], _acc(2)]
    r = calibrate_batch(ys, [1000.0, 481.25, 1000.0])  # a list: padded to 36, with a mask
    assert list(r.n_positions) == [36, 15, 36] and r.fitted.all()
    pair = calibrate_batch(np.stack([ys[0], ys[2]]), 1000.0)
    np.testing.assert_array_equal(pair.vector, r.vector[[0, 2]])  # bit for bit


# --- bad units ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def poisoned():
    """Three good accelerometer units among five bad ones (shape (8, 36, 3), LM)."""
    good = [_acc(s) for s in (21, 22, 23)]
    nan_row = _acc(24)
    nan_row[7, 1] = np.nan
    inf_row = _acc(25)
    inf_row[3, 0] = np.inf
    rng = np.random.default_rng(0)
    a = np.radians(rng.uniform(0, 360, 36))
    coplanar = np.column_stack([1000 * np.cos(a), 1000 * np.sin(a), np.full(36, 20.0)])  # one great circle
    wrong_units = _acc(26) / 1000  # in g, with the reference in mg
    units = [good[0], nan_row, good[1], coplanar, inf_row, good[2], wrong_units, _acc(27)[:5]]
    r = calibrate_batch(units, 1000.0, unit=[f"u{i}" for i in range(8)])
    return good, units, r


def test_poisoned_units_are_flagged_and_the_others_are_untouched(poisoned):
    good, units, r = poisoned
    assert [r.flag_names(i) for i in range(8)] == [
        [], ["nonfinite_input"], [], ["degenerate_geometry"], ["nonfinite_input"], [],
        ["reference_mismatch"], ["too_few_positions"]]
    clean = calibrate_batch(good, 1000.0)
    np.testing.assert_array_equal(r.vector[[0, 2, 5]], clean.vector)  # bit for bit
    # ... and they are what calibrate gives for them (unpadded units: LM to 1e-10).
    single = np.array([model.to_vector(_single(a, 1000.0, "lm").params) for a in good])
    assert np.abs(normalised(clean.vector - single, 1000.0)).max() <= 1e-10
    np.testing.assert_array_equal(r.sigma_after[[0, 2, 5]], clean.sigma_after)
    bad = [1, 3, 4, 6, 7]
    assert np.isnan(r.vector[bad]).all() and np.isnan(r.sigma_after[bad]).all()
    assert not r.converged[bad].any() and r.converged[[0, 2, 5]].all()
    assert np.isfinite(r.rmse_before[[1, 3, 6, 7]]).all()  # "before" still describes the data
    reasons = r.reasons()
    assert "NaN or infinite" in reasons[1]
    assert "one plane or one cone" in reasons[3]
    assert "g (gravity in g)" in reasons[6]  # the units hint of calibrate
    assert "5 valid position(s)" in reasons[7]
    with pytest.raises(ValueError, match="not fitted"):
        r.record(1)


def test_drop_invalid_skips_bad_rows_instead(poisoned):
    _, units, _ = poisoned
    r = calibrate_batch([units[0], units[1], units[4]], 1000.0, drop_invalid=True)
    assert list(r.flags) == [0, 0, 0] and list(r.n_positions) == [36, 35, 35]
    deleted = calibrate_batch([units[0], np.delete(units[1], 7, axis=0), np.delete(units[4], 3, axis=0)], 1000.0)
    assert np.abs(normalised(r.vector - deleted.vector, 1000.0)).max() <= 1e-10


def test_bad_reference_and_empty_unit():
    r = calibrate_batch([_acc(1), np.zeros((0, 3)), _acc(2)], [1000.0, 1000.0, -1.0])
    assert r.flag_names(0) == [] and r.flag_names(1) == ["too_few_positions"]
    assert r.flag_names(2) == ["reference_mismatch"] and "positive number" in r.reason(2)


# --- QA ----------------------------------------------------------------------------------

def test_qa_thresholds_flag_units(poisoned):
    _, _, r = poisoned
    ok = [0, 2, 5]
    rmse = r.rmse_after[ok]
    q = r.with_qa(QA(max_rmse=float(np.median(rmse))))
    flagged = [i for i in ok if "qa_max_rmse" in q.flag_names(i)]
    assert flagged == [i for i in ok if r.rmse_after[i] > np.median(rmse)] and len(flagged) == 1
    assert q.flag_names(1) == ["nonfinite_input"]  # refusals stay, QA does not apply to them
    q = r.with_qa(QA(max_sigma=0.0, max_condition=1.0, min_per_quadrant=100, max_angle_deg=0.0,
                     max_sf_deviation=0.0, max_bias=0.0))
    assert q.flag_names(0) == ["ill_conditioned", "weak_coverage", "qa_max_sigma", "qa_max_angle",
                               "qa_sf_range", "qa_max_bias"]
    none = r.with_qa(QA(max_condition=None, min_per_quadrant=None))
    assert [none.flag_names(i) for i in ok] == [[], [], []]
    assert list(r.with_qa(r.qa).flags) == list(r.flags)
    with pytest.raises(ValueError, match="max_rmse"):
        QA(max_rmse=-1.0)


def test_flag_names_are_documented():
    for name in FLAGS:
        assert f"`{name}`" in batch.__doc__
    assert set(batch.REFUSALS) < set(FLAGS)


# --- files -------------------------------------------------------------------------------

def _sample_rows(units, extra_noise=0.0):
    """A raw-sample CSV table (unit, position, acc_*): 3 samples per position, interleaved
    (`extra_noise`: sd in mg added to every sample)."""
    cols = {"unit": [], "position": [], "acc_x": [], "acc_y": [], "acc_z": []}
    for name, seed in units:
        s = simulator.simulate(preset="adis16405-random", sensor="acc", seed=seed, per_sample=True, samples=3)
        acc = s.acc + np.random.default_rng(seed).normal(scale=extra_noise, size=s.acc.shape)
        order = np.argsort(np.tile(np.arange(3), 36), kind="stable")  # sample-major: positions interleave
        cols["unit"] += [name] * len(order)
        cols["position"] += list(s.position[order])
        for k, a in zip("xyz", acc[order].T):
            cols[f"acc_{k}"] += list(a)
    return {k: np.array(v) for k, v in cols.items()}


def test_unit_column_csv_averages_positions_like_read_positions(write_columns, tmp_path):
    cols = _sample_rows([("SN-2", 31), ("SN-1", 32)])
    path = write_columns("units.csv", cols)
    inp = read_batch(path, "acc")
    assert list(inp.unit) == ["SN-2", "SN-1"] and inp.sensor == "acc" and inp.units == "mg"
    assert inp.positions.shape == (2, 36, 3) and inp.mask.all()
    for i, name in enumerate(inp.unit):
        rows = cols["unit"] == name
        one = write_columns(f"{name}.csv", {k: v[rows] for k, v in cols.items() if k != "unit"})
        np.testing.assert_array_equal(inp.positions[i], read_positions(one, "acc").xyz)


def test_directory_input_and_an_unreadable_file(tmp_path, run_cli):
    d = tmp_path / "units"
    d.mkdir()
    for i, seed in enumerate((41, 42)):
        write_csv(d / f"A{i}.csv", {"x": _acc(seed)[:, 0], "y": _acc(seed)[:, 1], "z": _acc(seed)[:, 2]})
    (d / "B0.csv").write_text("x,y,z\n1,2,oops\n")
    (d / "notes.txt").write_text("not a unit")
    inp = read_batch(d)
    assert list(inp.unit) == ["A0", "A1", "B0"] and list(inp.mask.sum(axis=1)) == [36, 36, 0]
    assert "not a number" in inp.errors[2]
    out = tmp_path / "r.csv"
    code, stdout, err = run_cli("batch", d, "--reference", 1000, "--out", out)
    assert code == 1, err
    rows = list(csv.DictReader(open(out)))
    assert [r["flags"] for r in rows] == ["", "", "unreadable_input"]
    assert "not a number" in rows[2]["reason"] and "3 units: 2 ok, 1 flagged" in stdout


def test_npz_input(tmp_path):
    y, mask = pad_units([_acc(1), _acc(2)[:20]])
    np.savez(tmp_path / "u.npz", positions=y, mask=mask, unit=np.array(["a", "b"]))
    inp = read_batch(tmp_path / "u.npz")
    np.testing.assert_array_equal(inp.mask, mask)
    assert list(inp.unit) == ["a", "b"] and np.array_equal(inp.positions[mask], y[mask])
    np.savez(tmp_path / "s.npz", acc=y[:, :20])
    inp = read_batch(tmp_path / "s.npz", "acc")
    assert inp.positions.shape == (2, 20, 3) and inp.mask.all() and list(inp.unit) == ["0", "1"]
    assert inp.units == "mg"


# --- CLI ---------------------------------------------------------------------------------

def test_cli_round_trip(write_columns, tmp_path, run_cli):
    cols = _sample_rows([("SN1", 51), ("SN2", 52), ("SN3", 53)])
    cols["acc_y"][cols["unit"] == "SN2"] = cols["acc_y"][cols["unit"] == "SN2"][0]  # a stuck axis
    path = write_columns("units.csv", cols)
    out, jd = tmp_path / "res.csv", tmp_path / "json"
    code, stdout, err = run_cli("batch", path, "--sensor", "acc", "--reference", 1000, "--out", out,
                                "--json-dir", jd, "--max-rmse", 50)
    assert code == 1, err  # SN2 is flagged
    with open(out, newline="") as f:
        reader = csv.reader(f)
        assert next(reader) == HEADER
        rows = [dict(zip(HEADER, r)) for r in reader]
    assert [r["unit"] for r in rows] == ["SN1", "SN2", "SN3"]
    assert rows[0]["flags"] == "" and rows[0]["converged"] == "True" and rows[0]["n_positions"] == "36"
    assert rows[1]["flags"] != "" and rows[1]["converged"] in ("True", "False")
    assert "3 units: 2 ok, 1 flagged" in stdout
    rec = load_calibration(jd / "SN1.json")
    assert rec["unit"] == "SN1" and rec["flags"] == [] and rec["sensor"] == "acc" and rec["units"] == "mg"
    assert rec["params"]["b_x"] == pytest.approx(float(rows[0]["b_x"]), rel=1e-12)
    # All good units pass: exit 0.
    keep = cols["unit"] != "SN2"
    path = write_columns("good.csv", {k: v[keep] for k, v in cols.items()})
    code, stdout, err = run_cli("batch", path, "--sensor", "acc", "--reference", 1000, "--out", out)
    assert code == 0 and "2 units: 2 ok, 0 flagged" in stdout, err


def test_cli_step_limit_flags_not_converged(write_columns, tmp_path, run_cli):
    # Noisy enough that one LM step from the ellipsoid fit does not reach the optimum (on
    # the simulator's own noise it does, and then counts as converged).
    path = write_columns("u.csv", _sample_rows([("SN1", 61)], extra_noise=60.0))
    out = tmp_path / "r.csv"
    code, stdout, err = run_cli("batch", path, "--reference", 1000, "--out", out, "--max-steps", 1)
    assert code == 1, err
    row = next(csv.DictReader(open(out)))
    assert row["flags"] == "not_converged" and row["converged"] == "False" and "step limit" in row["reason"]


@pytest.mark.parametrize("args, fragment", [
    (["missing.csv", "--reference", "1000"], "no such file"),
    (["u.csv", "--reference", "lots"], "is not a number"),
    (["u.csv", "--reference", "1000", "--max-rmse", "-1"], "--max-rmse"),
    (["u.csv", "--reference", "1000", "--chunk-size", "0"], "--chunk-size"),
    (["u.csv", "--reference", "1000", "--sensor", "mag"], "mag_x"),
    (["empty", "--reference", "1000"], "no .csv files"),
    (["bad.npz", "--reference", "1000"], "positions"),
])
def test_cli_errors_exit_2(tmp_path, run_cli, write_columns, monkeypatch, args, fragment):
    monkeypatch.chdir(tmp_path)
    write_columns("u.csv", {"unit": np.array(["a"] * 3), "acc_x": np.ones(3), "acc_y": np.ones(3), "acc_z": np.ones(3)})
    (tmp_path / "empty").mkdir()
    np.savez(tmp_path / "bad.npz", other=np.ones(3))
    code, out, err = run_cli("batch", *args, "--out", tmp_path / "r.csv")
    assert code == 2 and out == "" and "Traceback" not in err, (code, out, err)
    assert err.startswith("jaxcal batch: error: ") and fragment in err, err
    code, _, err = run_cli("batch", "u.csv", "--reference", 1000, "--out", tmp_path / "no" / "r.csv")
    assert code == 2 and "does not exist" in err


def test_progress_bar(capsys):
    calibrate_batch([_acc(1), _acc(2)], 1000.0, progress=True)
    assert "unit" in capsys.readouterr().err


def test_the_default_progress_bar_only_on_a_terminal(monkeypatch):
    """A run of many chunks draws a bar by default only when stderr is a terminal (never
    into a redirected log); progress=False (--no-progress) never."""
    import sys

    from jaxcal.apps.batch import schedule

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    assert schedule._progress_bar(None, 1000, 10) is None
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert schedule._progress_bar(False, 1000, 10) is None
    assert schedule._progress_bar(None, 1000, 2) is None  # a short run: no bar
    bar = schedule._progress_bar(None, 1000, 10)
    assert bar is not None
    bar.close()


# --- Dask and devices --------------------------------------------------------------------

def test_dask_path_equals_local_run(poisoned):
    distributed = pytest.importorskip("distributed")
    _, units, local = poisoned
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = calibrate_batch(units + units[:4], 1000.0, client=client, chunk_size=8)
    assert len(remote) == 12
    for name in ("vector", "sigma_after", "flags", "status", "n_positions"):
        a, b = getattr(remote, name), getattr(local, name)
        np.testing.assert_array_equal(a[:8], b, err_msg=name)
        np.testing.assert_array_equal(a[8:], b[:4], err_msg=name)


SHARDING_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np, jax
    from jaxcal.sim import simulator
    from jaxcal.apps.batch import calibrate_batch, pad_units
    ys = [simulator.simulate(preset="adis16405-random", sensor="acc", seed=s).acc for s in range(7)]
    ys[3] = ys[3][:5]  # a refused unit among them
    y, mask = pad_units(ys)
    two = calibrate_batch(y, 1000.0, mask=mask)
    one = calibrate_batch(y, 1000.0, mask=mask, devices=jax.devices()[:1], chunk_size=4)
    print(json.dumps({"devices": jax.device_count(),
                      "same": bool(np.array_equal(two.vector, one.vector, equal_nan=True)
                                   and np.array_equal(two.flags, one.flags)),
                      "flags": [int(f) for f in two.flags]}))
""")


@pytest.mark.slow
def test_sharding_over_two_devices_gives_the_one_device_result(tmp_path):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAXCAL_CACHE_DIR": "off"}
    proc = subprocess.run([sys.executable, "-c", SHARDING_SCRIPT], capture_output=True, text=True, env=env,
                          timeout=HANG_GUARD_S, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2 and out["same"]
    assert [f != 0 for f in out["flags"]] == [False, False, False, True, False, False, False]


def test_median_norms_match_numpy_over_the_valid_finite_rows():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(6, 11, 3))
    mask = rng.random((6, 11)) > 0.3
    mask[0] = True  # odd count
    mask[1, :] = False  # none valid
    mask[2, :4] = True
    mask[2, 4:] = False  # even count
    y[3, 2] = np.nan  # a non-finite row does not count, masked or not
    mask[3, 2] = True
    got = batch.median_norms(y, mask)
    for i in range(6):
        use = mask[i] & np.all(np.isfinite(y[i]), axis=1)
        want = np.median(np.linalg.norm(y[i][use], axis=1)) if use.any() else np.nan
        np.testing.assert_equal(got[i], want)


def test_cpu_compiler_options_drop_what_this_jaxlib_does_not_know(monkeypatch):
    from jaxcal.apps.batch import unit

    monkeypatch.setattr(unit, "CPU_COMPILER_OPTIONS",
                        {**unit.CPU_COMPILER_OPTIONS, "xla_cpu_no_such_option_anywhere": True})
    batch.cpu_compiler_options.cache_clear()
    try:
        got = batch.cpu_compiler_options()
        assert "xla_cpu_no_such_option_anywhere" not in got
        assert got.get("xla_cpu_multi_thread_eigen") is False  # a real one is kept
    finally:
        batch.cpu_compiler_options.cache_clear()


@pytest.mark.parametrize("name", list(ENGINES))
def test_uses_lapack_matches_the_compiled_program(name):
    """`uses_lapack` decides which engines may run on several CPU devices (LAPACK kernels
    deadlock there): every registered engine must say truly whether its chunk program calls
    LAPACK."""
    import re

    engine = ENGINES[name]
    args = (jnp.ones((8, 12, 3)), jnp.ones((8, 12), bool), jnp.ones(8), jnp.ones(8), jnp.full(8, jnp.nan), jnp.ones(8))
    txt = batch._unit_function(engine, False, True).lower(*args).as_text()
    assert bool(re.search(r"lapack", txt)) == engine.uses_lapack


CORES_SCRIPT = textwrap.dedent("""
    import json, sys
    import jaxcal, jax
    n = jaxcal.use_cpu_cores(int(sys.argv[1]))
    again = jaxcal.use_cpu_cores(5)  # JAX is not initialised yet: the last call wins ...
    count = jax.device_count()
    late = jaxcal.use_cpu_cores(7)  # ... and after JAX's first computation nothing changes
    print(json.dumps([n, again, count, late, jax.device_count()]))
""")


@pytest.mark.parametrize("xla_flags, expect", [
    ("", [3, 5, 5, 5, 5]),
    ("--xla_force_host_platform_device_count=2", [2, 2, 2, 2, 2]),  # an explicit choice is kept
])
def test_use_cpu_cores(xla_flags, expect):
    env = {**os.environ, "XLA_FLAGS": xla_flags, "JAXCAL_CACHE_DIR": "off"}
    env.pop("JAX_NUM_CPU_DEVICES", None)
    proc = subprocess.run([sys.executable, "-c", CORES_SCRIPT, "3"], capture_output=True, text=True, env=env,
                          timeout=HANG_GUARD_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == expect
