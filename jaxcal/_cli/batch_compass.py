"""`jaxcal batch INPUT --compass ...`: the compass fit of many units (`fit_compass_batch`),
one row per unit. Options mirror `jaxcal compass` as far as the batch can do them."""

DESCRIPTION = """With --compass, every unit is fitted as a compass (jaxcal compass; one vmapped
computation, fit_compass_batch): INPUT rows carry acc_x,acc_y,acc_z (mg) and mag_x,mag_y,mag_z
(mG) read at the same attitudes, in any of the input forms above (an NPZ file holds `acc`
and `mag`, optionally `run` and `azimuth_deg` (n, m)). Every unit must have the same
positions: the same number, the same pointer runs (--run-column, default `run` if present)
and known azimuths at the same rows (--azimuth-column, default azimuth_deg if present).
--out gets BATCH_COLUMNS, one row per unit:
unit,converged,heading_sd_rms_deg,heading_sd_max_deg,chi2_dof,dip_deg,mag_to_acc_rx_deg,
mag_to_acc_ry_deg,mag_to_acc_rz_deg,body_ry_deg,body_rz_deg,flags
Compass flags: unreadable_input, nonfinite_input (not fitted), not_converged,
not_identifiable (no JSON), mounting (the given --mag-axes does not make the dip constant),
heading_sd (max over the grid above --max-heading-sd), chi2 (above --max-chi2-dof).
--json-dir gets the compass JSON of every identifiable unit (as jaxcal compass --json, with
`unit` and `flags` added). Not with --compass: --sensor, --reference, --store, --robust,
--dask, --field-units, --input-units, --noise-sd and the per-sensor QA thresholds; not in
the batch: --run-column auto, --mag-axes auto, --dip igrf (use jaxcal compass per unit)."""

#: Options of the per-sensor batch that mean nothing with --compass (dest, flag, unset value).
SENSOR_ONLY = (("sensor", "--sensor", None), ("reference", "--reference", None), ("store", "--store", None),
               ("robust", "--robust", None), ("dask", "--dask", None), ("field_units", "--field-units", None),
               ("input_units", "--input-units", None), ("noise_sd", "--noise-sd", None),
               ("max_rmse", "--max-rmse", None), ("max_sigma", "--max-sigma", None),
               ("max_condition", "--max-condition", None), ("min_per_quadrant", "--min-per-quadrant", None),
               ("max_angle_deg", "--max-angle-deg", None), ("max_sf_deviation", "--max-sf-deviation", None),
               ("max_bias", "--max-bias", None), ("thinshell_mode", "--thinshell-mode", "default"),
               ("progress", "--progress", (None, False)))  # --no-progress is harmless: the compass batch draws no bar
#: Options of --compass only.
COMPASS_ONLY = (("acc_reference", "--acc-reference"), ("mag_reference", "--mag-reference"),
                ("run_column", "--run-column"), ("azimuth_column", "--azimuth-column"), ("axes", "--axes"),
                ("acc_axes", "--acc-axes"), ("mag_axes", "--mag-axes"), ("dip", "--dip"),
                ("nonlinear", "--nonlinear"), ("no_body", "--no-body"), ("strategy", "--strategy"),
                ("acc_noise_sd", "--acc-noise-sd"), ("mag_noise_sd", "--mag-noise-sd"),
                ("azimuth_sd", "--azimuth-sd"), ("max_heading_sd", "--max-heading-sd"),
                ("max_chi2_dof", "--max-chi2-dof"))


def add_arguments(p):
    from ..apps.compass import CHI2_LIMIT
    from ..apps.compass_batch import HEADING_SD_LIMIT_DEG

    g = p.add_argument_group("compass batch (--compass; options as jaxcal compass)")
    g.add_argument("--compass", action="store_true", help="fit each unit as a compass from paired acc_* and mag_* columns")
    g.add_argument("--acc-reference", type=float, metavar="A", help="|g| in the acc columns' units (1000 for mg)")
    g.add_argument("--mag-reference", metavar="{VALUE,auto,igrf}",
                   help="|B| in mG; auto: each unit's median raw magnitude; igrf: the IGRF |F| at --lat/--lon/--date")
    g.add_argument("--run-column", metavar="NAME", help="column of pointer-run labels (default: 'run' if present; none: no runs)")
    g.add_argument("--azimuth-column", metavar="NAME", help="column of known azimuths in degrees (default azimuth_deg, if present)")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--axes", help="sensor-to-body mapping of both sensors, e.g. +X+Y+Z")
    x.add_argument("--acc-axes", help="the accelerometer's sensor-to-body mapping")
    g.add_argument("--mag-axes", help="the magnetometer's sensor-to-body mapping (with --acc-axes)")
    g.add_argument("--dip", metavar="{free,DEG}", help="the inclination: free (estimated, default) or fixed in degrees")
    g.add_argument("--nonlinear", action="store_true", help="also fit per-axis cubic terms")
    g.add_argument("--no-body", action="store_true", help="do not fit the body alignment even with runs or azimuths")
    g.add_argument("--strategy", choices=("joint", "two-step"), help="joint (default) or two-step")
    g.add_argument("--acc-noise-sd", type=float, metavar="SD", help="per-axis noise sd of one acc position (default: per unit, from its residuals)")
    g.add_argument("--mag-noise-sd", type=float, metavar="SD", help="per-axis noise sd of one mag position")
    g.add_argument("--azimuth-sd", type=float, metavar="DEG", help="sd of the known azimuths (default 0.05)")
    g.add_argument("--max-heading-sd", type=float, metavar="DEG",
                   help=f"QA: predicted heading sd, max over the grid (default {HEADING_SD_LIMIT_DEG:g} deg)")
    g.add_argument("--max-chi2-dof", type=float, metavar="X", help=f"QA: whitened residual chi2/dof (default {CHI2_LIMIT:g})")


def check_options(args):
    """Refuse options of the other mode (one message naming them)."""
    from ..errors import InputError

    if args.compass:
        bad = [flag for dest, flag, unset in SENSOR_ONLY
               if getattr(args, dest) not in (unset if isinstance(unset, tuple) else (unset,))]
        if bad:
            raise InputError(f"{', '.join(bad)}: not with --compass (the compass reads acc_* and mag_* together; "
                             "references are --acc-reference and --mag-reference)")
        if args.acc_reference is None or args.mag_reference is None:
            raise InputError("--compass needs --acc-reference (|g|) and --mag-reference (|B|, auto or igrf)")
    else:
        bad = [flag for dest, flag in COMPASS_ONLY if getattr(args, dest) not in (None, False)]
        if bad:
            raise InputError(f"{', '.join(bad)}: only with --compass")
        if args.reference is None:
            raise InputError("--reference is required (or --compass with --acc-reference and --mag-reference)")


def _positive(name, v):
    import math

    from ..errors import InputError

    if v is not None and not (math.isfinite(v) and v > 0):
        raise InputError(f"{name} must be a positive number, got {v}")


def _settings(args):
    """The keyword arguments of `fit_compass_batch` that the options give (checked)."""
    from ..apps import igrf
    from ..errors import InputError
    from .compass import dip_degrees, mag_field, noise_sds

    for name in ("acc_reference", "acc_noise_sd", "mag_noise_sd", "azimuth_sd", "max_heading_sd", "max_chi2_dof"):
        _positive(f"--{name.replace('_', '-')}", getattr(args, name))
    ref = str(args.mag_reference).lower()
    if igrf.place_given(args) and ref != "igrf":
        raise InputError("--lat/--lon/--alt-km/--date are for --mag-reference igrf")
    place = None
    if ref == "igrf":
        place = igrf.field_from_args(args)
        print(f"field from {place[1]}")
    field = mag_field(args.mag_reference, place)
    if ref not in ("auto", "igrf"):
        _positive("--mag-reference", field)
    dip = "free" if args.dip is None else str(args.dip).lower()
    if dip == "igrf":
        raise InputError("--dip igrf (a prior) is not in the batch: give the IGRF inclination as --dip DEG (fixed), "
                         "or fit the units one by one with jaxcal compass --dip igrf")
    if dip != "free":
        dip = dip_degrees(args.dip, "free or an inclination in degrees")
    if args.mag_axes is not None and args.axes is not None:
        raise InputError("--mag-axes goes with --acc-axes (or alone); not with --axes")
    if args.mag_axes is not None and args.mag_axes.lower() == "auto":
        raise InputError("--mag-axes auto is not in the batch (every unit must share one mounting): find it with "
                         "jaxcal compass --mag-axes auto on one unit, then give it here")
    noise = noise_sds(args)
    return dict(gravity=args.acc_reference, field=field, acc_axes=args.axes or args.acc_axes or "+X+Y+Z",
                mag_axes=args.mag_axes or args.axes, dip=dip, nonlinear=args.nonlinear,
                body=False if args.no_body else None, noise_sd=noise,
                azimuth_sd_deg=0.05 if args.azimuth_sd is None else args.azimuth_sd,
                strategy=args.strategy or "joint", solver=args.method, max_steps=args.max_steps,
                chunk_size=args.chunk_size)


def read_input(args):
    """The `BatchInput` of INPUT with compass columns."""
    from ..errors import InputError
    from ..files.batch_input import CompassColumns, read_batch

    rc = args.run_column
    if rc is not None and rc.lower() == "auto":
        raise InputError("--run-column auto is not in the batch (every unit must share one run structure): give the "
                         "run column, or none")
    cols = CompassColumns(run=None if rc is not None and rc.lower() == "none" else (rc or "run"),
                          azimuth=args.azimuth_column or "azimuth_deg", run_required=rc is not None)
    return read_batch(args.input, drop_invalid=args.drop_invalid, compass=cols)


def _structure(inp, fit):
    """(run labels (m,), azimuths (n_fit, m) or None) shared by the units `fit`; InputError
    when the units differ in a way the batch cannot fit."""
    import numpy as np

    from ..errors import InputError
    from ..files.io import run_labels

    names = inp.unit
    counts = inp.mask[fit].sum(axis=1)
    if len(set(counts.tolist())) > 1:
        a, b = fit[0], fit[int(np.flatnonzero(counts != counts[0])[0])]
        raise InputError(f"units {names[a]} and {names[b]} have {counts[0]} and {inp.mask[b].sum()} positions: the "
                         "compass batch needs one positions structure (same positions, runs and azimuth rows) for "
                         "every unit; fit them in separate batches or with jaxcal compass")
    m = int(counts[0])
    run = None
    if inp.run is not None:
        labels = np.array([run_labels(inp.run[i][inp.mask[i]]) for i in fit]).reshape(len(fit), m)
        differ = np.flatnonzero(np.any(labels != labels[0], axis=1))
        if differ.size:
            raise InputError(f"units {names[fit[0]]} and {names[fit[differ[0]]]} have different pointer runs: the "
                             "compass batch needs one run structure; fit them in separate batches")
        run = labels[0]
    az = None
    if inp.azimuth_deg is not None:
        az = np.array([inp.azimuth_deg[i][inp.mask[i]] for i in fit]).reshape(len(fit), m)
        has = np.isfinite(az)
        differ = np.flatnonzero(np.any(has != has[0], axis=1))
        if differ.size:
            raise InputError(f"units {names[fit[0]]} and {names[fit[differ[0]]]} have known azimuths at different rows: "
                             "the compass batch needs them at the same rows of every unit")
        if not has.any():
            az = None
    return run, az


def run(args):
    import math
    import os
    import sys

    import numpy as np

    from ..apps.compass import CHI2_LIMIT
    from ..apps.compass_batch import BATCH_COLUMNS, HEADING_SD_LIMIT_DEG, fit_compass_batch
    from .compass import compass_units
    from ..errors import InputError
    from ..files.compass_json import save_compass
    from ..files.io import write_csv
    from .batch import _file_names

    kw = _settings(args)
    inp = read_input(args)
    if inp.dropped:
        print(f"jaxcal batch: skipped {inp.dropped} invalid row(s)", file=sys.stderr)
    n = len(inp.unit)
    refused = {i: "unreadable_input" for i in inp.errors}
    for i in range(n):
        if i not in refused and not (np.all(np.isfinite(inp.positions[i][inp.mask[i]]))
                                     and np.all(np.isfinite(inp.mag[i][inp.mask[i]]))):
            refused[i] = "nonfinite_input"
    fit = np.array([i for i in range(n) if i not in refused], dtype=int)
    rows = {}
    res = None
    if fit.size:
        run_lab, az = _structure(inp, fit)
        m = int(inp.mask[fit[0]].sum())
        acc = np.stack([inp.positions[i][inp.mask[i]] for i in fit]).reshape(len(fit), m, 3)
        mag = np.stack([inp.mag[i][inp.mask[i]] for i in fit]).reshape(len(fit), m, 3)
        res = fit_compass_batch(acc, mag, run=run_lab, azimuth_deg=az, **kw)
        qa = dict(heading_sd_limit_deg=args.max_heading_sd or HEADING_SD_LIMIT_DEG,
                  chi2_limit=args.max_chi2_dof or CHI2_LIMIT)
        for k, r in zip(fit, res.rows(unit=[inp.unit[i] for i in fit], **qa)):
            rows[int(k)] = r
    nan = math.nan
    for i, why in refused.items():
        rows[i] = dict(zip(BATCH_COLUMNS, (inp.unit[i], False, *([nan] * 9), why)))
    table = [rows[i] for i in range(n)]
    write_csv(args.out, {c: [r[c] for r in table] for c in BATCH_COLUMNS})
    flagged = [r for r in table if r["flags"]]
    counts = {}
    for r in flagged:
        for f in r["flags"].split(";"):
            counts[f] = counts.get(f, 0) + 1
    detail = f" ({', '.join(f'{k} {v}' for k, v in counts.items())})" if counts else ""
    print(f"{n} units: {n - len(flagged)} ok, {len(flagged)} flagged{detail}")
    print(f"wrote {args.out}")
    if args.json_dir and res is not None:
        os.makedirs(args.json_dir, exist_ok=True)
        names = _file_names(inp.unit)
        written = 0
        for j, i in enumerate(fit):
            if "not_identifiable" in rows[int(i)]["flags"]:
                continue
            try:
                f = res.unit_fit(j, acc[j], mag[j])
            except InputError:  # refused as fit_compass refuses it
                continue
            acc_units, mag_units = compass_units(f)
            save_compass(os.path.join(args.json_dir, names[i] + ".json"),
                         f.to_json(acc_units=acc_units, mag_units=mag_units, unit=str(inp.unit[i]),
                                   flags=rows[int(i)]["flags"]))
            written += 1
        print(f"wrote {written} compass JSON file(s) to {args.json_dir}")
    return 0 if not flagged else 1
