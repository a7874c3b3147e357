"""Files: the positions CSV reader (every error path), CSV writing, the calibration JSON."""

import io as stdio
import json
import re

import numpy as np
import pytest

from jaxcal.files import io
from jaxcal.core import model
from jaxcal.errors import InputError


def xyz_rows(n, start=0):
    """n distinct x,y,z rows."""
    return "".join(f"{i + 0.5},{2 * i + 0.25},{-i - 1.0}\n" for i in range(start, start + n))


# --- read_positions: what it accepts ------------------------------------------------------

def test_xyz_file(write_text):
    path = write_text("p.csv", "x,y,z\n" + xyz_rows(10))
    pos = io.read_positions(path)
    assert pos.xyz.shape == (10, 3)
    np.testing.assert_array_equal(pos.xyz[3], [3.5, 6.25, -4.0])
    assert pos.sensor is None and pos.units is None and pos.dropped == 0
    np.testing.assert_array_equal(pos.samples_per_position, np.ones(10))
    assert pos.path == str(path)
    # --sensor on an x,y,z file says what the numbers are.
    pos = io.read_positions(path, "mag")
    assert pos.sensor == "mag" and pos.units == "mG"


def test_recorder_columns_pick_the_sensor_and_ignore_other_columns(write_text):
    body = "".join(f"{i},{i}.5,{i + 1000},{i + 1},{i + 2},7,{i * 10},{i * 10 + 1},{i * 10 + 2}\n"
                   for i in range(12))
    path = write_text("r.csv", "t,time_s,temp,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n" + body)
    acc = io.read_positions(path, "acc")
    mag = io.read_positions(path, "mag")
    assert (acc.sensor, acc.units, mag.sensor, mag.units) == ("acc", "mg", "mag", "mG")
    np.testing.assert_array_equal(acc.xyz[4], [5, 6, 7])
    np.testing.assert_array_equal(mag.xyz[4], [40, 41, 42])


def test_a_single_sensor_needs_no_sensor_argument(write_text):
    path = write_text("m.csv", "mag_x,mag_y,mag_z,extra\n" + "".join(f"{i},{i + 1},{i + 2},x\n" for i in range(9)))
    pos = io.read_positions(path)
    assert pos.sensor == "mag" and pos.units == "mG" and pos.xyz.shape == (9, 3)


def test_whitespace_and_blank_lines(write_text):
    path = write_text("w.csv", " x , y , z \n" + "1, 2 ,3\n\n" + xyz_rows(9, start=1) + "\n")
    pos = io.read_positions(path)
    assert pos.xyz.shape == (10, 3)
    np.testing.assert_array_equal(pos.xyz[0], [1, 2, 3])


def test_position_column_groups_and_averages(write_text):
    # Position ids out of order and interleaved; ids come back in order of first appearance.
    rows = []
    expected = {}
    for p in [5, 2, 9, 0, 7, 3, 8, 1, 4, 6]:
        vals = [np.array([p, 10 * p, -p], float) + d for d in (np.array([1, 2, 3.0]), np.array([-1, 0, 1.0]),
                                                             np.array([3, 1, 2.0]))]
        expected[p] = np.mean(vals, axis=0)
        rows += [(p, v) for v in vals]
    rng = np.random.default_rng(40)
    order = rng.permutation(len(rows))
    text = "position,x,y,z\n" + "".join(f"{rows[i][0]},{rows[i][1][0]},{rows[i][1][1]},{rows[i][1][2]}\n"
                                        for i in order)
    pos = io.read_positions(write_text("g.csv", text))
    first_seen = list(dict.fromkeys(rows[i][0] for i in order))
    np.testing.assert_array_equal(pos.position_ids, first_seen)
    np.testing.assert_array_equal(pos.samples_per_position, [3] * 10)
    for pid, xyz in zip(pos.position_ids, pos.xyz):
        np.testing.assert_allclose(xyz, expected[int(pid)], rtol=1e-15)


def test_group_mean_counts():
    ids, means, counts = io.group_mean(np.array([3, 1, 3, 3]), np.array([[1.0], [5.0], [2.0], [6.0]]))
    np.testing.assert_array_equal(ids, [3, 1])
    np.testing.assert_array_equal(means[:, 0], [3.0, 5.0])
    np.testing.assert_array_equal(counts, [3, 1])


# --- read_positions: each error path -------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        io.read_positions(tmp_path / "nope.csv")


def test_empty_file(write_text):
    with pytest.raises(InputError, match="empty"):
        io.read_positions(write_text("e.csv", ""))


def test_header_only(write_text):
    with pytest.raises(InputError, match="header but no data rows"):
        io.read_positions(write_text("h.csv", "x,y,z\n"))


def test_missing_columns_lists_the_header(write_text):
    with pytest.raises(InputError, match=r"no x,y,z .* columns \(header: a,b,c\)"):
        io.read_positions(write_text("c.csv", "a,b,c\n" + xyz_rows(10)))


def test_missing_columns_of_the_sensor_asked_for_are_named(write_text):
    path = write_text("c.csv", "acc_x,acc_y,mag_x,mag_y,mag_z\n" + "".join("1,2,3,4,5\n" for _ in range(10)))
    with pytest.raises(InputError, match=r"--sensor acc needs columns acc_z"):
        io.read_positions(path, "acc")


def test_unknown_sensor(write_text):
    with pytest.raises(InputError, match="unknown sensor 'gyro'"):
        io.read_positions(write_text("p.csv", "x,y,z\n" + xyz_rows(10)), "gyro")


def test_both_acc_and_mag_without_sensor(write_text):
    path = write_text("b.csv", "acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n" + "".join("1,2,3,4,5,6\n" for _ in range(10)))
    with pytest.raises(InputError, match="both acc_\\* and mag_\\* columns; say which with --sensor"):
        io.read_positions(path)


def test_non_numeric_cell_names_line_and_column(write_text):
    text = "x,y,z\n" + xyz_rows(4) + "1.0,abc,3.0\n" + xyz_rows(6)
    with pytest.raises(InputError, match=r"line 6, column 'y': 'abc' is not a number"):
        io.read_positions(write_text("n.csv", text))


def test_empty_cell_is_not_a_number(write_text):
    text = "x,y,z\n" + xyz_rows(2) + "1.0,2.0,\n" + xyz_rows(8)
    with pytest.raises(InputError, match=r"line 4, column 'z': '' is not a number"):
        io.read_positions(write_text("n.csv", text))


def test_non_numeric_position_id(write_text):
    text = "position,x,y,z\n" + "".join(f"{i},1,2,3\n" for i in range(9)) + "p9,1,2,3\n"
    with pytest.raises(InputError, match=r"line 11, column 'position': 'p9' is not a number"):
        io.read_positions(write_text("n.csv", text))


@pytest.mark.parametrize("bad", ["nan", "NaN", "inf", "-inf", "1e999"])
def test_nan_or_inf_row_names_the_line(write_text, bad):
    # A blank line before the bad row: line numbers are file lines, not row indices.
    text = "x,y,z\n" + xyz_rows(3) + "\n" + f"1.0,{bad},3.0\n" + xyz_rows(8, start=3) + "2,nan,1\n"
    with pytest.raises(InputError, match=r"line 6 has a NaN or infinite value \(2 such row\(s\)\).*--drop-invalid"):
        io.read_positions(write_text("n.csv", text))


@pytest.mark.parametrize("bad", ["nan", "inf"])
def test_nan_position_id_names_the_line(write_text, bad):
    # Not silently one more position made of every row whose id is NaN.
    text = "position,x,y,z\n" + "".join(f"{i},{i},1,1\n" for i in range(10)) + f"{bad},5,5,5\n{bad},7,7,7\n"
    path = write_text("n.csv", text)
    with pytest.raises(InputError, match=r"line 12 has a NaN or infinite value \(2 such row\(s\)\)"):
        io.read_positions(path)
    pos = io.read_positions(path, drop_invalid=True)
    assert pos.dropped == 2 and pos.xyz.shape == (10, 3) and np.all(np.isfinite(pos.position_ids))
    text = "position," + PAIR_HEADER + f"0,0,0,-1000,200,0,400\n{bad},0,0,-1000,200,0,400\n"
    with pytest.raises(InputError, match=r"line 3 has a NaN"):
        io.read_pairs(write_text("p.csv", text))
    acc, _, ids, invalid = io.read_pairs(write_text("p.csv", text), drop_invalid=True)
    assert invalid == 1 and acc.shape == (1, 3)
    np.testing.assert_array_equal(ids, [0])


def test_utf8_byte_order_mark(tmp_path):
    # Spreadsheets save "CSV UTF-8" with a byte order mark before the header.
    path = tmp_path / "bom.csv"
    path.write_text("x,y,z\n" + xyz_rows(10), encoding="utf-8-sig")
    pos = io.read_positions(path)
    assert pos.xyz.shape == (10, 3)


def test_drop_invalid_skips_and_counts(write_text):
    text = "x,y,z\n" + xyz_rows(5) + "nan,1,1\n" + xyz_rows(5, start=5) + "1,inf,1\n"
    pos = io.read_positions(write_text("d.csv", text), drop_invalid=True)
    assert pos.dropped == 2
    assert pos.xyz.shape == (10, 3) and np.all(np.isfinite(pos.xyz))
    np.testing.assert_array_equal(pos.xyz[5], [5.5, 10.25, -6.0])


def test_drop_invalid_within_positions(write_text):
    text = "position,x,y,z\n" + "".join(f"{i},{i},1,1\n{i},{i + 2},1,1\n" for i in range(9)) + "4,nan,1,1\n"
    pos = io.read_positions(write_text("d.csv", text), drop_invalid=True)
    assert pos.dropped == 1
    np.testing.assert_array_equal(pos.samples_per_position[4], 2)
    np.testing.assert_array_equal(pos.xyz[4], [5.0, 1.0, 1.0])


def test_fewer_than_nine_positions(write_text):
    with pytest.raises(InputError, match=r"8 position\(s\) after reading; the nine-parameter model needs at least 9"):
        io.read_positions(write_text("f.csv", "x,y,z\n" + xyz_rows(8)))
    # Nine rows of three positions are three positions.
    text = "position,x,y,z\n" + "".join(f"{i % 3},{i},1,1\n" for i in range(9))
    with pytest.raises(InputError, match=r"3 position\(s\)"):
        io.read_positions(write_text("g.csv", text))


def test_fewer_than_nine_after_dropping_says_so(write_text):
    text = "x,y,z\n" + xyz_rows(8) + "nan,1,1\n"
    with pytest.raises(InputError, match=r"8 position\(s\) after reading \(1 invalid row\(s\) dropped\)"):
        io.read_positions(write_text("f.csv", text), drop_invalid=True)


def test_min_positions_setting(write_text):
    pos = io.read_positions(write_text("f.csv", "x,y,z\n" + xyz_rows(4)), min_positions=4)
    assert pos.xyz.shape == (4, 3)


def test_ragged_row(write_text):
    text = "x,y,z\n" + xyz_rows(3) + "1,2\n" + xyz_rows(6)
    with pytest.raises(InputError, match=r"line 5 has 2 cells but the header has 3"):
        io.read_positions(write_text("r.csv", text))
    text = "x,y,z\n" + xyz_rows(6) + "1,2,3,4\n"
    with pytest.raises(InputError, match=r"line 8 has 4 cells"):
        io.read_positions(write_text("r2.csv", text))


def test_binary_file(tmp_path):
    path = tmp_path / "b.csv"
    path.write_bytes(b"\xff\xfe\x00\x81binary\x00\x9c")
    with pytest.raises(InputError, match="not a text CSV file"):
        io.read_positions(path)


def test_input_error_is_a_value_error():
    assert issubclass(InputError, ValueError)


# --- read_pairs ---------------------------------------------------------------------------------

PAIR_HEADER = "acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n"


def test_read_pairs_rows(write_text):
    text = PAIR_HEADER + "".join(f"{i},0,-1000,200,{i},400\n" for i in range(3))
    acc, mag, ids, invalid = io.read_pairs(write_text("p.csv", text))
    assert ids is None and invalid == 0
    np.testing.assert_array_equal(acc[:, 0], [0, 1, 2])
    np.testing.assert_array_equal(mag[:, 1], [0, 1, 2])


def test_read_pairs_missing_columns_named(write_text):
    with pytest.raises(InputError, match=r"heading needs columns mag_y, mag_z"):
        io.read_pairs(write_text("p.csv", "acc_x,acc_y,acc_z,mag_x\n1,2,3,4\n"))


def test_read_pairs_positions_average(write_text):
    text = "position," + PAIR_HEADER + "".join(f"{p},{v},0,-1000,200,0,400\n" for p, v in
                                              [(1, 1.0), (0, 5.0), (1, 3.0), (0, 7.0)])
    acc, mag, ids, invalid = io.read_pairs(write_text("p.csv", text))
    np.testing.assert_array_equal(ids, [1, 0])
    np.testing.assert_array_equal(acc[:, 0], [2.0, 6.0])


def test_read_pairs_nan_row_and_drop_invalid(write_text):
    text = PAIR_HEADER + "0,0,-1000,200,0,400\n" + "0,nan,-1000,200,0,400\n" + "0,0,-1000,200,0,400\n"
    path = write_text("p.csv", text)
    with pytest.raises(InputError, match="line 3 has a NaN"):
        io.read_pairs(path)
    acc, mag, ids, invalid = io.read_pairs(path, drop_invalid=True)
    assert invalid == 1 and acc.shape == (3, 3)  # rows line up with input rows
    assert np.isnan(acc[1]).all() and np.isnan(mag[1]).all() and np.isfinite(acc[[0, 2]]).all()


def test_read_pairs_drop_invalid_leaves_rows_out_of_position_means(write_text):
    text = "position," + PAIR_HEADER + "0,1,0,-1000,200,0,400\n0,inf,0,-1000,200,0,400\n0,3,0,-1000,200,0,400\n"
    acc, mag, ids, invalid = io.read_pairs(write_text("p.csv", text), drop_invalid=True)
    assert invalid == 1
    np.testing.assert_array_equal(acc, [[2.0, 0.0, -1000.0]])
    text = "position," + PAIR_HEADER + "0,nan,0,-1000,200,0,400\n"
    with pytest.raises(InputError, match="no valid rows"):
        io.read_pairs(write_text("q.csv", text), drop_invalid=True)


# --- write_csv ------------------------------------------------------------------------------

def test_write_csv_round_trips_floats_exactly(tmp_path):
    rng = np.random.default_rng(41)
    cols = {"position": np.arange(50), "x": rng.normal(size=50) * 1e3, "y": rng.normal(size=50) * 1e-7,
            "z": rng.normal(size=50)}
    path = tmp_path / "w.csv"
    io.write_csv(path, cols)
    table = io.read_table(path)
    assert table.header == ["position", "x", "y", "z"]
    np.testing.assert_array_equal(table.numeric(["x", "y", "z"]), np.stack([cols["x"], cols["y"], cols["z"]], axis=1))
    assert table.text("position")[7] == "7"  # integers stay integers


def test_write_csv_to_an_open_file():
    buf = stdio.StringIO()
    io.write_csv(buf, {"a": np.array([1.5, 2.0]), "b": np.array([3, 4])})
    assert buf.getvalue().splitlines() == ["a,b", "1.5,3", "2.0,4"]


# --- calibration JSON ------------------------------------------------------------------------

def record(**over):
    p = model.Params(0.002, -0.001, 0.0005, [1.01, 0.99, 1.002], [-0.7, 0.8, 0.2])
    kw = dict(sensor="mag", units="mG", reference=481.25, method="lm", params=model.to_dict(p),
              sigma_before=1234.5, sigma_after=12.5, rmse_before=1.9, rmse_after=0.4,
              converged=True, iterations=7, n_positions=21)
    kw.update(over)
    return io.calibration_record(**kw)


def test_calibration_record_has_the_contract_keys_in_order():
    rec = record(crb_sd={"b_x": 0.1})
    assert list(rec)[: len(io.CALIBRATION_KEYS)] == list(io.CALIBRATION_KEYS)
    assert rec["format"] == "jaxcal.calibration" and rec["version"] == 1
    assert list(rec["params"]) == list(model.PARAM_KEYS)
    assert rec["crb_sd"] == {"b_x": 0.1}  # later issues add keys after the contract


def test_calibration_json_round_trip(tmp_path):
    p = model.Params(0.002, -0.001, 0.0005, [1.01, 0.99, 1.002], [-0.7, 0.8, 0.2])
    rec = record(params=model.to_dict(p), extra_key=[1, 2])
    path = tmp_path / "cal.json"
    io.save_json(path, rec)
    back = io.load_calibration(path)
    assert back == rec
    q = model.from_dict(back["params"])
    np.testing.assert_allclose(np.asarray(model.to_vector(q)), np.asarray(model.to_vector(p)), rtol=1e-15)
    assert json.loads(path.read_text())["params"]["alpha_yx_deg"] == pytest.approx(np.degrees(0.002), rel=1e-15)


def test_non_finite_statistics_are_written_as_null(tmp_path):
    rec = record(sigma_before=float("inf"), rmse_after=float("nan"))
    assert rec["sigma_before"] is None and rec["rmse_after"] is None
    path = tmp_path / "cal.json"
    io.save_json(path, rec)  # strict JSON: no NaN or Infinity tokens
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()
    assert io.load_calibration(path)["sigma_before"] is None


def write_json(tmp_path, obj, name="cal.json"):
    path = tmp_path / name
    path.write_text(json.dumps(obj))
    return path


def test_load_calibration_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        io.load_calibration(tmp_path / "none.json")


def test_load_calibration_not_json(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        io.load_calibration(path)


def test_load_calibration_not_an_object(tmp_path):
    with pytest.raises(InputError, match="expected a JSON object"):
        io.load_calibration(write_json(tmp_path, [1, 2, 3]))


def test_load_calibration_wrong_format(tmp_path):
    with pytest.raises(InputError, match=r"format is 'jaxcal.truth', expected 'jaxcal.calibration'"):
        io.load_calibration(write_json(tmp_path, record(format="jaxcal.truth")))
    rec = record()
    del rec["format"]
    with pytest.raises(InputError, match=r"format is None"):
        io.load_calibration(write_json(tmp_path, rec))


@pytest.mark.parametrize("version", [2, 0, "1", None, True])  # JSON true == 1 in Python
def test_load_calibration_wrong_version(tmp_path, version):
    rec = record()
    rec["version"] = version
    with pytest.raises(InputError, match=r"version .* is not supported"):
        io.load_calibration(write_json(tmp_path, rec))


@pytest.mark.parametrize("key", [k for k in io.CALIBRATION_KEYS if k not in ("format", "version")])
def test_load_calibration_names_each_missing_key(tmp_path, key):
    rec = record()
    del rec[key]
    with pytest.raises(InputError, match=rf"missing key\(s\) {key}$"):
        io.load_calibration(write_json(tmp_path, rec))


def test_load_calibration_names_all_missing_keys(tmp_path):
    rec = record()
    del rec["units"], rec["n_positions"]
    with pytest.raises(InputError, match=r"missing key\(s\) units, n_positions"):
        io.load_calibration(write_json(tmp_path, rec))


@pytest.mark.parametrize("key", model.PARAM_KEYS)
def test_load_calibration_names_each_missing_param_key(tmp_path, key):
    rec = record()
    del rec["params"][key]
    with pytest.raises(InputError, match=rf"params lack {key}$"):
        io.load_calibration(write_json(tmp_path, rec))


def test_load_calibration_params_not_an_object(tmp_path):
    rec = record()
    rec["params"] = [1.0] * 9
    with pytest.raises(InputError, match="'params' must be an object"):
        io.load_calibration(write_json(tmp_path, rec))


@pytest.mark.parametrize("value", ["1.0", None, [1.0], True])
def test_load_calibration_params_must_be_numbers(tmp_path, value):
    rec = record()
    rec["params"]["sf_y"] = value
    with pytest.raises(InputError, match="params sf_y must be finite numbers"):
        io.load_calibration(write_json(tmp_path, rec))


def test_load_calibration_params_must_be_finite(tmp_path):
    rec = record()
    path = tmp_path / "cal.json"
    rec["params"]["b_x"] = float("nan")
    path.write_text(json.dumps(rec))  # Python's json writes NaN; a hand-edited file may too
    with pytest.raises(InputError, match="params b_x must be finite numbers"):
        io.load_calibration(path)


# --- natural mistakes (issue 19) --------------------------------------------------------------

def _sphere(n=24, r=1000.0, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return r * d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("sep", [";", "\t"])
def test_a_semicolon_or_tab_separated_file_is_read(write_text, sep):
    y = _sphere()
    text = sep.join(["acc_x", "acc_y", "acc_z"]) + "\n" + "\n".join(sep.join(repr(float(v)) for v in r) for r in y) + "\n"
    pos = io.read_positions(write_text("semi.csv", text))
    np.testing.assert_array_equal(pos.xyz, y)


def test_a_decimal_comma_is_named(write_text):
    with pytest.raises(InputError, match=r"line 2, column 'acc_x': '1,5' has a decimal comma; write numbers with a "
                                         r"decimal point \(1\.5\)"):
        io.read_positions(write_text("dc.csv", "acc_x;acc_y;acc_z\n1,5;2;3\n"))


def test_drop_invalid_skips_empty_cells_and_without_it_the_cell_is_named(write_text):
    y = _sphere(12)
    rows = [",".join(repr(float(v)) for v in r) for r in y]
    rows[3] = f"{float(y[3, 0])!r},,{float(y[3, 2])!r}"
    path = write_text("gaps.csv", "x,y,z\n" + "\n".join(rows) + "\n")
    with pytest.raises(InputError, match=r"line 5, column 'y': '' is not a number \(the cell is empty: fill it, or pass --drop-invalid"):
        io.read_positions(path)
    pos = io.read_positions(path, drop_invalid=True)
    assert pos.dropped == 1 and len(pos.xyz) == 11
    np.testing.assert_array_equal(pos.xyz, np.delete(y, 3, axis=0))


def test_a_raw_recording_is_refused_with_the_segment_command(write_columns, run_cli):
    y = _sphere(30)
    path = write_columns("rec.csv", {"t": np.arange(30) / 819.2, "seq": np.arange(30), "acc_x": y[:, 0],
                                     "acc_y": y[:, 1], "acc_z": y[:, 2]})
    with pytest.raises(InputError, match=r"a raw recording \(30 samples with t and seq columns\).*jaxcal segment"):
        io.read_positions(path)
    assert len(io.read_positions(path, all_rows=True).xyz) == 30
    code, _, err = run_cli("calibrate", path, "--reference", 1000)
    assert code == 2 and "jaxcal segment" in err and "--all-rows" in err


@pytest.mark.parametrize("sep, named", [("|", "'|' (pipes)"), (":", "colons")])
def test_a_separator_that_is_not_read_is_named(write_text, sep, named):
    """A file separated by pipes or colons reads as one column: the message names the
    separator, not only the columns it then lacks."""
    y = _sphere()
    text = sep.join(["acc_x", "acc_y", "acc_z"]) + "\n" + "\n".join(sep.join(repr(float(v)) for v in r) for r in y) + "\n"
    with pytest.raises(InputError, match=r"the header is one column: its fields look separated by " + re.escape(named)
                       + r", and CSV fields are read separated by commas, semicolons, tabs or blanks"):
        io.read_positions(write_text("sep.csv", text), "acc")


@pytest.mark.parametrize("sep", [" ", "  ", "\t ", ","], ids=["space", "spaces", "mixed", "comma"])
@pytest.mark.parametrize("header", [True, False], ids=["header", "no-header"])
@pytest.mark.parametrize("lead", ["\n", " \t\n", "\r\n  \r\n"], ids=["blank", "whitespace", "crlf-whitespace"])
def test_blank_separated_and_headerless_xyz_files_are_read(write_text, sep, header, lead):
    """The text dumps of magnetometer loggers and ellipsoid-fit scripts (Magneto, mag_out.txt):
    three numbers a line, separated by blanks or commas, often without a header, sometimes
    after lines of blanks (the separator is judged on the first line that holds something:
    a whitespace-only line once made a blank-separated header one column and a headerless
    file's first row its header)."""
    y = _sphere()
    lines = ([sep.join("xyz")] if header else []) + [sep.join(repr(float(v)) for v in r) for r in y]
    pos = io.read_positions(write_text("dump.txt", lead + "\n".join(lines) + "\n\n"))
    np.testing.assert_array_equal(pos.xyz, y)
    assert pos.sensor is None


@pytest.mark.parametrize("lead", ["", "\n", " \t\n"], ids=["none", "blank", "whitespace"])
def test_a_quoted_csv_after_blank_lines_is_read(write_text, lead):
    """Quoted cells go through the csv module; its header is the same first line that holds
    anything (a blank row before it once became an empty header that every row mismatched)."""
    y = _sphere()
    text = lead + '"x","y","z"\n' + "\n".join(",".join(f'"{float(v)!r}"' for v in r) for r in y) + "\n"
    pos = io.read_positions(write_text("quoted.csv", text))
    np.testing.assert_array_equal(pos.xyz, y)


def test_a_headerless_file_with_other_than_three_numbers_is_refused(write_text):
    y = _sphere()
    text = "\n".join(",".join(repr(float(v)) for v in (i, *r)) for i, r in enumerate(y)) + "\n"
    with pytest.raises(InputError, match=r"the first line holds 4 numbers and no column names.*Add a header row"):
        io.read_positions(write_text("t.csv", text))


def test_a_bad_row_of_a_headerless_file_is_named_by_its_line(write_text):
    y = _sphere()
    rows = [" ".join(repr(float(v)) for v in r) for r in y]
    rows[4] = "1.0 2.0"
    with pytest.raises(InputError, match=r"line 5 has 2 cells but the header has 3"):
        io.read_positions(write_text("bad.txt", "\n".join(rows) + "\n"))


def test_a_raw_recording_given_to_compass_is_refused_with_the_segment_command(write_columns, run_cli):
    y = _sphere(30)
    path = write_columns("rec.csv", {"t": np.arange(30) / 819.2, "seq": np.arange(30), "acc_x": y[:, 0],
                                     "acc_y": y[:, 1], "acc_z": y[:, 2], "mag_x": y[:, 0] / 2, "mag_y": y[:, 1] / 2,
                                     "mag_z": y[:, 2] / 2})
    code, _, err = run_cli("compass", path, "--acc-reference", 1000, "--mag-reference", 500)
    assert code == 2 and f"`jaxcal segment {path} --out positions.csv` and fit the compass to positions.csv" in err, err
    assert "--all-rows" in err
