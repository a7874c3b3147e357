"""The IGRF reference field (jaxcal.apps.igrf, `--reference igrf`) (issue 7)."""

from __future__ import annotations

import datetime
import importlib.util
import json
import sys

import pytest

from jaxcal.apps import igrf
from jaxcal.sim.demo import data_file
from jaxcal.errors import InputError

needs_ppigrf = pytest.mark.skipif(importlib.util.find_spec("ppigrf") is None, reason="ppigrf (the geo extra) is not installed")

PRAGUE = dict(lat_deg=50.10, lon_deg=14.39, alt_km=0.3, date="2011-09-09")
PLACE = ("--lat", "50.10", "--lon", "14.39", "--alt-km", "0.3", "--date", "2011-09-09")


@needs_ppigrf
def test_prague_2011_magnitude():
    """IGRF-14 gives 48 875 nT (the paper quotes 48 125 nT from IGRF-11 for its site)."""
    f = igrf.field(**PRAGUE)
    assert f.magnitude_nt == pytest.approx(48875.0, rel=0.005)
    assert f.inclination_deg == pytest.approx(66.0, abs=0.5)  # steeply down in central Europe
    assert f.declination_deg == pytest.approx(3.1, abs=0.5)  # east
    F, inc, dec = f  # unpacks as (|F| nT, inclination, declination)
    assert (F, inc, dec) == tuple(f)


@needs_ppigrf
def test_model_generation():
    assert igrf.model_name().startswith("IGRF-")
    assert int(igrf.model_name().split("-")[1]) >= 13


@needs_ppigrf
def test_southern_hemisphere_signs():
    f = igrf.field(-33.9, 18.4, 0.0, datetime.date(2020, 1, 1))  # Cape Town: field points up, west
    assert f.inclination_deg < -50 and f.declination_deg < -15
    assert 20_000 < f.magnitude_nt < 30_000


def test_unit_conversion():
    assert igrf.convert(48875.0, "mG") == pytest.approx(488.75)
    assert igrf.convert(48875.0, "uT") == pytest.approx(48.875)
    assert igrf.convert(48875.0, "µT") == pytest.approx(48.875)
    assert igrf.convert(48875.0, "G") == pytest.approx(0.48875)
    assert igrf.convert(48875.0, "nT") == 48875.0
    with pytest.raises(InputError, match="unknown field unit"):
        igrf.convert(1.0, "gauss")


@needs_ppigrf
def test_simulator_field():
    f = igrf.field(**PRAGUE).simulator_field()
    assert f.magnitude == pytest.approx(488.75, rel=0.005) and f.inclination_deg == pytest.approx(66.0, abs=0.5)


@needs_ppigrf
@pytest.mark.parametrize("kw, match", [
    (dict(date="2011-13-01"), "not a calendar date"),
    (dict(date="09/09/2011"), "not a calendar date"),
    (dict(date="1850-01-01"), "outside IGRF"),
    (dict(date="2099-01-01"), "outside IGRF"),
    (dict(lat_deg=91.0), "latitude"),
    (dict(alt_km=300.0e3), "kilometres"),
    (dict(lon_deg=float("nan")), "finite"),
])
def test_bad_place_or_date(kw, match):
    with pytest.raises(InputError, match=match):
        igrf.field(**{**PRAGUE, **kw})


def test_missing_ppigrf_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ppigrf", None)  # import ppigrf -> ImportError
    with pytest.raises(InputError, match=r"pip install 'jaxcal\[geo\]'"):
        igrf.field(**PRAGUE)


def test_missing_ppigrf_on_the_command_line(run_cli, monkeypatch):
    monkeypatch.setitem(sys.modules, "ppigrf", None)
    code, _, err = run_cli("calibrate", data_file("adis16405_mag.csv"), "--sensor", "mag", "--reference", "igrf", *PLACE)
    assert code == 2
    assert "jaxcal[geo]" in err and len(err.strip().splitlines()) == 1


# --- jaxcal calibrate --reference igrf ------------------------------------------------

@needs_ppigrf
def test_cli_reference_igrf_round_trip(run_cli, tmp_path):
    mag = data_file("adis16405_mag.csv")
    code, out, err = run_cli("calibrate", mag, "--sensor", "mag", "--reference", "igrf", *PLACE,
                             "--json", tmp_path / "igrf.json")
    assert code == 0, err
    ref = igrf.reference(**PRAGUE, units="mG")
    assert "IGRF-" in out and "48875" in out.replace(" ", "")
    rec = json.loads((tmp_path / "igrf.json").read_text())
    assert rec["reference"] == pytest.approx(ref, rel=1e-12) and rec["units"] == "mG"
    # The same calibration as with the number given by hand.
    code, _, err = run_cli("calibrate", mag, "--sensor", "mag", "--reference", repr(ref), "--json", tmp_path / "num.json")
    assert code == 0, err
    num = json.loads((tmp_path / "num.json").read_text())
    for k, v in rec["params"].items():
        assert v == pytest.approx(num["params"][k], rel=1e-9, abs=1e-12)
    # The IGRF's inclination goes into the JSON, and an export's heading errors use it.
    from jaxcal.files.export import export, load

    inc = igrf.field(**PRAGUE).inclination_deg
    assert rec["inclination_deg"] == pytest.approx(inc, rel=1e-12) and "inclination_deg" not in num
    (loss,) = export(load(tmp_path / "igrf.json"), "ardupilot").losses
    assert f"inclination {inc:g} deg, calibration)" in loss.text
    assert "assumed" in export(load(tmp_path / "num.json"), "ardupilot").losses[0].text


@needs_ppigrf
def test_cli_xyz_file_needs_field_units(run_cli, write_columns):
    from jaxcal.files.io import read_positions

    xyz = read_positions(data_file("adis16405_mag.csv"), "mag").xyz * 100.0  # mG -> nT
    path = write_columns("nt.csv", {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})
    code, _, err = run_cli("calibrate", path, "--reference", "igrf", *PLACE)
    assert code == 2 and "--field-units" in err
    code, out, err = run_cli("calibrate", path, "--reference", "igrf", *PLACE, "--field-units", "nT")
    assert code == 0, err
    assert f"reference {igrf.reference(**PRAGUE, units='nT'):g} " in out  # the summary line


def test_cli_bad_date_is_exit_2(run_cli):
    code, out, err = run_cli("calibrate", data_file("adis16405_mag.csv"), "--sensor", "mag", "--reference", "igrf",
                             "--lat", "50.1", "--lon", "14.39", "--alt-km", "0.3", "--date", "2011-02-30")
    assert code == 2
    assert "2011-02-30" in err and "YYYY-MM-DD" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("args, match", [
    (("--reference", "igrf", "--lat", "50.1", "--date", "2011-09-09"), "--lon"),
    (("--reference", "481.25", "--lat", "50.1"), "with --reference igrf"),
])
def test_cli_place_options_checked(run_cli, args, match):
    code, _, err = run_cli("calibrate", data_file("adis16405_mag.csv"), "--sensor", "mag", *args)
    assert code == 2 and match in err


@needs_ppigrf
def test_cli_igrf_is_not_an_accelerometer_reference(run_cli):
    code, _, err = run_cli("calibrate", data_file("adis16405_acc.csv"), "--sensor", "acc", "--reference", "igrf", *PLACE)
    assert code == 2 and "1 g" in err


# --- jaxcal heading: the declination from the IGRF ------------------------------------

@needs_ppigrf
def test_cli_heading_declination_from_igrf(run_cli, tmp_path):
    import numpy as np

    sweep = data_file("adis16405_heading.csv")
    dec = igrf.field(**PRAGUE).declination_deg
    code, _, err = run_cli("heading", sweep, "--uncalibrated", *PLACE, "--out", tmp_path / "igrf.csv")
    assert code == 0, err
    assert "declination from IGRF-" in err and "3.09 deg E" in err
    code, _, err = run_cli("heading", sweep, "--uncalibrated", "--declination", repr(dec), "--out", tmp_path / "num.csv")
    assert code == 0, err
    a = np.loadtxt(tmp_path / "igrf.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(tmp_path / "num.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def test_cli_heading_declination_given_twice_is_exit_2(run_cli):
    code, _, err = run_cli("heading", data_file("adis16405_heading.csv"), "--uncalibrated", "--declination", "3", *PLACE)
    assert code == 2 and "not both" in err


def test_cli_heading_bad_date_is_exit_2(run_cli):
    code, _, err = run_cli("heading", data_file("adis16405_heading.csv"), "--uncalibrated",
                           "--lat", "50.1", "--lon", "14.39", "--date", "yesterday")
    assert code == 2 and "YYYY-MM-DD" in err
