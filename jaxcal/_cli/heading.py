HELP = "pitch, roll and tilt-compensated heading of acc_* and mag_* readings"
DESCRIPTION = """Compute pitch_deg, roll_deg, heading_deg for each row (or each position) of a CSV file
with acc_x,acc_y,acc_z (mg) and mag_x,mag_y,mag_z (mG) columns. Body frame x forward, y right,
z down; heading clockwise from north in [0, 360); pitch positive nose-up; roll positive right
side down; declination positive east is added."""


def add_arguments(p):
    p.add_argument("file", metavar="FILE.csv")
    p.add_argument("--acc-cal", metavar="A.json", help="accelerometer calibration JSON")
    p.add_argument("--mag-cal", metavar="M.json", help="magnetometer calibration JSON")
    p.add_argument("--compass", metavar="C.json",
                   help="compass JSON of jaxcal compass (both sensors, alignment, body): adds heading_sd_deg")
    p.add_argument("--uncalibrated", action="store_true", help="use the raw readings (no calibration)")
    p.add_argument("--declination", type=float, default=None, metavar="DEG", help="magnetic declination, positive east (default 0)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--axes", default=None, help="sensor-to-body axis mapping such as +X+Y+Z or -Y+X+Z")
    g.add_argument("--convention", choices=("ned", "paper"), default="ned",
                   help="ned: vector form (default); paper: eqs. 2-3 and corrected eq. 4 (sensor x left, y forward, z down)")
    p.add_argument("--drop-invalid", action="store_true", help="skip rows with NaN or infinite values")
    p.add_argument("--force", action="store_true",
                   help="accept a calibration JSON that names no sensor (from an x,y,z file) as --acc-cal/--mag-cal")
    p.add_argument("--out", metavar="OUT.csv", help="output file (default: standard output)")
    p.add_argument("--acc-posterior", metavar="A.npz", help="accelerometer posterior samples (jaxcal posterior --samples): adds heading_sd_deg, heading_q025_deg, heading_q975_deg")
    p.add_argument("--mag-posterior", metavar="M.npz", help="magnetometer posterior samples (with --acc-posterior)")
    from ..apps.igrf import add_place_arguments

    add_place_arguments(p, "declination (instead of --declination)")


def declination(args):
    """--declination, else the IGRF declination at --lat/--lon/--alt-km/--date (reported on
    stderr), else 0."""
    import sys

    from ..apps import igrf
    from ..errors import InputError

    if igrf.place_given(args):
        if args.declination is not None:
            raise InputError("give --declination or --lat/--lon/--alt-km/--date (the IGRF declination), not both")
        f, text = igrf.field_from_args(args)
        print(f"jaxcal heading: declination from {text}", file=sys.stderr)
        return f.declination_deg
    return args.declination or 0.0


def load_sensor_cal(path, sensor, *, force: bool = False):
    """Parameters of a calibration JSON, checked to be for `sensor` (one that names no sensor,
    made from an x,y,z file, only with `force`)."""
    from ..core import model
    from ..errors import InputError
    from ..files.io import SENSOR_UNITS, load_calibration

    rec = load_calibration(path)
    if rec["sensor"] not in (None, sensor):
        raise InputError(f"{path}: is a calibration of sensor {rec['sensor']!r}, but it was given for {sensor}")
    if rec["sensor"] is None and not force:
        raise InputError(f"{path}: names no sensor (it was made from an x,y,z file), so it cannot be checked to be the "
                         f"{sensor} calibration; calibrate the {sensor}_* columns with --sensor {sensor}, or pass "
                         f"--force if it is")
    if rec["units"] not in (None, SENSOR_UNITS[sensor]):
        raise InputError(f"{path}: is in {rec['units']}, but {sensor}_* columns are in {SENSOR_UNITS[sensor]}")
    return model.from_dict(rec["params"])


def run(args):
    import sys
    import warnings

    import numpy as np

    from ..core import model
    from ..apps.heading import attitude
    from ..errors import InputError
    from ..files.io import read_pairs, write_csv

    if args.compass:
        return run_compass(args)
    if args.uncalibrated and (args.acc_cal or args.mag_cal):
        raise InputError("give --uncalibrated or calibration files, not both")
    if not args.uncalibrated and not (args.acc_cal and args.mag_cal):
        if not (args.acc_cal or args.mag_cal):
            raise InputError("give --acc-cal A.json and --mag-cal M.json, or --uncalibrated for raw readings")
        which = "accelerometer" if not args.acc_cal else "magnetometer"
        print(f"jaxcal heading: warning: no {which} calibration given; its raw readings are used", file=sys.stderr)
    acc, mag, ids, dropped = read_pairs(args.file, drop_invalid=args.drop_invalid)
    raw = (acc, mag)  # the posterior samples are SEMs of the raw readings
    if dropped:
        print(f"jaxcal heading: {dropped} invalid row(s) left out (NaN rows, or out of their position means)", file=sys.stderr)
    if args.acc_cal:
        acc = np.asarray(model.apply(load_sensor_cal(args.acc_cal, "acc", force=args.force), acc))
    if args.mag_cal:
        mag = np.asarray(model.apply(load_sensor_cal(args.mag_cal, "mag", force=args.force), mag))
    if args.acc_cal and args.mag_cal:
        from ..apps.checks import paired_warning

        note = paired_warning(acc, mag)
        if note:
            print(f"jaxcal heading: warning: {note}", file=sys.stderr)
    conv = args.convention if args.axes is None else "ned"
    decl = declination(args)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pitch, roll, psi = attitude(acc, mag, axes=args.axes, convention=conv, declination_deg=decl)
    for w in caught:
        print(f"jaxcal heading: warning: {w.message}", file=sys.stderr)
    if ids is not None and np.all(ids == np.round(ids)):
        ids = ids.astype(np.int64)  # position 3 comes back as 3, not 3.0 (ids are read as floats)
    cols = {"position": ids} if ids is not None else {}
    cols.update({"pitch_deg": pitch, "roll_deg": roll, "heading_deg": psi})

    cols.update(heading_columns(args, *raw, declination_deg=decl))  # {} without --*-posterior
    write_csv(args.out or sys.stdout, cols)
    return 0


def heading_columns(args, acc, mag, declination_deg: float | None = None) -> dict:
    """The extra columns of `jaxcal heading --acc-posterior A.npz --mag-posterior M.npz`
    for the raw readings `acc`, `mag` ({} when neither option is given). `declination_deg`:
    the one the heading column used (default `args.declination` or 0)."""
    from ..apps.posterior import heading_uncertainty, load_samples
    from ..errors import InputError

    a, m = getattr(args, "acc_posterior", None), getattr(args, "mag_posterior", None)
    if not a and not m:
        return {}
    if not (a and m):
        raise InputError("give both --acc-posterior A.npz and --mag-posterior M.npz for the heading uncertainty")
    axes = getattr(args, "axes", None)
    conv = getattr(args, "convention", "ned") if axes is None else "ned"
    if declination_deg is None:
        declination_deg = getattr(args, "declination", None) or 0.0
    return heading_uncertainty(acc, mag, load_samples(a, "acc")["samples"], load_samples(m, "mag")["samples"],
                               axes=axes, convention=conv, declination_deg=declination_deg)


def run_compass(args):
    """heading --compass: the compass model of a compass JSON, with the predicted heading sd
    of its calibration per row."""
    import sys
    import warnings

    import numpy as np

    from ..apps.compass import compass_attitude
    from ..errors import InputError
    from ..files.compass_json import load_compass
    from ..files.io import read_pairs, write_csv

    other = [o for o, v in (("--acc-cal", args.acc_cal), ("--mag-cal", args.mag_cal), ("--uncalibrated", args.uncalibrated),
                            ("--axes", args.axes), ("--convention paper", args.convention == "paper"),
                            ("--acc-posterior", args.acc_posterior), ("--mag-posterior", args.mag_posterior)) if v]
    if other:
        raise InputError(f"--compass holds both calibrations and the axes; do not also give {', '.join(other)}")
    rec = load_compass(args.compass)
    decl = declination(args)
    if rec["body"].get("heading_offset_deg") is not None and decl:
        raise InputError(f"{args.compass}: its heading offset (from known azimuths) already includes the declination; "
                         "do not also give one")
    acc, mag, ids, dropped = read_pairs(args.file, drop_invalid=args.drop_invalid)
    if dropped:
        print(f"jaxcal heading: {dropped} invalid row(s) left out (NaN rows, or out of their position means)", file=sys.stderr)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pitch, roll, psi, sd = compass_attitude(rec, acc, mag, declination_deg=decl, path=args.compass)
    for w in caught:
        print(f"jaxcal heading: warning: {w.message}", file=sys.stderr)
    if ids is not None and np.all(ids == np.round(ids)):
        ids = ids.astype(np.int64)
    cols = {"position": ids} if ids is not None else {}
    cols.update({"pitch_deg": pitch, "roll_deg": roll, "heading_deg": psi, "heading_sd_deg": sd})
    write_csv(args.out or sys.stdout, cols)
    return 0
