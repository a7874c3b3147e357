"""Static positions: the positions file, calibration protocols and their coverage, guided
capture (`jaxcal capture`) and segmentation of a recording (`jaxcal segment`).

**Positions file**: `POSITION_COLUMNS`, one row per static position: its `position` index,
the mean acc (mg), mag (mG), gyro (°/s) and temperature, the number of samples averaged,
the largest per-axis sample sd of acc and gyro, the time span, and the largest per-axis
sample sd of mag (`mag_sd`, last: files written before it existed end at `t_end`, and a
capture resumed over one keeps writing its columns, `LEGACY_POSITION_COLUMNS`).
`jaxcal.files.io.read_positions` reads it (by column name).

**Coverage** (the paper's rule: >= 3 positions per quadrant per axis) is counted by
`jaxcal.core.diagnostics.coverage`, the same count `jaxcal calibrate` checks afterwards, on the
raw position means (the ADIS16405's biases are small against 1 g and the Earth's field). It
is the only part that loads JAX (imported when first counted).

Stillness is defined in `jaxcal.device.stillness`; segmentation (`segment`, re-exported here)
in `jaxcal.device.segmentation`.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time

import numpy as np

from . import adis16405 as adis
from ..errors import InputError
from ._files import _check_out_dir, _ctrl_c_after, _fsync
from .stillness import Stillness, still_windows

POSITION_COLUMNS = ("position", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z", "gyro_x", "gyro_y",
                    "gyro_z", "temp_c", "samples", "acc_sd", "gyro_sd", "t_start", "t_end", "mag_sd")
#: The positions file as jaxcal wrote it before `mag_sd` (a capture resumed over one keeps it).
LEGACY_POSITION_COLUMNS = POSITION_COLUMNS[:-1]


# --- protocols ---------------------------------------------------------------------------

def parse_protocol(spec) -> tuple[str, tuple[str, ...], int]:
    """`--protocol` → (simulator protocol, sensors whose coverage counts, positions):
    'paper-acc' → ('paper', ('acc',), 36), 'paper-mag' → ('paper', ('mag',), 21),
    'N' → ('random', ('acc', 'mag'), N)."""
    if spec == "paper-acc":
        return "paper", ("acc",), 36
    if spec == "paper-mag":
        return "paper", ("mag",), 21
    try:
        n = int(spec)
    except (TypeError, ValueError):
        n = None
    if n is None or n < 1 or str(spec).strip() != str(n):
        raise InputError(f"--protocol must be paper-acc, paper-mag or a number of positions (>= 1), got {spec!r}")
    return "random", ("acc", "mag"), n


def protocol_steps(spec) -> list[str]:
    """What to do for each position of a protocol, in order."""
    kind, sensors, n = parse_protocol(spec)
    if kind == "random":
        return [f"place the unit in a new orientation (spread the {n} over the whole sphere)"] * n
    per_axis = n // 3
    east = " and pointing east" if sensors == ("mag",) else ""
    return [f"about {a}, {360 * k / per_axis:.0f}°: {a} axis horizontal{east}, unit turned "
            f"{360 * k / per_axis:.0f}° about it" for a in "xyz" for k in range(per_axis)]


def coverage(vectors) -> np.ndarray:
    """(3, 4) positions per quadrant per axis of raw position means (`diagnostics.coverage`)."""
    from ..core.diagnostics import coverage as count

    return count(np.asarray(vectors, dtype=float).reshape(-1, 3)).astype(int)


def format_coverage(counts: np.ndarray, sensor: str) -> str:
    from ..apps.checks import coverage_report
    from ..core.diagnostics import MIN_PER_QUADRANT

    met, cells = coverage_report(counts)
    short = int(np.maximum(0, MIN_PER_QUADRANT - np.asarray(counts)).sum())
    verdict = "rule met" if met else f"{short} more needed"
    return (f"coverage {sensor} (positions per quadrant per axis, the paper asks >= {MIN_PER_QUADRANT}): "
            f"{cells} — {verdict}")


# --- capture -----------------------------------------------------------------------------

@dataclasses.dataclass
class CaptureResult:
    done: int  # positions in the file now
    total: int
    new: int  # positions captured in this session
    coverage: dict  # sensor → (3, 4) counts


def _position_row(index: int, t, gyro, acc, mag, temp) -> dict:
    return {"position": index, **{f"acc_{a}": v for a, v in zip("xyz", acc.mean(axis=0))},
            **{f"mag_{a}": v for a, v in zip("xyz", mag.mean(axis=0))},
            **{f"gyro_{a}": v for a, v in zip("xyz", gyro.mean(axis=0))},
            "temp_c": float(np.mean(temp)), "samples": len(acc),
            "acc_sd": float(acc.std(axis=0, ddof=1).max()), "gyro_sd": float(gyro.std(axis=0, ddof=1).max()),
            "t_start": float(t[0]), "t_end": float(t[-1]), "mag_sd": float(mag.std(axis=0, ddof=1).max())}


def _format_position(row: dict, columns=POSITION_COLUMNS) -> str:
    return ",".join(str(int(row[c])) if c in ("position", "samples") else repr(float(row[c]))
                    for c in columns) + "\n"


def write_positions(path, rows: list[dict], columns=POSITION_COLUMNS) -> None:
    """Write a positions CSV (`POSITION_COLUMNS`, or the `columns` of a segmentation of a
    recording without every sensor: `SegmentResult.columns`)."""
    with open(path, "w", newline="") as f:
        f.write(",".join(columns) + "\n")
        f.writelines(_format_position(r, columns) for r in rows)


def _existing_positions(path, total: int, say) -> list[dict]:
    """Rows of a positions file written by an earlier capture (`POSITION_COLUMNS`, or
    `LEGACY_POSITION_COLUMNS`); an incomplete last line (the session died while writing it)
    is cut off."""
    with open(path, newline="") as f:
        text = f.read()
    if not text.strip():
        return []
    if not text.endswith("\n"):
        cut = text.rfind("\n") + 1
        with open(path, "r+", newline="") as f:
            f.truncate(len(text[:cut].encode()))
        say(f"{path}: dropped an incomplete last line (the previous session stopped while writing it)")
        text = text[:cut]
    lines = list(csv.reader(text.splitlines()))
    columns = tuple(h.strip() for h in lines[0]) if lines else ()
    if columns not in (POSITION_COLUMNS, LEGACY_POSITION_COLUMNS):
        raise InputError(f"{path}: not a positions file written by jaxcal capture (header "
                         f"{','.join(lines[0]) if lines else '(none)'}); choose another --out")
    rows = []
    for k, cells in enumerate(lines[1:], start=2):
        if not cells:
            continue
        try:
            row = {c: float(v) for c, v in zip(columns, cells, strict=True)}
        except ValueError:
            raise InputError(f"{path}: line {k} is not a complete positions row; fix or delete it, then --resume") from None
        if not 0 <= row["position"] < total:
            raise InputError(f"{path}: line {k} holds position {int(row['position'])} but this --protocol has "
                             f"{total} (0..{total - 1}); is it the same --protocol as the first session?")
        rows.append(row)
    return rows


_KEYS = ("t", "gyro", "acc", "mag", "temp")


def _empty_samples() -> dict:
    return {k: np.zeros((0, 3) if k in ("gyro", "acc", "mag") else 0) for k in _KEYS}


def _wait_still(bridge, n: int, crit: Stillness, need_motion: bool, timeout: float, carry: dict):
    """Read until `n` consecutive still samples (after motion, if `need_motion`).

    `carry` holds samples already read and not yet looked at (a batch can reach past the
    window that was averaged; those samples belong to what comes next). Returns the window
    (t, gyro, acc, mag, temp) and the samples after it. Raises `TimeoutError` with the
    quietest sd seen after `timeout` s."""
    buf = carry
    moved = not need_motion
    quietest = (math.inf, math.inf)
    t_start = time.monotonic()
    while True:
        if len(buf["t"]) >= n:
            ok, g, a = still_windows(buf["gyro"], buf["acc"], n, crit)
            if not moved:
                bad = np.flatnonzero(~ok)
                if bad.size:
                    moved = True
                    buf = {k: v[bad[0] + 1:] for k, v in buf.items()}
                    continue  # look again at what follows the motion
            elif ok.any():
                i = int(np.argmax(ok))
                return tuple(buf[k][i:i + n] for k in _KEYS), {k: v[i + n:] for k, v in buf.items()}
            if moved:  # the quietest window since the motion, for the message if it never settles
                score = np.maximum(g / crit.gyro_sd, a / crit.acc_sd)
                j = int(np.argmin(score))
                if score[j] < max(quietest[0] / crit.gyro_sd, quietest[1] / crit.acc_sd):
                    quietest = (float(g[j]), float(a[j]))
            buf = {k: v[len(v) - (n - 1):] for k, v in buf.items()}  # what a later window can still use
        if time.monotonic() - t_start > timeout:
            if not moved:
                raise TimeoutError(f"the unit did not move to the next position within {timeout:g} s")
            raise TimeoutError(
                f"the unit was not still for {n} samples within {timeout:g} s (quietest window: gyro sd "
                f"{quietest[0]:.2f} °/s, limit {crit.gyro_sd:g}; acc sd {quietest[1]:.1f} mg, limit {crit.acc_sd:g})")
        batch = bridge.read()
        b = adis.decode_burst(batch.words, gyro_range=bridge.gyro_range)
        new = {"t": batch.t, "gyro": b.gyro, "acc": b.acc, "mag": b.mag, "temp": b.temp_c}
        buf = {k: np.concatenate([buf[k], new[k]]) for k in _KEYS}


def check_capture_args(protocol, samples: int, still_timeout: float) -> None:
    """Raise `InputError` for a bad --protocol, --samples or --still-timeout."""
    parse_protocol(protocol)
    if samples < 2:
        raise InputError(f"--samples must be at least 2 (a standard deviation needs two), got {samples}")
    if not still_timeout > 0:
        raise InputError(f"--still-timeout must be positive seconds, got {still_timeout}")


def captured_positions(out, protocol, *, resume: bool, say=print) -> list[dict]:
    """The positions already in `out` (with `resume`; an incomplete last line is cut off),
    or [] for a new session. Refuses to start over a file that holds positions without
    `resume`. Call it before opening the port, so that a wrong --out fails first."""
    _check_out_dir(out)
    if not os.path.exists(out):
        return []
    total = parse_protocol(protocol)[2]
    if resume:
        return _existing_positions(out, total, say)
    with open(out) as f:
        has_rows = len([ln for ln in f.read().splitlines() if ln.strip()]) > 1
    if has_rows:
        raise InputError(f"{out} already holds captured positions; pass --resume to continue that session, "
                         f"or choose another --out")
    return []


def capture(bridge, out, *, protocol, samples: int = 100, resume: bool = False, auto: bool = False,
            crit: Stillness = Stillness(), still_timeout: float = 60.0, ask=input, say=print,
            existing: list[dict] | None = None) -> CaptureResult:
    """Guided capture of the static positions of `protocol` from an open `bridge` into `out`.

    For each position: say what to do, wait for Enter (unless `auto`), wait until `samples`
    consecutive samples are still, average them and append the row at once (flushed and
    synced), then show the coverage so far. With `auto` (scripted rigs, tests) there is no
    prompt: after the first position the unit must move, then settle again. `resume`
    continues a file from an earlier session: positions already in it are skipped
    (`existing`: what `captured_positions` returned, if it was already called).
    Answering `q` at a prompt stops; the file can be resumed."""
    check_capture_args(protocol, samples, still_timeout)
    kind, sensors, total = parse_protocol(protocol)
    steps = protocol_steps(protocol)
    if total < 9:
        say(f"note: {total} positions; the nine-parameter model needs at least 9 (the paper uses 21 to 36)")
    if existing is None:
        existing = captured_positions(out, protocol, resume=resume, say=say)
    done = {int(r["position"]) for r in existing}
    vectors = {s: [[r[f"{s}_{a}"] for a in "xyz"] for r in existing] for s in ("acc", "mag")}
    todo = [k for k in range(total) if k not in done]
    res = CaptureResult(len(done), total, 0, {s: coverage(vectors[s]) for s in sensors})
    if existing:
        say(f"resuming {out}: {len(done)} of {total} positions already captured")
        for s in sensors:
            say(format_coverage(res.coverage[s], s))
    if not todo:
        say(f"all {total} positions are captured in {out}")
        return res
    mode = "a" if existing else "w"
    # A file begun before `mag_sd` existed goes on in its own columns (a row must match its header).
    columns = tuple(existing[0]) if existing else POSITION_COLUMNS
    with open(out, mode, newline="") as f:
        if not existing:
            f.write(",".join(columns) + "\n")
            _fsync(f)
        first = True
        carry = _empty_samples()
        for k in todo:
            step = f"position {k + 1}/{total} ({k}): {steps[k]}"
            while True:
                if auto:
                    say(step)
                else:
                    try:
                        answer = ask(f"{step}; press Enter when it is in place (q to stop) ")
                    except EOFError:
                        raise InputError(f"no answer at position {k} (stdin closed); run interactively or pass "
                                         f"--auto, and continue with --resume") from None
                    if answer.strip().lower() in ("q", "quit"):
                        say(f"stopped with {res.done} of {total} positions in {out}; continue with --resume")
                        return res
                    bridge.discard_pending()  # samples from while the unit was being placed
                    carry = _empty_samples()
                try:
                    window, carry = _wait_still(bridge, samples, crit, need_motion=auto and not first,
                                                timeout=still_timeout, carry=carry)
                    break
                except TimeoutError as e:
                    if auto:
                        raise InputError(f"position {k}: {e}; check the rig, or raise --gyro-sd / --acc-sd; "
                                         f"continue with --resume") from None
                    say(f"{e}; try again")
            row = _position_row(k, *window)
            with _ctrl_c_after():  # written and counted, or neither
                f.write(_format_position(row, columns))
                _fsync(f)
                res.done += 1
                res.new += 1
            first = False
            for s in ("acc", "mag"):
                vectors[s].append([row[f"{s}_{a}"] for a in "xyz"])
            res.coverage = {s: coverage(vectors[s]) for s in sensors}
            say(f"  captured position {k}: acc ({row['acc_x']:.1f}, {row['acc_y']:.1f}, {row['acc_z']:.1f}) mg, "
                f"mag ({row['mag_x']:.1f}, {row['mag_y']:.1f}, {row['mag_z']:.1f}) mG, {samples} samples")
            for s in sensors:
                say("  " + format_coverage(res.coverage[s], s))
    say(f"wrote {out}: {res.done} of {total} positions ({res.new} in this session)")
    return res


# --- segmentation: jaxcal.device.segmentation -------------------------------------------

from .segmentation import SegmentResult, segment  # noqa: E402,F401
