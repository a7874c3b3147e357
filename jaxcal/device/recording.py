"""Recording (`jaxcal record`): the record file and the loop that fills it.

**Record file**: a CSV with the header `RECORD_COLUMNS`, one row per sample:

    t        s     bridge timestamp (stream) or host time since the port opened
    seq      –     the stream's frame counter (unwrapped), or the sample count
    supply_v V; gyro_x..z °/s; acc_x..z mg; mag_x..z mG; temp_c °C; aux_v V
    nd, ea   12-bit masks of the ND / EA flags of the 12 burst words (bit k = word k in
             burst order: 0 = SUPPLY … 11 = AUX_ADC); 4095 = set on every word
    diag     DIAG_STAT read when EA was set (0 otherwise, and for ascii)

Rows are written and flushed as they arrive, so the file is valid CSV up to its last
complete row whatever stops the recording (Ctrl-C, a crash, an unplugged adapter).
`docs/recording.md` states every rule, with the exit codes of the command.

Static positions (capture, segment, the positions file) live in `jaxcal.device.positions`
and stillness in `jaxcal.device.stillness`; their names are importable from here too.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from . import adis16405 as adis
from ..errors import InputError
from ._files import _check_out_dir, _ctrl_c_after, _fsync
from .positions import (POSITION_COLUMNS, CaptureResult, SegmentResult, capture, captured_positions,  # noqa: F401
                        check_capture_args, coverage, format_coverage, parse_protocol, protocol_steps, segment,
                        write_positions)
from .stillness import Stillness, find_still_intervals, still_windows, window_sd  # noqa: F401

RECORD_COLUMNS = ("t", "seq", "supply_v", "gyro_x", "gyro_y", "gyro_z", "acc_x", "acc_y", "acc_z",
                  "mag_x", "mag_y", "mag_z", "temp_c", "aux_v", "nd", "ea", "diag")
# t with microseconds; physical values to 10 significant digits, which is every digit of
# code × scale (and drops the binary representation noise such as -60.300000000000004)
_ROW = "%.6f,%d," + ",".join(["%.10g"] * 12) + ",%d,%d,%d\n"


def format_rows(batch, burst) -> str:
    """CSV text of the rows of `batch` (a `bridges.Batch`) decoded as `burst`."""
    nd, ea = burst.flag_masks()
    cols = np.column_stack([batch.t, batch.seq, burst.supply_v, burst.gyro, burst.acc, burst.mag,
                            burst.temp_c, burst.aux_v, nd, ea, batch.diag]).tolist()
    return "".join(_ROW % tuple(r) for r in cols)


def check_record_args(out, count: int | None, duration: float | None) -> None:
    """Raise `InputError` for a bad --count, --duration or --out (before a port is opened)."""
    if count is not None and count < 1:
        raise InputError(f"--count must be at least 1, got {count}")
    if duration is not None and not duration > 0:
        raise InputError(f"--duration must be positive seconds, got {duration}")
    _check_out_dir(out)


@dataclasses.dataclass
class RecordResult:
    rows: int
    seconds: float
    stopped_by: str  # 'count' or 'duration'; '' while running or when an error / Ctrl-C ended it


def record(bridge, out, *, count: int | None = None, duration: float | None = None,
           result: RecordResult | None = None) -> RecordResult:
    """Record samples from an open `bridge` into the CSV `out` (see the module docstring)
    until `count` samples or `duration` seconds (or forever). Errors of the bridge propagate
    after the file is closed; `result` (if given) is updated as rows are written, so a
    caller can report what was saved."""
    check_record_args(out, count, duration)
    res = result if result is not None else RecordResult(0, 0.0, "")
    t0 = last_sync = time.monotonic()
    with open(out, "w", newline="") as f:
        f.write(",".join(RECORD_COLUMNS) + "\n")
        f.flush()
        while True:
            if count is not None and res.rows >= count:
                res.stopped_by = "count"
                break
            if duration is not None and time.monotonic() - t0 >= duration:
                res.stopped_by = "duration"
                break
            batch = bridge.read(None if count is None else count - res.rows)
            burst = adis.decode_burst(batch.words, gyro_range=bridge.gyro_range)
            text = format_rows(batch, burst)
            with _ctrl_c_after():  # a Ctrl-C between the write and the count: after both
                f.write(text)
                f.flush()  # rows reach the OS as they arrive: a crash loses nothing written
                res.rows += len(batch)
            now = time.monotonic()
            res.seconds = now - t0
            if now - last_sync >= 1.0:  # and the disk, once a second
                _fsync(f)
                last_sync = now
        _fsync(f)
    res.seconds = time.monotonic() - t0
    return res
