HELP = "posterior of the nine calibration parameters (emcee, or the Laplace approximation)"
DESCRIPTION = """Sample the posterior of the nine sensor-error-model parameters and the noise sd of one
sensor's static positions (emcee, walkers started around the least-squares optimum), or with
--method laplace take the Laplace approximation only (milliseconds; the sampler fields of the
JSON are null). --json writes the jaxcal.apps.posterior JSON (mean, sd, q025, q500, q975 of every
parameter, the Laplace sd beside them, acceptance fraction, autocorrelation times, effective
samples); --samples writes the samples (NPZ, JSON units, angles in degrees; read by
jaxcal heading --acc-posterior/--mag-posterior); --plot draws a corner plot (matplotlib).
--noise-sd fixes the per-axis noise sd of one position (a mean of K samples: the per-sample
sd / sqrt(K)); by default it is estimated with the parameters.

Both methods work at the converged mode of the posterior's density, searched from the
least-squares fit and the geometric fits; where there is none (a cap of directions, a fit
that ran away) the command refuses with exit code 2 and names the cause. The goodness of
fit at the mode is checked and any finding printed on stderr as "flag:" and written to the
JSON's flags: a chi2 misfit with --noise-sd, an outlying position (its index), a noise
estimate far from the data sheet's (for a mean of K samples: K from a file with several
rows per position, or --samples-per-position K)."""


import argparse


def add_arguments(p):
    p.add_argument("file", metavar="FILE.csv")
    p.add_argument("--sensor", choices=("acc", "mag"),
                   help="which sensor's columns to use (not needed for a file with one sensor or x,y,z)")
    p.add_argument("--reference", required=True, metavar="VALUE",
                   help="the known magnitude |y| in the data's units (e.g. 1000 for mg, the local field in mG)")
    p.add_argument("--walkers", type=int, default=32, metavar="W", help="emcee walkers (default 32; at least 2 x parameters)")
    p.add_argument("--steps", type=int, default=5000, metavar="N", help="steps per walker (default 5000)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--noise-sd", type=float, default=None, metavar="SD",
                   help="fix the per-axis noise sd of one position (default: estimated)")
    p.add_argument("--method", choices=("mcmc", "laplace"), default="mcmc",
                   help="mcmc: emcee (default); laplace: the Laplace approximation only")
    p.add_argument("--samples-per-position", type=int, default=None, metavar="K",
                   help="each row is a mean of K samples: compare the noise estimate with the data sheet's / sqrt(K) "
                        "(default: the rows per position of the file, when it has several)")
    p.add_argument("--prior", choices=("flat", "datasheet"), default="flat",
                   help="flat bounds (default) or the ADIS16405 data-sheet tolerances (data in mg / mG)")
    p.add_argument("--json", required=True, metavar="OUT.json", help="write the posterior JSON")
    p.add_argument("--samples", metavar="OUT.npz", help="write the samples (NPZ, JSON units)")
    p.add_argument("--plot", metavar="corner.png", help="write a corner plot (needs matplotlib)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="emcee's progress bar on stderr (default: when stderr is a terminal and the run is long; "
                        "--no-progress never)")
    p.add_argument("--drop-invalid", action="store_true", help="skip rows with NaN, infinite or empty values")
    p.add_argument("--all-rows", action="store_true",
                   help="take every row of a raw recording (t, seq columns) as a position, instead of refusing it")


def run(args):
    import importlib.util
    import sys
    import warnings

    import numpy as np

    from ..apps.posterior import corner_plot, posterior
    from ..core.model import PARAM_KEYS
    from ..errors import InputError
    from ..files.io import read_positions, save_json
    from .calibrate import output_units, parse_reference

    if args.plot and importlib.util.find_spec("matplotlib") is None:
        raise InputError("--plot needs matplotlib: pip install 'jaxcal[plot]' (or leave out --plot)")
    pos = read_positions(args.file, args.sensor, drop_invalid=args.drop_invalid, all_rows=args.all_rows)
    if pos.dropped:
        print(f"jaxcal posterior: skipped {pos.dropped} invalid row(s)", file=sys.stderr)
    ref = parse_reference(args, pos.units)
    units, units_note = output_units(args, pos.units, ref, pos.sensor)
    if units_note:
        print(f"jaxcal posterior: note: {units_note}", file=sys.stderr)
    k = args.samples_per_position
    if k is not None and k < 1:
        raise InputError(f"--samples-per-position must be a positive integer, got {k}")
    file_k = int(np.median(pos.samples_per_position)) if np.max(pos.samples_per_position) > 1 else None
    if k is not None and file_k is not None and k != file_k:
        raise InputError(f"{pos.path} averages {file_k} rows per position; --samples-per-position {k} contradicts it")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        post = posterior(pos.xyz, ref, method=args.method, noise_sd=args.noise_sd, walkers=args.walkers,
                         steps=args.steps, seed=args.seed, sensor=pos.sensor, units=units,
                         samples_per_position=k if k is not None else file_k, prior=args.prior,
                         progress=args.progress)
    flags = set(post.summary["flags"])
    for w in caught:
        kind = "flag" if str(w.message) in flags else "warning"
        print(f"jaxcal posterior: {kind}: {w.message}", file=sys.stderr)
    s = post.summary
    u = units or "units"
    print(f"{pos.path}: {len(pos.xyz)} positions, sensor {pos.sensor}, reference {ref:g} {u}, method {args.method}")
    print(f"  {'parameter':<13} {'mean':>12} {'sd':>10} {'95% interval':>27} {'Laplace sd':>10}")
    for k in PARAM_KEYS:
        e = s["params"][k]
        print(f"  {k:<13} {e['mean']:>12.6g} {e['sd']:>10.3g} [{e['q025']:>12.6g}, {e['q975']:>12.6g}] {s['laplace_sd'][k]:>10.3g}")
    n = s["noise_sd"]
    print(f"  {'noise_sd':<13} {n['mean']:>12.4g} {n['sd']:>10.3g} [{n['q025']:>12.4g}, {n['q975']:>12.4g}] {u}"
          + (" (fixed)" if args.noise_sd is not None else ""))
    if s["acceptance_fraction"] is not None:
        tau = max(s["autocorr_time"].values())
        print(f"  {s['walkers']} walkers x {s['steps']} steps: acceptance {s['acceptance_fraction']:.3f}, "
              f"tau max {tau:.1f} steps, {s['n_effective']} effective samples")
    save_json(args.json, s)
    print(f"wrote {args.json}")
    if args.samples:
        post.save_npz(args.samples)
        print(f"wrote {args.samples}")
    if args.plot:
        keys = PARAM_KEYS + (("noise_sd",) if args.noise_sd is None else ())
        corner_plot(post.samples[:, : len(keys)], args.plot, keys=keys,
                    title=f"{pos.sensor} posterior ({args.method})")
        print(f"wrote {args.plot}")
    return 0
