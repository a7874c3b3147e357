"""Recording, guided capture and segmentation, end to end over a pseudo-terminal: a
disconnect leaves a valid file with every sample received; capture → calibrate recovers the
emulator's truth; resume; Ctrl-C; every bad argument exits 2."""

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from _emulator_helpers import assert_matches_sent, read_record, session

import jaxcal
import jaxcal.files.io
from jaxcal.device import adis16405 as adis
from jaxcal.core import model
from jaxcal.device.bridges import Batch, StreamBridge
from jaxcal.sim.emulator import Emulator, make_session
from jaxcal.device.positions import LEGACY_POSITION_COLUMNS, captured_positions, write_positions
from jaxcal.device.recording import (POSITION_COLUMNS, RECORD_COLUMNS, Stillness, capture, coverage, find_still_intervals,
                              format_coverage, format_rows, parse_protocol, protocol_steps, window_sd)
from jaxcal.sim.simulator import DATASHEET, protocol_rotations


# --- record ------------------------------------------------------------------------------

def test_disconnect_mid_recording_leaves_every_sample_received(run_cli, tmp_path):
    out = tmp_path / "rec.csv"
    with Emulator("stream", session(), faults=["disconnect@777"]) as emu:
        code, stdout, stderr = run_cli("record", "--port", emu.path, "--bridge", "stream", "--out", out)
        assert emu.wait(5)
    assert code == 2
    assert f"the stream bridge on {emu.path} went away after 777 samples" in stderr
    assert f"{out} holds the 777 samples received before that" in stderr
    assert "recorded 777 samples" in stdout and "[stopped:" in stdout
    # a valid CSV, read by the project's own reader, with every sample sent before the disconnect
    table = jaxcal.files.io.read_table(out)
    assert tuple(table.header) == RECORD_COLUMNS and len(table.rows) == 777
    assert_matches_sent(read_record(out), emu.sent, stream_time=True)
    assert len(emu.sent) == 777


def test_record_duration_and_rate_of_a_paced_stream(run_cli, tmp_path):
    out = tmp_path / "rec.csv"
    with Emulator("stream", session(), rate=adis.FULL_RATE_HZ) as emu:
        code, stdout, stderr = run_cli("record", "--port", emu.path, "--bridge", "stream", "--out", out,
                                       "--duration", 0.5, "--rate", 100)
    assert code == 0, stderr
    assert "--rate is ignored with --bridge stream" in stderr
    rec = read_record(out)
    # stopped by --duration, not by an error, and not before 0.5 s (how many rows fit into
    # 0.5 s depends on how busy the machine is: not asserted)
    assert len(rec["t"]) > 0 and "[" not in stdout
    assert float(re.search(r"samples to .* in ([0-9.]+) s", stdout).group(1)) >= 0.5
    assert np.allclose(np.diff(rec["t"]), 1 / adis.FULL_RATE_HZ, atol=2e-6)  # the bridge's own timestamps
    assert_matches_sent(rec, emu.sent[:len(rec["t"])], stream_time=True)


def test_ctrl_c_ends_with_a_valid_file_and_a_summary(tmp_path):
    out = tmp_path / "rec.csv"
    # `jaxcal record` in a child whose Ctrl-C handler is Python's own: a child inherits an
    # ignored SIGINT from its parent (a test runner started in the background), and then
    # Python would not install the handler
    child = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "from jaxcal.cli import main; sys.exit(main(sys.argv[1:]))")
    with Emulator("stream", session(), rate=adis.FULL_RATE_HZ, loop=True) as emu:
        proc = subprocess.Popen([sys.executable, "-c", child, "record", "--port", emu.path, "--bridge", "stream",
                                 "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "JAXCAL_CACHE_DIR": "off"})
        try:
            # Wait for the event (rows written, or the recorder gone), not for a time.
            while proc.poll() is None and (not out.exists() or out.stat().st_size < 20000):
                time.sleep(0.05)
            proc.send_signal(signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 130, (stdout, stderr)
    assert "interrupted" in stderr
    rec = read_record(out)
    assert f"recorded {len(rec['t'])} samples" in stdout and "[interrupted]" in stdout
    assert_matches_sent(rec, emu.sent[:len(rec["t"])], stream_time=True)


def test_rows_flushed_as_they_arrive(tmp_path):
    """A reader of the file sees each batch as soon as it is recorded."""
    from jaxcal.device.recording import RecordResult, record

    seen = []
    out = tmp_path / "rec.csv"

    class Probe:
        name, gyro_range = "probe", 300

        def __init__(self):
            self.n = 0

        def read(self, max_samples=None):
            if self.n:
                seen.append(len(open(out).read().splitlines()) - 1)
            self.n += 1
            w = session().words()[self.n:self.n + 3]
            return Batch(np.arange(3.0), np.arange(3), w, np.zeros(3, dtype=np.int64))

    res = RecordResult(0, 0.0, "")
    record(Probe(), out, count=12, result=res)
    assert seen == [3, 6, 9] and res.rows == 12 and res.stopped_by == "count"


def test_ctrl_c_between_writing_rows_and_counting_them_counts_them(tmp_path):
    """A Ctrl-C that lands after a batch is written but before it is counted (it did, now
    and then, in the test above: 266 rows in the file, "recorded 264 samples") is held
    until the count is made, so the summary names every row in the file."""
    from jaxcal.device.recording import RecordResult, record

    class Interrupting(Batch):
        def __len__(self):  # called to count the batch, after it was written
            os.kill(os.getpid(), signal.SIGINT)
            return super().__len__()

    class Once:
        name, gyro_range = "once", 300

        def read(self, max_samples=None):
            return Interrupting(np.arange(3.0), np.arange(3), session().words()[:3], np.zeros(3, dtype=np.int64))

    out = tmp_path / "rec.csv"
    res = RecordResult(0, 0.0, "")
    # Python's own Ctrl-C handler, whatever this runner inherited (see the test above).
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            record(Once(), out, result=res)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert res.rows == 3 == len(read_record(out)["t"])


def test_format_rows_round_trips_the_codes():
    w = session().words()[:50]
    b = adis.decode_burst(w)
    text = format_rows(Batch(np.arange(50) / 819.2, np.arange(50), w, np.zeros(50, dtype=np.int64)), b)
    back = np.array([r.split(",") for r in text.splitlines()], dtype=float)
    assert np.allclose(back[:, 3:6] / 0.05, b.codes[:, 1:4], atol=1e-9)
    assert back[0, 2] == 5.000424 or abs(back[0, 2] - b.supply_v[0]) < 1e-12


# --- bad arguments -----------------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["record", "--bridge", "stream", "--out", "x.csv"], "--port"),
    (["record", "--port", "loop://", "--bridge", "spi", "--out", "x.csv"], "invalid choice"),
    (["record", "--port", "loop://", "--bridge", "stream"], "--out"),
    (["record", "--port", "loop://", "--bridge", "stream", "--out", "x.csv", "--count", "5", "--duration", "1"],
     "not allowed with"),
    (["record", "--port", "loop://", "--bridge", "stream", "--out", "x.csv", "--count", "many"], "invalid int"),
    (["record", "--port", "loop://", "--bridge", "usb-iss", "--out", "x.csv", "--gyro-range", "200"], "invalid choice"),
    (["capture", "--port", "loop://", "--bridge", "stream", "--out", "p.csv"], "--protocol"),
    (["segment", "--out", "p.csv"], "FILE.csv"),
])
def test_bad_cli_arguments_exit_2(run_cli, args, message):
    code, out, err = run_cli(*args)
    assert code == 2 and message in err


@pytest.mark.parametrize("args, message", [
    (["record", "--port", "loop://", "--bridge", "stream", "--out", "OUT", "--count", "0"], "--count must be at least 1"),
    (["record", "--port", "loop://", "--bridge", "stream", "--out", "OUT", "--duration", "-1"], "--duration must be positive"),
    (["record", "--port", "loop://", "--bridge", "stream", "--out", "OUT", "--timeout", "0"], "timeout must be positive"),
    (["record", "--port", "loop://", "--bridge", "usb-iss", "--out", "OUT", "--rate", "1000"], "--rate must be in (0, 819.2]"),
    (["record", "--port", "loop://", "--bridge", "stream", "--out", "NODIR/x.csv", "--count", "1"], "does not exist"),
    (["record", "--port", "NOPORT", "--bridge", "stream", "--out", "OUT"], "cannot open --port"),
    (["capture", "--port", "loop://", "--bridge", "stream", "--out", "OUT", "--protocol", "paper"], "--protocol must be"),
    (["capture", "--port", "loop://", "--bridge", "stream", "--out", "OUT", "--protocol", "0"], "--protocol must be"),
    (["capture", "--port", "loop://", "--bridge", "stream", "--out", "OUT", "--protocol", "9", "--gyro-sd", "0"],
     "thresholds must be positive"),
    (["capture", "--port", "loop://", "--bridge", "stream", "--out", "OUT", "--protocol", "9", "--samples", "1"],
     "--samples must be at least 2"),
    (["segment", "NOFILE", "--out", "OUT"], "no such file"),
    (["segment", "REC", "--out", "OUT", "--window", "200"], "--min-samples (100) must be at least --window (200)"),
])
def test_bad_values_exit_2_with_one_line(run_cli, tmp_path, args, message):
    rec = tmp_path / "rec.csv"
    rec.write_text(",".join(RECORD_COLUMNS) + "\n" + ",".join(["0"] * len(RECORD_COLUMNS)) + "\n")
    subs = {"OUT": str(tmp_path / "out.csv"), "NODIR/x.csv": str(tmp_path / "nodir" / "x.csv"),
            "NOPORT": str(tmp_path / "ttyNOPE"), "NOFILE": str(tmp_path / "none.csv"), "REC": str(rec)}
    code, out, err = run_cli(*[subs.get(a, a) for a in args])
    assert code == 2, err
    assert message in err and len(err.strip().splitlines()) == 1


# --- capture -----------------------------------------------------------------------------

#: The bridge's read timeout in the capture tests: a hang guard, not a time goal. A live
#: emulator sends its next frame long before it; the CLI's 2 s default failed one run on a
#: loaded machine (a worker replaced after an XLA crash: "no valid frame ... for 2 s").
CAPTURE_READ_TIMEOUT_S = 120


def _capture(run_cli, emu, out, *extra, protocol="paper-acc", bridge="stream"):
    return run_cli("capture", "--port", emu.path, "--bridge", bridge, "--protocol", protocol, "--out", out,
                   "--auto", "--timeout", CAPTURE_READ_TIMEOUT_S, *extra)


def test_capture_then_calibrate_recovers_the_emulator_truth(run_cli, tmp_path):
    s = session(preset="adis16405-random", seed=3)
    out = tmp_path / "positions.csv"
    with Emulator("stream", s) as emu:
        code, stdout, stderr = _capture(run_cli, emu, out)
    assert code == 0, stderr
    assert "wrote" in stdout and "36 of 36 positions" in stdout
    assert "coverage acc" in stdout and "rule met" in stdout.splitlines()[-3]
    table = jaxcal.files.io.read_table(out)
    assert tuple(table.header) == POSITION_COLUMNS
    assert table.numeric(["position"])[:, 0].tolist() == list(range(36))
    # each row is the mean of 100 still samples of its own position
    pos = table.numeric(["position", "t_start", "t_end", "samples"])
    idx = np.rint(pos[:, 1] * s.rate).astype(int)
    assert (s.position[idx] == pos[:, 0]).all() and (s.position[idx + 99] == pos[:, 0]).all()
    assert (pos[:, 3] == 100).all()
    # acc_sd and mag_sd: the largest axis's sample sd of the 100 samples averaged
    sds = table.numeric(["acc_sd", "mag_sd"])
    for k in (0, 17, 35):
        window = adis.decode_burst(s.words()[idx[k]:idx[k] + 100])
        assert sds[k, 0] == pytest.approx(window.acc.std(axis=0, ddof=1).max(), rel=1e-12)
        assert sds[k, 1] == pytest.approx(window.mag.std(axis=0, ddof=1).max(), rel=1e-12)
    for sensor, ref in (("acc", 1000.0), ("mag", s.reference["mag"])):
        positions = jaxcal.read_positions(out, sensor)
        assert len(positions.xyz) == 36
        result = jaxcal.calibrate(positions.xyz, ref)
        assert result.converged
        est, truth = model.to_dict(result.params), model.to_dict(s.truth[sensor])
        for k in est:
            # within 5 Cramér–Rao standard deviations of the truth ...
            assert abs(est[k] - truth[k]) <= 5 * result.crb_sd[k], (sensor, k, est[k], truth[k])
        # ... and far closer to it than doing nothing
        ident = model.to_dict(model.Params.identity())
        assert sum(abs(est[k] - truth[k]) for k in est if k.startswith("b_")) < \
               0.1 * sum(abs(ident[k] - truth[k]) for k in est if k.startswith("b_"))


def test_capture_resumes_after_the_port_vanished(run_cli, tmp_path):
    out = tmp_path / "positions.csv"
    hold, move = 150, 40
    cut = 7 * (hold + move) + 60  # inside the hold of position 7
    with Emulator("stream", session(protocol="paper-mag"), faults=[f"disconnect@{cut}"]) as emu:
        code, stdout, stderr = _capture(run_cli, emu, out, protocol="paper-mag")
    assert code == 2 and "went away" in stderr
    assert jaxcal.files.io.read_table(out).numeric(["position"])[:, 0].tolist() == list(range(7))
    # without --resume the file is protected
    code, _, stderr = _capture(run_cli, emu, out, protocol="paper-mag")
    assert code == 2 and "pass --resume" in stderr
    # an incomplete last line (a crash while writing) is cut off on resume
    with open(out, "a") as f:
        f.write("7,12.5,3")
    rest = session(protocol="paper-mag", start_position=7)
    with Emulator("stream", rest) as emu2:
        code, stdout, stderr = _capture(run_cli, emu2, out, "--resume", protocol="paper-mag")
    assert code == 0, stderr
    assert "resuming" in stdout and "7 of 21 positions already captured" in stdout
    assert "dropped an incomplete last line" in stdout
    assert "21 of 21 positions (14 in this session)" in stdout
    positions = jaxcal.read_positions(out, "mag")
    assert positions.position_ids.tolist() == list(range(21))
    full = session(protocol="paper-mag")
    for k in (3, 7, 20):  # the means match the still samples of the right position
        expect = full.mag[full.position == k].mean(axis=0)
        assert np.abs(positions.xyz[k] - expect).max() < 1.0
    # resuming a finished session is a no-op
    with Emulator("stream", rest) as emu3:
        code, stdout, _ = _capture(run_cli, emu3, out, "--resume", protocol="paper-mag")
    assert code == 0 and "all 21 positions are captured" in stdout


def test_capture_resumes_a_file_written_before_mag_sd(tmp_path):
    """A positions file begun before the `mag_sd` column existed goes on in its own columns:
    a row never has more cells than its header."""
    out = tmp_path / "p.csv"
    old = [{**{c: 1.0 for c in LEGACY_POSITION_COLUMNS}, "position": k, "samples": 50} for k in range(7)]
    write_positions(out, old, LEGACY_POSITION_COLUMNS)
    said = []
    rest = session(protocol="9", hold=400, move=20, seed=2, start_position=7)
    with Emulator("stream", rest, rate=adis.FULL_RATE_HZ) as emu:
        with StreamBridge(emu.path) as br:
            res = capture(br, out, protocol="9", samples=50, resume=True, auto=True, say=said.append)
    assert res.done == 9 and res.new == 2
    table = jaxcal.files.io.read_table(out)
    assert tuple(table.header) == LEGACY_POSITION_COLUMNS and "mag_sd" not in table.header
    assert table.numeric(["position"])[:, 0].tolist() == list(range(9))
    got = jaxcal.read_positions(out, "acc")
    assert np.abs(got.xyz[8] - rest.acc[rest.position == 8].mean(axis=0)).max() < 5.0


def test_capture_refuses_to_resume_a_file_it_did_not_write(tmp_path):
    out = tmp_path / "p.csv"
    out.write_text("position,acc_x,acc_y,acc_z\n0,1,2,3\n")
    with pytest.raises(jaxcal.InputError, match="not a positions file written by jaxcal capture"):
        captured_positions(out, "9", resume=True, say=lambda s: None)


def test_capture_over_usb_iss(run_cli, tmp_path):
    s = session(protocol="9", hold=120, move=20, seed=1)
    out = tmp_path / "positions.csv"
    with Emulator("usb-iss", s) as emu:
        code, stdout, stderr = _capture(run_cli, emu, out, "--samples", 100, protocol="9", bridge="usb-iss")
    assert code == 0, stderr
    got = jaxcal.read_positions(out, "acc")
    for k in range(9):
        assert np.abs(got.xyz[k] - s.acc[s.position == k].mean(axis=0)).max() < 5.0


def test_capture_gives_up_when_never_still(run_cli, tmp_path):
    shaky = make_session(protocol="9", hold=400, move=20, noise_sd={"acc": 80.0, "mag": 1.0})
    with Emulator("stream", shaky, rate=adis.FULL_RATE_HZ) as emu:
        code, stdout, stderr = _capture(run_cli, emu, tmp_path / "p.csv", "--still-timeout", 0.3, protocol="9")
    assert code == 2
    assert "position 0: the unit was not still for 100 samples within 0.3 s" in stderr
    assert "acc sd" in stderr and "limit 30" in stderr


def test_capture_prompts_and_stops_on_q(tmp_path):
    out = tmp_path / "p.csv"
    asked, said = [], []
    answers = iter(["", "", "q"])

    def ask(prompt):
        asked.append(prompt)
        return next(answers)

    with Emulator("stream", session(protocol="9", hold=400, move=20, seed=2), rate=adis.FULL_RATE_HZ, loop=True) as emu:
        with StreamBridge(emu.path) as br:
            res = capture(br, out, protocol="9", samples=50, ask=ask, say=said.append)
    assert len(asked) == 3 and asked[0].startswith("position 1/9 (0): place the unit") and "press Enter" in asked[0]
    assert res.done == 2 and res.new == 2
    assert any("continue with --resume" in s for s in said)
    assert len(jaxcal.files.io.read_table(out).rows) == 2


def test_capture_prompt_on_closed_stdin(tmp_path):
    def ask(prompt):
        raise EOFError

    with Emulator("stream", session()) as emu:
        with StreamBridge(emu.path) as br:
            with pytest.raises(jaxcal.InputError, match="stdin closed.*--auto"):
                capture(br, tmp_path / "p.csv", protocol="paper-acc", ask=ask, say=lambda s: None)


def test_protocols_and_coverage():
    assert parse_protocol("paper-acc") == ("paper", ("acc",), 36)
    assert parse_protocol("paper-mag") == ("paper", ("mag",), 21)
    assert parse_protocol("12") == ("random", ("acc", "mag"), 12)
    steps = protocol_steps("paper-acc")
    assert len(steps) == 36 and steps[13].startswith("about y, 30°")
    rng = np.random.default_rng(0)
    C = protocol_rotations("paper", "acc", None, rng)
    gravity = np.einsum("mji,j->mi", C, [0.0, 0.0, -1000.0])
    # the count is the one jaxcal calibrate checks (jaxcal.core.diagnostics.coverage)
    from jaxcal.core import diagnostics
    np.testing.assert_array_equal(coverage(gravity), np.asarray(diagnostics.coverage(gravity)))
    assert format_coverage(coverage(gravity), "acc").endswith("rule met")
    one_sweep = coverage(gravity[:12])
    short = int(np.maximum(0, 3 - one_sweep).sum())
    assert short > 0 and format_coverage(one_sweep, "acc").endswith(f"— {short} more needed")
    assert format_coverage(coverage(gravity[:0]), "acc").endswith("36 more needed")
    # -z is -b (index 3) in the y-z plane of axis x, -a (index 2) in the z-x plane of axis y
    assert "x: 0/0/0/1; y: 0/0/1/0; z: 0/0/0/0" in format_coverage(coverage([[0.0, 0.0, -1000.0]]), "acc")


# --- segment -----------------------------------------------------------------------------

def _write_recording(path, s, keep=None):
    w = s.words()
    idx = np.arange(len(w)) if keep is None else keep
    batch = Batch(idx / s.rate, idx, w[idx], np.zeros(len(idx), dtype=np.int64))
    with open(path, "w") as f:
        f.write(",".join(RECORD_COLUMNS) + "\n" + format_rows(batch, adis.decode_burst(batch.words)))
    return idx


def test_segment_finds_every_still_interval_and_rejects_short_ones(run_cli, tmp_path):
    s = session()
    rec = tmp_path / "rec.csv"
    # shorten position 5's still interval to 80 samples: still (>= --window 64) but too short to average
    keep = np.flatnonzero((s.position != 5) | (np.cumsum(s.position == 5) <= 80))
    idx = _write_recording(rec, s, keep)
    out = tmp_path / "positions.csv"
    code, stdout, stderr = run_cli("segment", rec, "--out", out)
    assert code == 0, stderr
    assert "found 35 still intervals" in stdout and "rejected 1 shorter than 100 samples" in stdout
    got = jaxcal.read_positions(out, "acc")
    pos = s.position[idx]
    expected = [k for k in range(36) if k != 5]
    for row, k in zip(got.xyz, expected):
        assert np.abs(row - s.acc[s.position == k].mean(axis=0)).max() < 3.0
    table = jaxcal.files.io.read_table(out)
    n = table.numeric(["samples"])[:, 0]
    assert (n >= 100).all() and (n <= 150 + 10).all()
    assert len(pos) == len(idx)


def test_segment_then_calibrate(run_cli, tmp_path):
    s = session(preset="adis16405-random", seed=3)
    rec = tmp_path / "rec.csv"
    _write_recording(rec, s)
    out = tmp_path / "positions.csv"
    code, stdout, stderr = run_cli("segment", rec, "--out", out)
    assert code == 0 and "found 36 still intervals" in stdout
    result = jaxcal.calibrate(jaxcal.read_positions(out, "acc").xyz, 1000.0)
    est, truth = model.to_dict(result.params), model.to_dict(s.truth["acc"])
    assert all(abs(est[k] - truth[k]) <= 5 * result.crb_sd[k] for k in est), (est, truth)
    # a full-sensor file tells the noise within its positions for both sensors (`mag_sd` too)
    assert tuple(jaxcal.files.io.read_table(out).header) == POSITION_COLUMNS
    samples = np.median(jaxcal.files.io.read_table(out).numeric(["samples"])[:, 0])
    for sensor in ("acc", "mag"):
        # the largest of three axes' sample sds, over √samples: a little above noise / √samples
        expect = DATASHEET[sensor]["noise_sd"] / np.sqrt(samples)
        assert 0.95 < jaxcal.read_positions(out, sensor).mean_sd / expect < 1.3, sensor


def test_segment_with_nothing_still(run_cli, tmp_path):
    s = make_session(protocol="9", hold=80, move=20, seed=5)
    rec = tmp_path / "rec.csv"
    _write_recording(rec, s)
    code, stdout, stderr = run_cli("segment", rec, "--out", tmp_path / "p.csv")
    assert code == 2 and "no still interval of at least 100 samples" in stderr and "rejected 9" in stderr


def test_segment_needs_the_record_columns(run_cli, tmp_path):
    f = tmp_path / "x.csv"
    f.write_text("acc_x,acc_y,acc_z\n1,2,3\n")
    code, _, stderr = run_cli("segment", f, "--out", tmp_path / "p.csv")
    assert code == 2 and "gyro_x" in stderr


def test_window_sd_and_still_intervals():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3)) * [1, 2, 3] + 1000.0
    sd = window_sd(x, 50)
    ref = np.array([x[i:i + 50].std(axis=0, ddof=1) for i in range(251)])
    np.testing.assert_allclose(sd, ref, rtol=1e-9)
    gyro = rng.normal(scale=0.9, size=(500, 3))
    acc = rng.normal(scale=9.0, size=(500, 3))
    gyro[200:260] += 100 * np.sin(np.linspace(0, np.pi, 60))[:, None]
    ints = find_still_intervals(gyro, acc, window=32, crit=Stillness())
    assert len(ints) == 2 and ints[0][0] == 0 and ints[1][1] == 500
    # the edges: within a few samples of the motion (its first and last samples are slow)
    assert 195 <= ints[0][1] <= 205 and 255 <= ints[1][0] <= 265


@pytest.mark.parametrize("protocol,n", [("paper-acc", 36), ("paper-mag", 21), ("7", 7)])
def test_emulator_session_has_the_protocol_positions(protocol, n):
    from jaxcal.sim import emulator

    s = emulator.make_session(protocol=protocol, hold=5, move=2)
    assert len(np.unique(s.position[s.position >= 0])) == n


# --- start-up without JAX, exit codes, help (issue 16) -----------------------------------

_NO_JAX_CHILD = ("import sys; from jaxcal.cli import main; code = main(sys.argv[1:]); "
                 "print('loaded:', sorted(m for m in ('jax', 'jaxlib', 'optimistix', 'emcee') if m in sys.modules)); "
                 "sys.exit(code)")


def test_record_loads_no_jax(tmp_path):
    out = tmp_path / "rec.csv"
    with Emulator("usb-iss", session()) as emu:
        proc = subprocess.run([sys.executable, "-c", _NO_JAX_CHILD, "record", "--port", emu.path, "--bridge", "usb-iss",
                               "--out", str(out), "--count", "50"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "loaded: []" in proc.stdout
    assert_matches_sent(read_record(out), emu.sent[:50])


def test_segment_loads_no_jax(tmp_path):
    rec = tmp_path / "rec.csv"
    _write_recording(rec, session())
    proc = subprocess.run([sys.executable, "-c", _NO_JAX_CHILD, "segment", str(rec), "--out", str(tmp_path / "p.csv")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "found 36 still intervals" in proc.stdout and "loaded: []" in proc.stdout


def test_the_no_jax_check_can_fail(tmp_path):
    # the same child, on a command that does load JAX, reports it
    proc = subprocess.run([sys.executable, "-c", _NO_JAX_CHILD, "simulate", "--sensor", "acc", "--seed", "1",
                           "--out", str(tmp_path / "a.csv")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "'jax'" in proc.stdout.splitlines()[-1]


def test_an_unexpected_error_exits_1_with_a_traceback(tmp_path):
    """Exit code 1 is a bug (an exception jaxcal did not expect), never bad input."""
    child = ("import sys; import jaxcal.device.recording as r; "
             "r.record = lambda *a, **k: 1 / 0; "
             "from jaxcal.cli import main; sys.exit(main(sys.argv[1:]))")
    with Emulator("stream", session()) as emu:
        proc = subprocess.run([sys.executable, "-c", child, "record", "--port", emu.path, "--bridge", "stream",
                               "--out", str(tmp_path / "r.csv"), "--count", "5"], capture_output=True, text=True,
                              timeout=120)
    assert proc.returncode == 1
    assert "Traceback" in proc.stderr and "ZeroDivisionError" in proc.stderr


def test_record_help_states_the_rules(run_cli):
    code, out, err = run_cli("record", "--help")
    assert code == 0
    for text in ("Exit codes: 0 stopped by --count/--duration; 1 an unexpected internal error",
                 "2 bad arguments, or the bridge failed", "130 Ctrl-C",
                 "bit k = word k\nin burst order (bit 0 SUPPLY, 1-3 X/Y/ZGYRO",
                 "at most 3 tries, each waiting min(1 s, timeout/3)", "only what DIAG_STAT flags may be out of range",
                 "d = (seq - previous) mod 65536, d = 1 is the next frame, 2..32768 a gap of d-1, and 0 or\n>= 32769 a bridge restart",
                 "LF or CR LF line ends; blank lines skipped; no underscores",
                 "seq starts at the first frame's own\ncounter"):
        assert text in out, text
