"""Shared pieces of the ingestion tests: cached emulator sessions, reading a record CSV back
into device codes, and comparing a recording with what the emulator sent."""

from __future__ import annotations

import csv
import functools

import numpy as np

from jaxcal.device import adis16405 as adis
from jaxcal.sim.emulator import make_session
from jaxcal.device.recording import RECORD_COLUMNS


@functools.lru_cache(maxsize=None)
def session(protocol="paper-acc", hold=150, move=40, seed=0, preset="adis16405-table1", start_position=0,
            supply_v=5.0):
    """A (cached) emulator session; the simulator's JAX work is done once per test run."""
    return make_session(protocol=protocol, hold=hold, move=move, seed=seed, preset=preset,
                        start_position=start_position, supply_v=supply_v)


def read_record(path) -> dict[str, np.ndarray]:
    """A record CSV as float columns; checks the header and that every row is complete."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == RECORD_COLUMNS
    body = rows[1:]
    assert all(len(r) == len(RECORD_COLUMNS) for r in body)
    data = np.array(body, dtype=float).reshape(-1, len(RECORD_COLUMNS))
    return {c: data[:, i] for i, c in enumerate(RECORD_COLUMNS)}


def record_codes(rec: dict, gyro_range: int = 300) -> np.ndarray:
    """The (n, 12) data codes that the decoded values of a recording stand for."""
    cols = [rec["supply_v"] / adis.SUPPLY_V_PER_LSB]
    cols += [rec[f"gyro_{a}"] / adis.GYRO_DPS_PER_LSB[gyro_range] for a in "xyz"]
    cols += [rec[f"acc_{a}"] / adis.ACC_MG_PER_LSB for a in "xyz"]
    cols += [rec[f"mag_{a}"] / adis.MAG_MG_PER_LSB for a in "xyz"]
    cols += [(rec["temp_c"] - adis.TEMP_C_AT_ZERO) / adis.TEMP_C_PER_LSB, rec["aux_v"] / adis.AUX_V_PER_LSB]
    codes = np.column_stack(cols)
    # the values are written to 10 significant digits: every code comes back exactly
    assert np.allclose(codes, np.rint(codes), atol=1e-6)
    return np.rint(codes).astype(np.int64)


def assert_matches_sent(rec: dict, frames, *, gyro_range: int = 300, stream_time: bool = False):
    """Every recorded row equals the frame the emulator sent: data codes, ND/EA flags of
    every word, DIAG_STAT, and (stream) sequence number and timestamp."""
    assert len(rec["seq"]) == len(frames)
    words = np.array([f.words for f in frames], dtype=np.uint16).reshape(-1, adis.BURST_WORDS)
    np.testing.assert_array_equal(record_codes(rec, gyro_range), adis.burst_codes(words))
    nd, ea = adis.decode_burst(words, gyro_range=gyro_range).flag_masks()
    np.testing.assert_array_equal(rec["nd"], nd)
    np.testing.assert_array_equal(rec["ea"], ea)
    np.testing.assert_array_equal(rec["diag"], [f.diag for f in frames])
    if stream_time:
        np.testing.assert_array_equal(rec["seq"], [f.seq for f in frames])
        np.testing.assert_allclose(rec["t"], [f.t_us * 1e-6 for f in frames], atol=5e-7)
