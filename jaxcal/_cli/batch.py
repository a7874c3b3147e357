HELP = "calibrate many units at once: a results CSV with one row per unit, QA flags"
DESCRIPTION = """Calibrate every unit of INPUT with one vmapped computation (jaxcal.calibrate_batch).

INPUT is a CSV with a `unit` column (and optionally `position`: rows with one unit and
position are averaged), a directory of per-unit CSV files (unit = file stem), or an NPZ file
(`positions` (n, m, 3) or `acc`/`mag` arrays chosen by --sensor; optional `mask` (n, m) and
`unit` names). Sensor columns as for `jaxcal calibrate`.

--out gets one row per input unit, bad units included:
unit,method,converged,reason,sigma_before,sigma_after,rmse_before,rmse_after,alpha_yx_deg,
alpha_zx_deg,alpha_zy_deg,sf_x,sf_y,sf_z,b_x,b_y,b_z,n_positions,flags
(`flags` ';'-separated, empty for a unit that passed; numbers that do not exist are nan).
Flags: unreadable_input, too_few_positions, nonfinite_input, reference_mismatch,
degenerate_geometry (those units are not fitted), not_converged, nonfinite_result,
ill_conditioned, weak_coverage, and qa_max_rmse, qa_max_sigma, qa_max_angle, qa_sf_range,
qa_max_bias for the thresholds given; not_identifiable (the positions do not determine some
parameter, or the fit is implausible; not written as a calibration). --json-dir gets the calibration JSON of every fitted
unit (DIR/<unit>.json, with `unit` and `flags` added).

Exit code 0 when every unit passed, 1 when some were flagged (the CSV is complete either
way), 2 for input that cannot be read at all or bad options (with --compass too: also for
units the batch cannot fit together, e.g. different numbers of positions or run structure).

"""
from .batch_compass import DESCRIPTION as _COMPASS_DESCRIPTION  # noqa: E402

DESCRIPTION += _COMPASS_DESCRIPTION


def add_arguments(p):
    import argparse

    from ..core.diagnostics import CONDITION_LIMIT, MIN_PER_QUADRANT
    from ..apps.igrf import UNIT_CHOICES, add_place_arguments
    from ..core.engines import ENGINES

    p.formatter_class = argparse.RawDescriptionHelpFormatter  # keep the column list on its lines
    p.add_argument("input", metavar="INPUT", help="CSV with a unit column, a directory of per-unit CSVs, or an NPZ file")
    p.add_argument("--sensor", choices=("acc", "mag"), help="which columns (or NPZ array) to use")
    p.add_argument("--reference", metavar="VALUE",
                   help="the known magnitude |y| in the data's units (e.g. 1000 for mg), or igrf (see --lat ...); "
                        "required unless --compass")
    p.add_argument("--method", default="lm", choices=list(ENGINES))
    p.add_argument("--thinshell-mode", default="default", choices=("default", "faithful"))
    p.add_argument("--out", required=True, metavar="results.csv", help="the results CSV (one row per unit)")
    p.add_argument("--json-dir", metavar="DIR", help="write one calibration JSON per fitted unit into DIR")
    p.add_argument("--store", metavar="DIR", help="add every passing unit (no flag) to the calibration store DIR "
                                                  "(see jaxcal store)")
    q = p.add_argument_group("QA thresholds (a unit beyond one is flagged)")
    q.add_argument("--max-rmse", type=float, metavar="X", help="RMSE after calibration, data units")
    q.add_argument("--max-sigma", type=float, metavar="X", help="sigma after calibration, data units squared")
    q.add_argument("--max-condition", type=float, default=None, metavar="X",
                   help=f"Jacobian condition number (default {CONDITION_LIMIT:g})")
    q.add_argument("--min-per-quadrant", type=int, default=None, metavar="N",
                   help=f"positions per quadrant per axis (default {MIN_PER_QUADRANT}, the paper's rule; 0: no check)")
    q.add_argument("--max-angle-deg", type=float, metavar="DEG", help="|non-orthogonality angle|")
    q.add_argument("--max-sf-deviation", type=float, metavar="X", help="|scale factor - 1|")
    q.add_argument("--max-bias", type=float, metavar="X", help="|bias|, data units")
    p.add_argument("--noise-sd", type=float, default=None, metavar="SD",
                   help="per-axis noise sd of one position's reading, for the Cramer-Rao bound in the JSON")
    p.add_argument("--max-steps", type=int, default=256, help="step limit of the iterative solvers (default 256)")
    p.add_argument("--drop-invalid", action="store_true",
                   help="skip NaN/infinite rows instead of flagging their unit nonfinite_input")
    from .calibrate import add_robust_argument, add_units_arguments

    add_units_arguments(p)
    add_robust_argument(p, per_unit=True)
    p.add_argument("--dask", metavar="ADDRESS", help="run the chunks on a Dask cluster (scheduler address)")
    p.add_argument("--chunk-size", type=int, default=None, metavar="N", help="units per jitted call")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar on stderr (default: when stderr is a terminal and the run is long)")
    add_place_arguments(p, "reference (--reference igrf)")
    p.add_argument("--field-units", choices=UNIT_CHOICES, default=None,
                   help="units of an x,y,z file's readings for --reference igrf (mag_* columns are mG)")
    from . import batch_compass

    batch_compass.add_arguments(p)


def _check_options(args):
    import math
    import os

    from ..errors import InputError

    for name in ("max_rmse", "max_sigma", "max_condition", "max_angle_deg", "max_sf_deviation", "max_bias", "noise_sd"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise InputError(f"--{name.replace('_', '-')} must be a non-negative number, got {v}")
    if args.noise_sd is not None and args.noise_sd == 0:
        raise InputError("--noise-sd must be positive")
    for name, low in (("max_steps", 1), ("min_per_quadrant", 0), ("chunk_size", 1)):
        v = getattr(args, name)
        if v is not None and v < low:
            raise InputError(f"--{name.replace('_', '-')} must be at least {low}, got {v}")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise InputError(f"--out {args.out}: the directory {out_dir} does not exist")
    if args.json_dir and os.path.exists(args.json_dir) and not os.path.isdir(args.json_dir):
        raise InputError(f"--json-dir {args.json_dir} exists and is not a directory")


def _file_names(units) -> list[str]:
    """One file name per unit name: path separators and other odd characters become '_';
    names that collide after that get the unit's index appended."""
    import re

    names = [re.sub(r"[^A-Za-z0-9._-]", "_", str(u)).lstrip(".") or "unit" for u in units]
    seen = {}
    for n in names:
        seen[n] = seen.get(n, 0) + 1
    return [f"{n}-{i}" if seen[n] > 1 else n for i, n in enumerate(names)]


def _connect(address):
    from ..errors import InputError

    try:
        from distributed import Client
    except ImportError:
        raise InputError("--dask needs dask's distributed scheduler: pip install 'dask[distributed]'") from None
    return Client(address, timeout="10s")


def run(args):
    import os
    import sys

    import numpy as np

    from .._config import use_cpu_cores
    from ..apps.batch import QA, calibrate_batch, read_batch
    from ..files.io import save_json, write_csv
    from .calibrate import engine_from_args, parse_reference

    from . import batch_compass
    from ..core.diagnostics import CONDITION_LIMIT, MIN_PER_QUADRANT

    use_cpu_cores()  # one CPU device per core, before JAX's first computation (see jaxcal.apps.batch)
    batch_compass.check_options(args)
    _check_options(args)
    if args.compass:
        return batch_compass.run(args)
    args.max_condition = CONDITION_LIMIT if args.max_condition is None else args.max_condition
    args.min_per_quadrant = MIN_PER_QUADRANT if args.min_per_quadrant is None else args.min_per_quadrant
    inp = read_batch(args.input, args.sensor, drop_invalid=args.drop_invalid)
    if inp.dropped:
        print(f"jaxcal batch: skipped {inp.dropped} invalid row(s)", file=sys.stderr)
    ref = parse_reference(args, inp.units)
    from .calibrate import output_units

    units, units_note = output_units(args, inp.units, ref, inp.sensor)
    if units_note:
        print(f"jaxcal batch: note: {units_note}", file=sys.stderr)
    qa = QA(max_rmse=args.max_rmse, max_sigma=args.max_sigma, max_condition=args.max_condition,
            min_per_quadrant=args.min_per_quadrant, max_angle_deg=args.max_angle_deg,
            max_sf_deviation=args.max_sf_deviation, max_bias=args.max_bias)
    client = _connect(args.dask) if args.dask else None
    engine = engine_from_args(args)
    if args.robust:
        from ..core.engines import Robust

        engine = Robust(inner=engine, loss=args.robust)
    try:
        res = calibrate_batch(inp.positions, ref, mask=inp.mask, unit=inp.unit, method=engine,
                              noise_sd=args.noise_sd, position_sd=inp.position_sd, drop_invalid=args.drop_invalid, qa=qa,
                              chunk_size=args.chunk_size, client=client, progress=args.progress,
                              input_units=args.input_units)
    finally:
        if client is not None:
            client.close()
    res.mark_unreadable(inp.errors)
    write_csv(args.out, res.columns())
    n, ok = len(res), int(np.count_nonzero(res.ok))
    counts = res.flag_counts()
    detail = f" ({', '.join(f'{k} {v}' for k, v in counts.items())})" if counts else ""
    print(f"{n} units: {ok} ok, {n - ok} flagged{detail}")
    print(f"wrote {args.out}")
    if args.json_dir:
        os.makedirs(args.json_dir, exist_ok=True)
        names = _file_names(res.unit)
        fitted = np.flatnonzero(res.fitted)
        for i in fitted:
            save_json(os.path.join(args.json_dir, names[i] + ".json"), res.record(i, sensor=inp.sensor, units=units))
        print(f"wrote {len(fitted)} calibration JSON file(s) to {args.json_dir}")
    if args.store:
        from ..files import store

        paths = store.add_batch(args.store, res, sensor=inp.sensor, units=units, source=args.input)
        print(f"stored {len(paths)} passing unit(s) in {args.store}")
    return 0 if ok == n else 1
