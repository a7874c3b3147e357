"""Noise-adaptive segmentation (issue 14, item 5) on simulated 100 Hz recordings with moves,
settling and a lever arm (`jaxcal.sim.settling`): thresholds from the recording's own noise,
unsettled ends trimmed, the multiplier chosen by the calibration cost; recordings with any
of gyro / acc / mag; every refusal with its own message."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

import jaxcal
from jaxcal.apps import segmentation as aseg
from jaxcal.device import segmentation as seg
from jaxcal.device.positions import POSITION_COLUMNS
from jaxcal.device.stillness import Stillness, find_still_intervals, noise_sd, trim_settling
from jaxcal.errors import InputError
from jaxcal.files.io import read_table
from jaxcal.sim.settling import recording, write_recording


@functools.lru_cache(maxsize=None)
def _sim(seed=0, positions=24, hold=4.0, move=1.0):
    return recording(seed=seed, positions=positions, hold=hold, move=move)


def _file(tmp_path, sensors=("gyro", "acc", "mag"), name="rec.csv", counts=None, **kw):
    path = tmp_path / name
    write_recording(path, _sim(**kw), sensors, counts=counts)
    return path


def _acc_cost(res, input_units=None):
    return aseg._cost(res, "acc", 1000.0, input_units)


# --- the goal: as good as the best hand-tuned thresholds ---------------------------------

@pytest.mark.parametrize("sensors", [("gyro", "acc", "mag"), ("acc", "mag")], ids=["all", "no-gyro"])
def test_adaptive_is_within_2_percent_of_the_best_hand_tuned_thresholds(tmp_path, sensors):
    # the benchmark's first recording (benchmarks/segmentation.py): 3 s holds
    rec = seg.read_recording(_file(tmp_path, sensors, hold=3.0))
    grid = {}
    for g in ((0.3, 0.5, 1.0, 2.0, 3.0, 5.0) if "gyro" in sensors else (3.0,)):
        for a in (2.0, 3.0, 5.0, 10.0, 20.0, 30.0):
            res = seg.segment_recording(rec, crit=Stillness(g, a))
            if len(res.rows) >= aseg.MIN_CHOICE_POSITIONS:
                grid[g, a] = _acc_cost(res)
    best = min(grid.values())
    choice = aseg.choose_multiplier(rec, {"acc": 1000.0})
    adaptive = _acc_cost(choice.segment)
    assert adaptive <= 1.02 * best, (adaptive, best, choice.multiplier, choice.trim)
    # the old defaults (3 deg/s, 30 mg: 30 noise sds at 1 mg) average settling samples in
    assert grid[3.0, 30.0] > 3 * adaptive
    assert len(choice.segment.rows) == 24  # every position found, none merged


def test_the_positions_average_settled_samples(tmp_path):
    r = _sim()
    res = seg.segment(_file(tmp_path))  # no reference: the default multiplier and trim
    assert len(res.rows) == 24 and res.multiplier == seg.DEFAULT_MULTIPLIER and res.trimmed > 0
    old = seg.segment(_file(tmp_path), crit=Stillness())
    for row, (a, b), o in zip(res.rows, res.intervals, old.rows):
        k = int(r.position[a])
        assert (r.position[a:b] == k).all()  # inside one hold
        truth = r.acc[(r.position == k) & r.settled].mean(axis=0)
        got = np.array([row[f"acc_{x}"] for x in "xyz"])
        assert np.abs(got - truth).max() < 0.5  # mg; 1 mg noise per sample
    # a settled mean's norm (the calibration sees the norm): the old defaults are biased by the lever arm
    norm = lambda rows: np.array([np.linalg.norm([q[f"acc_{x}"] for x in "xyz"]) for q in rows])
    true_norm = np.array([np.linalg.norm(r.acc[(r.position == k) & r.settled].mean(axis=0)) for k in range(24)])
    rms = lambda rows: float(np.sqrt(np.mean(np.square(norm(rows) - true_norm))))
    assert np.abs(norm(res.rows) - true_norm).max() < 0.3
    assert rms(old.rows) > 3 * rms(res.rows)


# --- the pieces ---------------------------------------------------------------------------

def test_noise_is_estimated_from_the_initial_rest_or_the_quietest_windows():
    r = _sim()
    x = np.concatenate([r.gyro, r.acc, r.mag], axis=1)
    truth = np.repeat([r.noise_sd["gyro"], r.noise_sd["acc"], r.noise_sd["mag"]], 3)
    rest = noise_sd(x, 64)
    assert rest.source == "initial rest" and rest.samples >= 300
    np.testing.assert_allclose(rest.sd, truth, rtol=0.12)
    # the same recording started mid-move: no rest at the start, the quietest windows instead
    quiet = noise_sd(x[450:], 64)
    assert quiet.source == "quietest windows"
    np.testing.assert_allclose(quiet.sd, truth, rtol=0.08)
    # quantised to 3 mg: the rounding noise floor (step / sqrt 12) keeps the sd above 0
    flat = np.rint((1000.0 + np.random.default_rng(1).normal(scale=0.5, size=(500, 3))) / 3.0) * 3.0
    assert (noise_sd(flat, 64).sd >= 3.0 / math.sqrt(12) - 1e-12).all()


def test_trim_settling_cuts_a_rocking_end_and_leaves_a_settled_interval():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(400, 3))
    assert trim_settling(z, 0, 400, block=8) == (0, 400)
    t = np.arange(400)
    z[:, 1] += 40 * np.exp(-t / 25) * np.sin(2 * np.pi * t / 30)  # a damped rocking at the start
    z[-30:, 0] += np.linspace(0, 30, 30)  # and the next move beginning at the end
    a, b = trim_settling(z, 0, 400, block=8)
    assert 60 <= a <= 140 and 360 <= b <= 378


def test_the_fixed_thresholds_are_the_earlier_path_bit_for_bit(tmp_path):
    r = _sim()
    res = seg.segment(_file(tmp_path), crit=Stillness(2.0, 5.0))
    assert res.intervals == [(a, b) for a, b in find_still_intervals(r.gyro, r.acc, window=64, crit=Stillness(2.0, 5.0))
                             if b - a >= 100]
    assert res.trimmed == 0 and res.multiplier is None and res.columns == POSITION_COLUMNS


def test_padding_the_calibration_to_a_fixed_row_count_changes_nothing():
    r = _sim()
    xyz = np.array([r.acc[(r.position == k) & r.settled].mean(axis=0) for k in range(24)])
    plain, padded = jaxcal.calibrate(xyz, 1000.0, warn=False), jaxcal.calibrate(xyz, 1000.0, warn=False, rows=64)
    np.testing.assert_allclose(jaxcal.model.to_vector(padded.params), jaxcal.model.to_vector(plain.params),
                               rtol=1e-8, atol=1e-9)
    assert padded.rmse_after == pytest.approx(plain.rmse_after, rel=1e-7)


# --- recordings without every sensor ------------------------------------------------------

@pytest.mark.parametrize("sensors,columns", [
    (("acc",), ("acc_x", "acc_y", "acc_z", "acc_sd")),
    (("mag",), ("mag_x", "mag_y", "mag_z", "mag_sd")),
    (("acc", "mag"), ("acc_x", "mag_x", "acc_sd", "mag_sd")),
], ids=["acc-only", "mag-only", "no-gyro"])
def test_recordings_without_every_sensor_are_segmented(run_cli, tmp_path, sensors, columns):
    rec = _file(tmp_path, sensors)
    out = tmp_path / "p.csv"
    code, stdout, stderr = run_cli("segment", rec, "--out", out)
    assert code == 0, stderr
    assert "found 24 still intervals" in stdout and "no gyro_x,gyro_y,gyro_z columns" in stderr
    header = read_table(out).header
    assert set(columns) <= set(header) and not any(h.startswith("gyro") for h in header)
    s = sensors[0]
    pos = jaxcal.read_positions(out, s)  # one sensor in the file: --sensor not needed for acc/mag-only
    r = _sim()
    truth = np.array([getattr(r, s)[(r.position == k) & r.settled].mean(axis=0) for k in range(24)])
    assert np.abs(pos.xyz - truth).max() < 0.5


def test_segment_chooses_the_multiplier_by_the_calibration_cost(run_cli, tmp_path):
    rec = _file(tmp_path, ("acc", "mag"))
    out = tmp_path / "p.csv"
    code, stdout, stderr = run_cli("segment", rec, "--out", out, "--acc-reference", 1000,
                                   "--mag-reference", _sim().reference["mag"])
    assert code == 0, stderr
    assert "found 24 still intervals" in stdout and "chosen by the calibration cost among 40 settings" in stdout
    cal = jaxcal.calibrate(jaxcal.read_positions(out, "acc").xyz, 1000.0, warn=False)
    est, truth = jaxcal.model.to_dict(cal.params), jaxcal.model.to_dict(_sim().truth["acc"])
    assert all(abs(est[k] - truth[k]) <= 5 * cal.crb_sd[k] for k in est), (est, truth)


def test_a_recording_in_counts(run_cli, tmp_path):
    rec = _file(tmp_path, ("gyro", "acc"), counts={"acc": 0.25, "gyro": 0.05})
    out = tmp_path / "p.csv"
    code, stdout, stderr = run_cli("segment", rec, "--out", out, "--acc-reference", 1000, "--input-units", "counts",
                                   "--multiplier", 4)
    assert code == 0, stderr
    assert "found 24 still intervals" in stdout
    gyro_sd = float(stdout.split("noise sd per axis (initial rest): gyro ")[1].split("/")[0])
    assert 2.7 < gyro_sd < 3.3  # 0.15 deg/s in counts of 0.05 deg/s
    pos = jaxcal.read_positions(out, "acc").xyz * 0.25
    r = _sim()
    truth = np.array([r.acc[(r.position == k) & r.settled].mean(axis=0) for k in range(24)])
    assert np.abs(pos - truth).max() < 0.5


# --- refusals, each with its own message -------------------------------------------------

def test_a_recording_without_acc_or_mag_columns_is_refused(run_cli, tmp_path):
    rec = _file(tmp_path, ("gyro",))
    code, _, stderr = run_cli("segment", rec, "--out", tmp_path / "p.csv")
    assert code == 2 and "segment needs acc_x,acc_y,acc_z or mag_x,mag_y,mag_z columns" in stderr


def test_a_sensor_with_a_column_missing_is_refused(write_text):
    f = write_text("r.csv", "t,acc_x,acc_y,acc_z,mag_x,mag_y\n" + "0,1,2,3,4,5\n" * 5)
    with pytest.raises(InputError, match="mag_x, mag_y without mag_z"):
        seg.read_recording(f)


def test_a_recording_shorter_than_a_window_is_refused(write_text):
    f = write_text("r.csv", "acc_x,acc_y,acc_z\n" + "1,2,3\n" * 20)
    with pytest.raises(InputError, match="20 samples, fewer than one --window"):
        seg.segment(f)


def test_no_still_interval(run_cli, tmp_path):
    # holds of 0.3 s: never 64 still samples in a row
    rec = _file(tmp_path, positions=14, hold=0.3, move=0.6)
    code, _, stderr = run_cli("segment", rec, "--out", tmp_path / "p.csv")
    assert code == 2 and "no still interval: in no window of --window (64) samples" in stderr
    with pytest.raises(InputError, match="no still interval: in no window"):
        aseg.choose_multiplier(seg.read_recording(rec), {"acc": 1000.0})


def test_still_intervals_all_too_short(run_cli, tmp_path):
    # holds of 1.2 s (120 samples, of which the first 60 rock): still, but never 200 samples long
    rec = _file(tmp_path, positions=14, hold=1.2, move=1.0)
    code, _, stderr = run_cli("segment", rec, "--out", tmp_path / "p.csv", "--min-samples", 200)
    assert code == 2 and "no still interval of at least 200 samples" in stderr and "raise --multiplier" in stderr
    with pytest.raises(InputError, match=r"no still interval of at least --min-samples \(200\) samples at any"):
        aseg.choose_multiplier(seg.read_recording(rec), {"acc": 1000.0}, min_samples=200)


def test_too_few_positions_for_any_multiplier(tmp_path):
    rec = seg.read_recording(_file(tmp_path, positions=10))
    with pytest.raises(InputError, match=r"no multiplier gives 12 positions that calibrate \(positions found, ×1.5: 10"):
        aseg.choose_multiplier(rec, {"acc": 1000.0})


def test_a_reference_for_a_sensor_the_recording_lacks(tmp_path):
    rec = seg.read_recording(_file(tmp_path, ("gyro", "acc")))
    with pytest.raises(InputError, match="a mag reference was given but the recording has no mag_x"):
        aseg.choose_multiplier(rec, {"mag": 481.0})
    with pytest.raises(InputError, match="needs the reference magnitude of acc or mag"):
        aseg.choose_multiplier(rec, {"acc": None})


def test_fixed_thresholds_need_gyro_or_acc(tmp_path):
    rec = seg.read_recording(_file(tmp_path, ("mag",)))
    with pytest.raises(InputError, match="fixed thresholds .* need gyro_\\* or acc_\\* columns"):
        seg.segment_recording(rec, crit=Stillness())


@pytest.mark.parametrize("args,msg", [
    (["--gyro-sd", "2", "--multiplier", "3"], "pass one kind"),
    (["--no-trim", "--trim-sd", "5"], "contradict each other"),
    (["--input-units", "counts"], "is for the references"),
    (["--multiplier", "0"], "--multiplier must be positive"),
])
def test_contradictory_or_bad_options(run_cli, tmp_path, args, msg):
    code, _, stderr = run_cli("segment", _file(tmp_path, ("acc",)), "--out", tmp_path / "p.csv", *args)
    assert code == 2 and msg in stderr, stderr


# --- the simulator ------------------------------------------------------------------------

def test_the_simulated_recording_rocks_after_each_move_and_then_settles():
    r = _sim()
    bias = np.median(r.gyro[r.settled], axis=0)
    for k in (3, 10):
        hold = np.flatnonzero(r.position == k)
        rocking = r.gyro[hold[:20]] - bias
        settled = r.gyro[hold[r.settled[hold]]] - bias
        assert np.abs(rocking).max() > 10 and settled.std() < 0.2  # deg/s: rocking, then the noise (0.15)
    calm = recording(seed=0, positions=3, settle_deg=0.0, lever_m=(0, 0, 0))
    assert (calm.settled == (calm.position >= 0)).all()
