"""A real recording (issue 14): IMU-TK's hand-tumbled Xsens log, 100 Hz, accelerometer and
gyro in raw 16-bit counts, 51 175 samples (tests/data/README.md). Segmented with the
noise-adaptive detector and calibrated from counts into m/s^2, as IMU-TK's own test does;
the unit of the calibration follows from the reference (9.81744 m/s^2), and the targets that
correct readings already in physical units refuse a calibration of counts."""

from __future__ import annotations

import functools
import gzip
import json
import pathlib

import numpy as np
import pytest

from jaxcal.apps import segmentation as aseg
from jaxcal.apps.calibration import calibrate
from jaxcal.cli import main
from jaxcal.core import model
from jaxcal.device import segmentation as seg
from jaxcal.device.stillness import Stillness

DATA = pathlib.Path(__file__).parent / "data" / "imu_tk_xsens.csv.gz"
G = 9.81744  # m/s^2, IMU-TK's test_imu_calib
MG_PER_COUNT, DPS_PER_COUNT = 0.2457, 180 / np.pi / 6258  # the hand-tuned grid's units (IMU-TK's start)


@functools.cache
def _csv(tmp_dir: pathlib.Path) -> pathlib.Path:
    out = tmp_dir / "xsens.csv"
    out.write_bytes(gzip.decompress(DATA.read_bytes()))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return seg.read_recording(_csv(tmp_path_factory.mktemp("xsens")))


@pytest.fixture(scope="module")
def choice(recording):
    return aseg.choose_multiplier(recording, {"acc": G}, input_units="counts")


def _xyz(res):
    return np.array([[r[f"acc_{a}"] for a in "xyz"] for r in res.rows])


def test_the_recording_is_what_the_readme_says(recording):
    assert len(recording) == 51175 and set(recording.sensors) == {"acc", "gyro"}
    dt = np.diff(recording.t)
    assert abs(np.median(dt) - 0.01) < 1e-4  # 100 Hz


@pytest.mark.slow
def test_adaptive_segmentation_is_within_2_percent_of_the_best_hand_tuned_thresholds(recording, choice):
    cost = lambda res: aseg._cost(res, "acc", G, "counts")
    grid = {}
    for g in (0.3, 0.5, 1.0, 2.0, 3.0, 5.0):  # deg/s
        for a in (2.0, 3.0, 5.0, 10.0, 20.0, 30.0):  # mg
            res = seg.segment_recording(recording, crit=Stillness(g / DPS_PER_COUNT, a / MG_PER_COUNT))
            if len(res.rows) >= aseg.MIN_CHOICE_POSITIONS:
                try:
                    grid[g, a] = cost(res)
                except Exception:  # noqa: BLE001 — a refused calibration is no hand-tuned optimum
                    pass
    best = min(grid.values())
    adaptive = cost(choice.segment)
    assert adaptive <= 1.02 * best, (adaptive, best, choice.multiplier, choice.trim)
    # the old fixed defaults (3 deg/s, 30 mg) average unsettled samples in
    assert grid[3.0, 30.0] > 2 * adaptive
    assert choice.segment.noise.source == "initial rest"  # IMU-TK's 50 s rest at the start


@pytest.mark.slow
def test_counts_calibrate_into_m_per_s2(choice):
    xyz = _xyz(choice.segment)
    assert len(xyz) >= 30
    cal = calibrate(xyz, G, input_units="counts", warn=False)
    assert cal.converged
    p = cal.params
    sf, b = np.asarray(p.sf), np.asarray(p.bias)
    # a 16-bit ADC over about +-8 g: 0.0024 m/s^2 a count, zero near mid-scale (32768)
    assert np.all((sf > 0.0023) & (sf < 0.0025)), sf
    assert np.all(np.abs(b - 32768) < 1000), b
    # the calibrated positions lie on the 9.81744 m/s^2 sphere within a fraction of a mg
    norms = np.linalg.norm(np.asarray(model.apply(p, xyz)), axis=1)
    assert np.abs(norms - G).max() < 5e-3 * G  # 5 mg
    assert cal.rmse_after < 0.2e-3 * G  # 0.2 mg


def test_the_cli_labels_the_calibration_in_m_per_s2_and_export_refuses_counts_for_ardupilot(tmp_path, capsys, recording):
    src = _csv(pathlib.Path(str(recording.path)).parent)
    pos = tmp_path / "pos.csv"
    assert main(["segment", str(src), "--out", str(pos), "--acc-reference", str(G), "--input-units", "counts"]) == 0
    out = tmp_path / "acc.json"
    assert main(["calibrate", str(pos), "--reference", str(G), "--input-units", "counts", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"reference {G:g} m/s^2, readings in counts" in printed
    rec = json.loads(out.read_text())
    assert rec["units"] == "m/s^2" and rec["input_units"] == "counts"
    for target in ("ardupilot", "px4"):
        assert main(["export", str(out), "--format", target]) == 2
        err = capsys.readouterr().err
        assert "maps raw counts to m/s^2" in err and "--format c, fusion or json" in err
    # Fusion applies its formula to the raw counts: offset in counts, sensitivity in g per count
    assert main(["export", str(out), "--format", "fusion"]) == 0
    text = capsys.readouterr().out
    sens = [float(v.rstrip("f")) for v in text.split("accelerometerSensitivity = {")[1].split("}")[0].split(",")]
    offs = [float(v.rstrip("f")) for v in text.split("accelerometerOffset = {")[1].split("}")[0].split(",")]
    np.testing.assert_allclose(offs, [rec["params"][f"b_{a}"] for a in "xyz"], rtol=1e-6)
    np.testing.assert_allclose(sens, [rec["params"][f"sf_{a}"] / 9.80665 for a in "xyz"], rtol=1e-6)
