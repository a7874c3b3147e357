HELP = "fit the nine-parameter sensor error model to static positions"
DESCRIPTION = """Calibrate one sensor from a positions CSV (x,y,z, or acc_*/mag_* columns with --sensor).
Prints a short summary; --json writes the calibration JSON (the shared contract plus
diagnostics and crb_sd). Exit code 2 for data that cannot determine the parameters, 1 when
the solve did not converge (the JSON is still written, with converged false)."""
#: The exported programs this command runs (`jaxcal._aot`): the CLI starts loading the
#: one it ran last while it imports the rest.
PROGRAMS = ("calibrate",)
#: Outputs are written and closed before `run` returns: the program may end without tearing
#: down JAX (`jaxcal.cli.entry`).
QUICK_EXIT = True


def add_arguments(p):
    from ..core.engines import ENGINES

    p.add_argument("file", metavar="FILE.csv")
    p.add_argument("--sensor", choices=("acc", "mag"), help="which columns to use (not needed for an x,y,z file)")
    p.add_argument("--reference", required=True, metavar="VALUE",
                   help="the known magnitude |y| in the data's units (e.g. 1000 for mg, the local field in mG), "
                        "or igrf: the IGRF |F| at --lat/--lon/--alt-km/--date")
    p.add_argument("--method", default="lm", choices=list(ENGINES))
    p.add_argument("--thinshell-mode", default="default", choices=("default", "faithful"))
    p.add_argument("--noise-sd", type=float, default=None, metavar="SD",
                   help="per-axis noise sd of one position's reading, for the Cramer-Rao bound (default: from the residuals)")
    p.add_argument("--max-steps", type=int, default=256, help="step limit of the iterative solvers (default 256)")
    p.add_argument("--drop-invalid", action="store_true", help="skip rows with NaN, infinite or empty values")
    p.add_argument("--all-rows", action="store_true",
                   help="take every row of a raw recording (t, seq columns) as a position, instead of refusing it")
    add_units_arguments(p)
    add_robust_argument(p)
    p.add_argument("--prior", choices=("datasheet",), default=None,
                   help="where the positions do not determine a parameter, fit the MAP estimate under the "
                        "ADIS16405 data sheet's tolerances (needs --sensor or acc_*/mag_* columns) instead of "
                        "refusing; the JSON marks the prior-dominated parameters")
    p.add_argument("--json", metavar="OUT.json", help="write the calibration JSON")
    from ..apps.igrf import UNIT_CHOICES, add_place_arguments

    add_place_arguments(p, "reference (--reference igrf)")
    p.add_argument("--field-units", choices=UNIT_CHOICES, default=None,
                   help="units of an x,y,z file's readings for --reference igrf (mag_* columns are mG)")


def add_units_arguments(p):
    from ..core.conventions import REFERENCE_RANGES

    p.add_argument("--input-units", choices=("counts",), default=None,
                   help="the readings are raw counts (or any unit other than the reference's): the scale factors "
                        "then convert to the reference's units (--reference in physical units, e.g. 1000 mg); "
                        "default: the readings are in the reference's units")
    p.add_argument("--units", choices=tuple(REFERENCE_RANGES), default=None,
                   help="the physical unit of --reference and of the calibrated output, written to the JSON "
                        "(and used by apply and export); default: the unit in which the reference has the size "
                        "of |g| or of the Earth's field (1000 mg, 9.81 m/s^2, 1 g; 48000 nT, 48 uT, 480 mG, 0.48 G), "
                        "else the acc_*/mag_* columns' mg/mG")


def output_units(args, column_units, reference, sensor):
    """(unit of the reference and the calibrated output, or None; a note for stderr or None).

    `--units` when given; else the unit that the reference's size names (`reference_units`):
    with `--input-units counts` the columns say nothing of it, and without, a reference the
    size of |g| in m/s^2 means the data are in m/s^2 whatever the acc_* columns' convention
    (mg) says (the reference check passed, so the data's radius matches the reference)."""
    from ..core.conventions import reference_units

    if getattr(args, "units", None):
        return args.units, None
    named = reference_units(float(reference), sensor)
    if getattr(args, "input_units", None):
        note = None if named else (f"the reference {reference:g} is not the size of |g| or of the Earth's field in a "
                                   "unit jaxcal knows: the calibration has no unit (say it with --units)")
        return named, note
    if named and column_units and named != column_units:
        return named, (f"the reference {reference:g} is |g| or the Earth's field in {named}, not in the "
                       f"{column_units} of the {sensor}_* columns: the calibration is labelled {named} (--units sets it)")
    return column_units or named, None


def add_robust_argument(p, per_unit: bool = False):
    """--robust; `per_unit`: the batch, which reads the noise within each unit's positions."""
    where = (", or an input that gives the noise within its positions (the samples and <sensor>_sd columns of "
             "jaxcal segment, or several rows per position" + (" of a unit; an NPZ's position_sd" if per_unit else "")
             + ")")
    p.add_argument("--robust", choices=("huber", "cauchy"), default=None,
                   help="a robust fit (IRLS around --method) that outlier positions do not pull; with --noise-sd"
                        + where + ", its outlier test has a normal tail "
                        "(without, it judges by the fit's own scale on few degrees of freedom and rejects a clean "
                        "position in about 1 %% of 21-position units)")


def engine_from_args(args):
    """The engine of `--method`, `--thinshell-mode` and `--max-steps` (the registry's
    default engine with those settings)."""
    import dataclasses

    from ..core.engines import ENGINES, ThinShell
    from ..errors import InputError

    engine = ENGINES[args.method]
    if isinstance(engine, ThinShell):
        return dataclasses.replace(engine, mode=args.thinshell_mode)
    if args.thinshell_mode != "default":
        raise InputError(f"--thinshell-mode {args.thinshell_mode} is a setting of --method thinshell, not {args.method}")
    if hasattr(engine, "max_steps"):
        engine = dataclasses.replace(engine, max_steps=args.max_steps)
    return engine


def paired_check(args, pos, res):
    """On a paired file (acc_* and mag_* columns): the warning of `checks.paired_warning`
    (None when the angle is steady) and the positions whose field–gravity angle is off
    (`checks.angle_outliers`), with this sensor calibrated by `res` and the other by its
    closed-form ellipsoid fit (enough for the angle between them). (None, []) when the file
    is not paired."""
    import numpy as np

    from ..apps.checks import angle_outliers, paired_warning
    from ..core import engines, model
    from ..errors import InputError
    from ..files.io import read_positions

    if pos.sensor is None:
        return None, []
    other = "mag" if pos.sensor == "acc" else "acc"
    try:
        o = read_positions(args.file, other, drop_invalid=args.drop_invalid, all_rows=args.all_rows)
    except InputError:
        return None, []  # not paired (or the other sensor's rows are not usable): nothing to compare
    if o.xyz.shape != pos.xyz.shape:
        return None, []
    fit = engines.solve("ellipsoid", o.xyz, float(np.median(np.linalg.norm(o.xyz, axis=1))))
    mine = np.asarray(model.apply(res.params, pos.xyz))
    theirs = np.asarray(model.apply(model.from_vector(fit.vector), o.xyz))
    acc, mag = (mine, theirs) if pos.sensor == "acc" else (theirs, mine)
    note = paired_warning(acc, mag)
    # Swapped columns make every angle wrong: then the warning speaks, not a list of positions.
    return note, ([] if note else angle_outliers(acc, mag))


def position_label(pos, row: int) -> int:
    """The file's own position number of a row (its `position` column), else the row index."""
    return int(pos.position_ids[row]) if pos.position_ids is not None else row


def add_outliers(diagnostics, more):
    """Merge outlier entries into a calibration's `diagnostics` (a position already listed
    gets the new reason appended), keeping the list in position order and the note."""
    from ..apps.calibration import OUTLIER_NOTE

    have = {o["position"]: o for o in diagnostics.get("outliers") or []}
    for o in more:
        if o["position"] in have:
            have[o["position"]] = {**have[o["position"]], "reason": have[o["position"]]["reason"] + "; " + o["reason"]}
        else:
            have[o["position"]] = dict(o)
    diagnostics["outliers"] = [have[k] for k in sorted(have)]
    diagnostics.setdefault("outlier_note", OUTLIER_NOTE)


def parse_reference(args, units):
    """The reference magnitude from --reference: a plain number in the data's units, or
    `igrf`, the IGRF |F| at --lat/--lon/--alt-km/--date converted to the data's units."""
    return reference_and_field(args, units)[0]


def reference_and_field(args, units):
    """`parse_reference`, and the IGRF field it came from (None for a plain number)."""
    from ..apps import igrf
    from ..errors import InputError

    if str(args.reference).strip().lower() == "igrf":
        if units == "mg":
            raise InputError("--reference igrf gives the magnetic field; an accelerometer's reference is 1 g "
                             "(--reference 1000 for mg)")
        field_units = units or getattr(args, "field_units", None)
        if field_units is None:
            raise InputError("--reference igrf with an x,y,z file: say the readings' units with --field-units "
                             f"({', '.join(igrf.UNIT_CHOICES)})")
        if units and getattr(args, "field_units", None) not in (None, units):
            raise InputError(f"--field-units {args.field_units} contradicts the file's {units} columns")
        f, text = igrf.field_from_args(args)
        ref = f.magnitude(field_units)
        print(f"reference from {text} = {ref:.6g} {field_units}")
        return ref, f
    if igrf.place_given(args):
        raise InputError("--lat/--lon/--alt-km/--date set the IGRF reference: use them with --reference igrf")
    try:
        ref = float(args.reference)
    except ValueError:
        raise InputError(f"--reference {args.reference!r} is not a number; give |y| in the data's units{' (' + units + ')' if units else ''}") from None
    return ref, None


def run(args):
    import math
    import sys
    import warnings

    from ..core import model
    from ..apps.calibration import calibrate
    from ..errors import InputError
    from ..files.io import read_positions, save_json

    pos = read_positions(args.file, args.sensor, drop_invalid=args.drop_invalid, all_rows=args.all_rows)
    if pos.dropped:
        print(f"jaxcal calibrate: skipped {pos.dropped} invalid row(s)", file=sys.stderr)
    ref, field = reference_and_field(args, pos.units)
    if args.max_steps < 1:
        raise InputError(f"--max-steps must be at least 1, got {args.max_steps}")
    engine = engine_from_args(args)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = calibrate(pos.xyz, ref, method=engine, noise_sd=args.noise_sd, input_units=args.input_units,
                        prior=args.prior, sensor=pos.sensor, robust=args.robust,
                        position_sd=pos.mean_sd if math.isfinite(pos.mean_sd) else None)
    for w in caught:
        print(f"jaxcal calibrate: warning: {w.message}", file=sys.stderr)
    note, bent = paired_check(args, pos, res)
    if note:
        print(f"jaxcal calibrate: warning: {note}", file=sys.stderr)
    if bent:
        add_outliers(res.diagnostics, bent)
        print(f"jaxcal calibrate: warning: {len(bent)} position(s) with the field–gravity angle off: "
              + "; ".join(f"{position_label(pos, o['position'])} ({o['reason']})" for o in bent), file=sys.stderr)
    units, units_note = output_units(args, pos.units, ref, pos.sensor)
    if units_note:
        print(f"jaxcal calibrate: note: {units_note}", file=sys.stderr)
    u = units or "units"
    iu = res.input_units or u  # the biases' (input) units; the output is in the reference's
    label = engine.label + (f" (robust {args.robust})" if args.robust else "")
    state = "converged" if res.converged else "NOT CONVERGED"
    print(f"{pos.path}: {res.n_positions} positions, sensor {pos.sensor or '-'}, reference {ref:g} {u}"
          + (f", readings in {res.input_units}" if res.input_units else ""))
    if res.prior:
        print(f"MAP estimate with the {res.prior} prior; prior-dominated: "
              f"{', '.join(res.diagnostics['prior_dominated']) or 'none'}")
    print(f"method {label}: {state} ({res.reason}), {res.iterations} iterations"
          + (f", {res.evaluations} sigma evaluations" if res.evaluations else ""))
    d = model.to_dict(res.params)
    no_crb = "  (CRB sd n/a: no residual degrees of freedom)" if res.diagnostics["residual_dof"] <= 0 else ""
    for k in model.PARAM_KEYS:
        unit = "deg" if k.endswith("_deg") else ((f"{u}/{iu}" if res.input_units else "") if k.startswith("sf") else iu)
        crb = res.crb_sd.get(k)
        print(f"  {k:<13} {d[k]:>12.6g} {unit:<4}" + (f"  (CRB sd {crb:.2g})" if crb is not None else no_crb))
    u2 = f"({u})^2" if "/" in u else f"{u}^2"
    print(f"  sigma {res.sigma_before:.6g} -> {res.sigma_after:.6g} {u2};  RMSE {res.rmse_before:.4g} -> {res.rmse_after:.4g} {u}")
    cond = res.diagnostics["condition_number"]
    noise = f"{res.noise_sd:.3g} {iu}" if math.isfinite(res.noise_sd) else "n/a (no residual degrees of freedom)"
    print(f"  noise sd {noise} ({res.noise_sd_source}); Jacobian condition number "
          + (f"{cond:.3g}" if cond is not None else "inf"))
    outliers = res.diagnostics.get("outliers") or []
    for o in outliers:
        print(f"  outlier: position {position_label(pos, o['position'])}"
              f" ({o['reason']})")
    if outliers:
        print(f"  ({res.diagnostics['outlier_note']})")
    if args.json:
        # units: the calibrated output's; an IGRF reference also gives the inclination (export's heading errors)
        extra = {} if field is None else {"inclination_deg": field.inclination_deg}
        save_json(args.json, res.to_json(sensor=pos.sensor, units=units, **extra))
        print(f"wrote {args.json}")
    return 0 if res.converged else 1
