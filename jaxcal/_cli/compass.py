HELP = "calibrate accelerometer and magnetometer as one compass (alignment, body, heading error)"
DESCRIPTION = """Fit both sensor error models, the rotation between the triads (from the dip: the angle
between gravity and the field is the same at every static position), the dip, and - from
pointer runs (a run column: rows rolled about a fixed forward axis) or known azimuths (an
azimuth_deg column) - the body alignment. Reads acc_x,acc_y,acc_z (mg) and mag_x,mag_y,mag_z
(mG) read at the same attitudes. Prints a summary with the predicted heading error; --json
writes the compass JSON (for jaxcal heading --compass). Exit code 2 for data that cannot
determine what is asked, 1 when the solve did not converge (the JSON is still written)."""


def add_arguments(p):
    p.add_argument("file", metavar="FILE.csv")
    p.add_argument("--acc-reference", required=True, type=float, metavar="A", help="|g| in the acc columns' units (1000 for mg)")
    p.add_argument("--mag-reference", required=True, metavar="{VALUE,auto,igrf}",
                   help="|B| in mG; auto: not known (only directions are used); igrf: the IGRF |F| at --lat/--lon/--date")
    p.add_argument("--run-column", default=None, metavar="NAME",
                   help="column of pointer-run labels (default: 'run' if present, else runs are found automatically; "
                        "'auto' to find them, 'none' for no runs)")
    p.add_argument("--azimuth-column", default="azimuth_deg", metavar="NAME",
                   help="column of known azimuths of the forward axis in degrees (default azimuth_deg, used if present)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--axes", default=None, help="sensor-to-body mapping of both sensors, e.g. +X+Y+Z or -Y+X+Z")
    g.add_argument("--acc-axes", default=None, help="the accelerometer's sensor-to-body mapping")
    p.add_argument("--mag-axes", default=None,
                   help="the magnetometer's sensor-to-body mapping (with --acc-axes), or auto: detect the mounting")
    p.add_argument("--dip", default="free", metavar="{free,DEG,igrf}",
                   help="the field's inclination: free (estimated, default), fixed in degrees, or an IGRF prior")
    p.add_argument("--dip-sd", type=float, default=1.0, metavar="DEG", help="sd of the IGRF dip prior (default 1 deg)")
    p.add_argument("--nonlinear", action="store_true", help="also fit per-axis cubic terms y + c*y^3")
    p.add_argument("--no-body", action="store_true", help="do not fit the body alignment even with runs or azimuths")
    p.add_argument("--strategy", choices=("joint", "two-step"), default="joint",
                   help="joint least squares (default) or each sensor alone, then the rotation")
    p.add_argument("--acc-noise-sd", type=float, default=None, metavar="SD", help="per-axis noise sd of one acc position (default: from the residuals)")
    p.add_argument("--mag-noise-sd", type=float, default=None, metavar="SD", help="per-axis noise sd of one mag position")
    p.add_argument("--azimuth-sd", type=float, default=0.05, metavar="DEG", help="sd of the known azimuths (default 0.05)")
    p.add_argument("--max-steps", type=int, default=256)
    p.add_argument("--json", metavar="OUT.json", help="write the compass JSON")
    p.add_argument("--all-rows", action="store_true",
                   help="take every row of a raw recording (t, seq columns) as a position, instead of refusing it")
    from ..apps.igrf import add_place_arguments

    add_place_arguments(p, "field (--mag-reference igrf, --dip igrf)")


def read_session(path, run_column=None, azimuth_column="azimuth_deg", all_rows=False):
    """(acc, mag, run labels or 'auto' or None, azimuths or None) of a paired CSV; rows with
    one `position` value are averaged (their run and azimuth must agree)."""
    import numpy as np

    from ..errors import InputError
    from ..files.io import check_not_recording, group_mean, read_table, valid_rows

    table = read_table(path)
    need = [f"{s}_{a}" for s in ("acc", "mag") for a in "xyz"]
    missing = [c for c in need if c not in table.header]
    if missing:
        raise InputError(f"{table.path}: a compass fit needs columns {', '.join(missing)} (header: {table.described()})")
    check_not_recording(table, all_rows, "fit the compass to positions.csv")
    values = table.numeric(need)
    valid_rows(table, values, False)
    run = None
    if run_column is None:
        run_column = "run" if table.has("run") else "auto"
    if run_column.lower() == "auto":
        run = "auto"
    elif run_column.lower() != "none":
        if not table.has(run_column):
            raise InputError(f"{table.path}: no column {run_column!r} for --run-column (header: {','.join(table.header)})")
        run = table.text(run_column)
    az = None
    if azimuth_column and table.has(azimuth_column):
        cells = table.text(azimuth_column)
        az = np.array([float(c) if str(c).strip() not in ("", "nan", "NaN") else np.nan for c in cells])
    if table.has("position"):
        keys = table.numeric(["position"])[:, 0]
        ids, values, _ = group_mean(keys, values)
        first = [int(np.flatnonzero(keys == k)[0]) for k in ids]
        for name, col in (("run", run if not isinstance(run, str) else None), ("azimuth", az)):
            if col is not None:
                for k, i in zip(ids, first):
                    same = np.asarray(col)[keys == k]
                    if not all(str(v) == str(same[0]) for v in same):
                        raise InputError(f"{table.path}: position {k:g} has rows with different {name} values")
        if run is not None and not isinstance(run, str):
            run = np.asarray(run)[first]
        if az is not None:
            az = az[first]
    return values[:, :3], values[:, 3:], run, az, table.path


def run(args):
    import math
    import sys
    import warnings

    from ..apps import igrf
    from ..apps.compass import fit_compass
    from ..errors import InputError
    from ..files.compass_json import save_compass
    from .compass_summary import print_summary

    acc, mag, runs, az, path = read_session(args.file, args.run_column, args.azimuth_column, args.all_rows)
    need_igrf = str(args.mag_reference).lower() == "igrf" or str(args.dip).lower() == "igrf"
    place = igrf.field_from_args(args) if need_igrf else None
    if not need_igrf and igrf.place_given(args):
        raise InputError("--lat/--lon/--alt-km/--date are for --mag-reference igrf or --dip igrf")
    if place:
        print(f"field from {place[1]}")
    field = mag_field(args.mag_reference, place)
    dip, dip_prior = "free", None
    if str(args.dip).lower() == "igrf":
        dip_prior = (place[0].inclination_deg, args.dip_sd)
    elif str(args.dip).lower() != "free":
        dip = dip_degrees(args.dip, "free, an inclination in degrees, or igrf")
    if args.mag_axes is not None and args.axes is not None:
        raise InputError("--mag-axes goes with --acc-axes (or alone, the accelerometer's axes being +X+Y+Z); not with --axes")
    acc_axes = args.axes or args.acc_axes or "+X+Y+Z"
    mag_axes = args.mag_axes if args.mag_axes is None or args.mag_axes.lower() != "auto" else "auto"
    if mag_axes is None and args.axes is not None:
        mag_axes = args.axes
    noise = noise_sds(args)
    if noise is not None and not (noise["acc"] > 0 and noise["mag"] > 0 and math.isfinite(noise["acc"] + noise["mag"])):
        raise InputError("noise sds must be positive numbers")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit = fit_compass(acc, mag, gravity=args.acc_reference, field=field, acc_axes=acc_axes, mag_axes=mag_axes, run=runs,
                          azimuth_deg=az, dip=dip, dip_prior=dip_prior, nonlinear=args.nonlinear,
                          body=False if args.no_body else None, noise_sd=noise, azimuth_sd_deg=args.azimuth_sd,
                          strategy=args.strategy, max_steps=args.max_steps)
    for w in caught:
        print(f"jaxcal compass: warning: {w.message}", file=sys.stderr)
    print_summary(fit, path)
    if args.json:
        units = compass_units(fit)
        if units != ("mg", "mG"):
            print(f"jaxcal compass: note: the references are |g| in {units[0]} and the field in {units[1]} "
                  "(by their size): the JSON is labelled so", file=sys.stderr)
        save_compass(args.json, fit.to_json(acc_units=units[0], mag_units=units[1]))
        print(f"wrote {args.json}")
    return 0 if fit.converged else 1


# --- options shared with `jaxcal batch --compass` ----------------------------------------

def compass_units(fit) -> tuple[str, str]:
    """The units of a compass fit's accelerometer and magnetometer: those in which |g| and the
    field (given, or estimated with `auto`) have their size (`conventions.reference_units`:
    9.81 is m/s^2, 48 is uT), else the mg and mG of the acc_*/mag_* columns."""
    from ..core.conventions import reference_units

    return (reference_units(float(fit.compass.gravity), "acc") or "mg",
            reference_units(float(fit.compass.field), "mag") or "mG")


def mag_field(text, place=None):
    """--mag-reference: "auto", or |B| in mG (`place`: the IGRF field and its description,
    for igrf)."""
    from ..errors import InputError

    ref = str(text).lower()
    if ref == "auto":
        return "auto"
    if ref == "igrf":
        return place[0].magnitude("mG")
    try:
        return float(text)
    except ValueError:
        raise InputError(f"--mag-reference {text!r}: give |B| in mG, auto or igrf") from None


def dip_degrees(text, choices: str) -> float:
    """A fixed --dip in degrees (`choices`: what else the command takes, for the message)."""
    from ..errors import InputError

    try:
        dip = float(text)
    except ValueError:
        raise InputError(f"--dip {text!r}: give {choices}") from None
    if not -90 < dip < 90:
        raise InputError(f"--dip {dip:g} is not an inclination (-90..90 degrees)")
    return dip


def noise_sds(args):
    """--acc-noise-sd and --mag-noise-sd together as {"acc", "mag"}, or None for neither."""
    from ..errors import InputError

    if (args.acc_noise_sd is None) != (args.mag_noise_sd is None):
        raise InputError("give both --acc-noise-sd and --mag-noise-sd, or neither")
    return None if args.acc_noise_sd is None else {"acc": args.acc_noise_sd, "mag": args.mag_noise_sd}
