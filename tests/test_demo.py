"""`jaxcal demo`: the paper's Table I, Table II and figures on the bundled data (issue 7)."""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
import pytest

from jaxcal.sim import demo
from jaxcal.errors import InputError

REPO = pathlib.Path(__file__).resolve().parent.parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TILTS = ((0, 0), (0, 20), (20, 0), (20, 20))


@pytest.fixture(scope="module")
def result():
    return demo.reproduce()


def _is_png(path: pathlib.Path) -> bool:
    return path.is_file() and path.stat().st_size > 10_000 and path.read_bytes()[:8] == PNG_MAGIC


# --- the installed console script, as a new user runs it ------------------------------

def test_console_demo_prints_tables_and_writes_figures(run_console, tmp_path):
    proc = run_console("demo", "--out-dir", "figs", "--json", "demo.json")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "Table I" in out and "Table II" in out
    for label in ("alpha_yx [deg]", "alpha_zx [deg]", "alpha_zy [deg]", "SF_x [-]", "b_z", "RMSE before", "RMSE after"):
        assert label in out
    assert "1.663" in out and "0.534" in out  # the paper's Table II beside ours
    assert "figures in figs/" in out
    for name in demo.FIGURES:
        assert _is_png(tmp_path / "figs" / name), name
    rec = json.loads((tmp_path / "demo.json").read_text())
    t2 = rec["table2"]
    assert set(t2["rmse_without"]) == {"0/0", "0/20", "20/0", "20/20"}
    for method in ("thinshell", "lm"):
        for tilt, without in t2["rmse_without"].items():
            assert t2["rmse_with"][method][tilt] < without, (method, tilt)
    assert rec["seconds"] > 0  # measured; how fast the demo runs is benchmarks' business, not a test's


# --- the numbers ----------------------------------------------------------------------

def test_compass_line_recovers_the_triad_rotation_and_reports_it(result):
    """Table II's compass column: the paired session fitted as one compass. Its rotation
    between the triads is the simulated one within 4 sd, the heading it gives beats the
    uncalibrated one at every tilt, and the JSON carries both."""
    c = result.heading.compass
    assert c is not None and c.converged and c.n_positions == 52
    assert np.all(np.abs(c.mag_to_acc_deg - c.mag_to_acc_truth_deg) < 4 * c.mag_to_acc_sd_deg)
    assert np.linalg.norm(c.mag_to_acc_truth_deg) == pytest.approx(0.2, rel=1e-6)  # the session's 0.2 deg
    for t in TILTS:
        assert c.rmse[t] < result.heading.rmse_before[t], t
    t2 = result.to_json()["table2"]
    assert set(t2["rmse_with_compass"]) == {"0/0", "0/20", "20/0", "20/20"}
    assert t2["compass"]["heading_sd_rms_deg"] == pytest.approx(c.heading_sd_rms) and 0 < c.heading_sd_rms < 0.5
    assert "with compass" in demo.table2(result)


def test_calibrated_heading_beats_uncalibrated_at_every_tilt(result):
    h = result.heading
    assert h.tilts == TILTS
    for method, _ in demo.METHODS:
        for t in TILTS:
            assert h.rmse_after[method][t] < h.rmse_before[t], (method, t)


def test_sixteen_azimuths_per_tilt(result):
    h = result.heading
    for t in TILTS:
        g = (np.round(h.pitch_deg) == t[0]) & (np.round(h.roll_deg) == t[1])
        assert np.allclose(np.sort(h.yaw_deg[g]), np.arange(16) * 22.5, atol=1e-9)


def test_results_resemble_the_paper(result):
    """Table I RMSE and Table II heading RMSE of the paper's order (data/README.md)."""
    for s in ("mag", "acc"):
        before, after = demo.PAPER_RMSE[s]
        for method, _ in demo.METHODS:
            cal = getattr(result, s).calibrations[method]
            assert cal.converged
            assert 0.7 * before < cal.rmse_before < 1.3 * before, (s, method, cal.rmse_before)
            assert 0.5 * after < cal.rmse_after < 1.5 * after, (s, method, cal.rmse_after)
    h = result.heading
    for t, (without, with_) in demo.PAPER_TABLE2.items():
        assert 0.5 * without < h.rmse_before[t] < 2 * without
        assert 0.5 * with_ < h.rmse_after["thinshell"][t] < 2 * with_


def test_thinshell_and_lm_reach_the_same_fit(result):
    from jaxcal.core import model

    for s in ("mag", "acc"):
        c = getattr(result, s).calibrations
        a, b = model.to_dict(c["thinshell"].params), model.to_dict(c["lm"].params)
        for k in model.PARAM_KEYS:
            assert abs(a[k] - b[k]) < 1e-3 * c["lm"].crb_sd[k], (s, k)


def test_norm_errors_are_the_table_rmse(result):
    for s in ("mag", "acc"):
        sr = getattr(result, s)
        assert np.sqrt(np.mean(sr.norm_before ** 2)) == pytest.approx(sr.calibrations["lm"].rmse_before, rel=1e-9)
        assert np.sqrt(np.mean(sr.norm_after["lm"] ** 2)) == pytest.approx(sr.calibrations["lm"].rmse_after, rel=1e-9)
    assert len(result.mag.positions) == 21 and len(result.acc.positions) == 36


def test_tables_show_paper_values(result):
    t1, t2 = demo.table1(result), demo.table2(result)
    assert "-0.6628" in t1 and "-13.54" in t1 and "1.9" in t1 and "9.5" in t1
    for without, with_ in demo.PAPER_TABLE2.values():
        assert f"{without:.3f}" in t2 and f"{with_:.3f}" in t2
    assert len([ln for ln in t2.splitlines() if ln.strip().startswith(("0 ", "20 "))]) == 4


# --- figures and options --------------------------------------------------------------

def test_figures_are_png(result, tmp_path):
    paths = demo.figures(result, tmp_path / "new" / "dir")
    assert [p.name for p in paths] == list(demo.FIGURES)
    assert all(_is_png(p) for p in paths)


def test_no_plots_writes_nothing(run_cli, tmp_path):
    code, out, err = run_cli("demo", "--no-plots", "--out-dir", tmp_path / "figs")
    assert code == 0, err
    assert "Table I" in out and "Table II" in out and "figures" not in out
    assert not (tmp_path / "figs").exists()


def test_missing_matplotlib_still_prints_tables(run_cli, tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    code, out, err = run_cli("demo", "--out-dir", tmp_path / "figs")
    assert code == 0
    assert "Table II" in out
    assert "matplotlib is not installed" in err and "jaxcal[plot]" in err
    assert not (tmp_path / "figs").exists()
    with pytest.raises(InputError, match="jaxcal\\[plot\\]"):
        demo.figures(demo.reproduce(), tmp_path / "figs")


def test_data_dir_without_files_is_exit_2(run_cli, tmp_path):
    code, _, err = run_cli("demo", "--no-plots", "--data-dir", tmp_path)
    assert code == 2
    assert "adis16405_session.json" in err and "no such file" in err


# --- the bundled data -----------------------------------------------------------------

def test_bundled_files_are_found():
    for name in demo.DATA_FILES:
        assert demo.data_file(name).is_file()
    with pytest.raises(InputError, match="not found"):
        demo.data_file("no_such_file.csv")


@pytest.mark.skipif(not (REPO / "data" / "make_data.py").exists(), reason="needs the source tree's data/")
def test_package_copy_matches_data_dir():
    for name in demo.DATA_FILES:
        assert (REPO / "data" / name).read_bytes() == (REPO / "jaxcal" / "_data" / name).read_bytes(), name


@pytest.mark.skipif(not (REPO / "data" / "make_data.py").exists(), reason="needs the source tree's data/")
def test_make_data_reproduces_the_bundled_files():
    """The committed script makes the committed numbers (to rounding: JAX versions may
    differ in the last bit)."""
    import importlib.util
    import io

    spec = importlib.util.spec_from_file_location("make_data", REPO / "data" / "make_data.py")
    make_data = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_data)
    files = make_data.make()
    assert set(files) == set(demo.DATA_FILES)
    for name, text in files.items():
        disk = (REPO / "data" / name).read_text()
        if name.endswith(".json"):
            assert json.loads(text) == json.loads(disk)
            continue
        a = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1)
        b = np.loadtxt(io.StringIO(disk), delimiter=",", skiprows=1)
        assert text.splitlines()[0] == disk.splitlines()[0]
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
