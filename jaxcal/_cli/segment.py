HELP = "find still intervals in a recording and average them into positions"
DESCRIPTION = """Find the still intervals of a continuous recording (jaxcal record's CSV, or any CSV
with acc_x..z and/or mag_x..z columns; gyro_x..z, t, temp_c used when present; physical units
or counts) and average each interval of at least --min-samples samples into one position of the
positions CSV; shorter ones are rejected and reported.

Thresholds adapt to the recording: each axis's noise sd is estimated from the recording itself
(its initial rest, else its quietest windows), a window of --window samples is still when every
axis of every sensor is within --multiplier × its noise sd, and each interval loses the samples
at either end that have not settled (--trim-sd). With --acc-reference and/or --mag-reference
(the magnitude in the data's units, or with --input-units counts in physical units), the
multiplier, the trim bound and the weight of the sensors without a reference (the gyro) are
chosen by the calibration cost, as IMU-TK
does: every setting is segmented and calibrated, and the one whose fit leaves the smallest
residual per degree of freedom is kept (this loads JAX). --gyro-sd / --acc-sd give the fixed
thresholds of earlier versions instead (gyro in deg/s, acc in the data's units), untrimmed.

Exit codes: 0 positions written; 1 an unexpected internal error (a traceback); 2 bad arguments,
a file that is not a recording, no still interval long enough, or (with a reference) no
setting that gives enough positions to calibrate."""
#: jaxcal.cli: without a reference this command computes nothing with JAX.
USES_JAX = False


def add_arguments(p):
    p.add_argument("file", metavar="FILE.csv", help="a recording written by jaxcal record")
    p.add_argument("--out", required=True, metavar="positions.csv")
    p.add_argument("--window", type=int, default=64, help="samples per stillness window (default 64)")
    p.add_argument("--min-samples", type=int, default=100,
                   help="shortest interval averaged into a position (default 100, the paper's)")
    p.add_argument("--multiplier", type=float, default=None, metavar="K",
                   help="still: every axis's window sd <= K x its noise sd (default 4, or chosen by the "
                        "calibration cost with a reference)")
    p.add_argument("--trim-sd", type=float, default=None, metavar="B",
                   help="trim interval ends until the mean of every block of window/8 samples is within B noise "
                        "sds of the interval's median (default 6, or chosen with a reference)")
    p.add_argument("--no-trim", action="store_true", help="do not trim unsettled interval ends")
    p.add_argument("--acc-reference", type=float, default=None, metavar="MG",
                   help="choose the multiplier by the accelerometer calibration against this |g| (1000 for mg)")
    p.add_argument("--mag-reference", type=float, default=None, metavar="MG",
                   help="choose the multiplier by the magnetometer calibration against this field magnitude")
    p.add_argument("--input-units", choices=("counts",), default=None,
                   help="the readings are counts: the references are in physical units")
    p.add_argument("--gyro-sd", type=float, default=None,
                   help="fixed thresholds instead: largest gyro sd, deg/s (default with --acc-sd: 3)")
    p.add_argument("--acc-sd", type=float, default=None,
                   help="fixed thresholds instead: largest accelerometer sd (default with --gyro-sd: 30 mg)")


def _check(args):
    from ..errors import InputError

    fixed = args.gyro_sd is not None or args.acc_sd is not None
    adaptive = [f for f, v in (("--multiplier", args.multiplier), ("--trim-sd", args.trim_sd),
                               ("--no-trim", args.no_trim or None), ("--acc-reference", args.acc_reference),
                               ("--mag-reference", args.mag_reference)) if v is not None]
    if fixed and adaptive:
        raise InputError(f"--gyro-sd / --acc-sd are fixed thresholds; {', '.join(adaptive)} belong to the "
                         f"noise-adaptive ones: pass one kind")
    if args.no_trim and args.trim_sd is not None:
        raise InputError("--no-trim and --trim-sd contradict each other; pass one")
    if args.input_units and args.acc_reference is None and args.mag_reference is None:
        raise InputError("--input-units counts is for the references (--acc-reference, --mag-reference)")
    return fixed


def run(args):
    import sys

    from ..device import segmentation as seg
    from ..device.positions import Stillness, write_positions
    from ..errors import InputError

    fixed = _check(args)
    seg.check_window(args.window, args.min_samples)
    rec = seg.read_recording(args.file)
    if "gyro" not in rec.sensors:
        print(f"jaxcal segment: note: {args.file} has no gyro_x,gyro_y,gyro_z columns: stillness from "
              f"{' and '.join(rec.sensors)} alone (a slow turn at a steady rate is not seen)", file=sys.stderr)
    hint = "raise --gyro-sd / --acc-sd" if fixed else "raise --multiplier"
    choice = None
    if fixed:
        crit = Stillness(3.0 if args.gyro_sd is None else args.gyro_sd, 30.0 if args.acc_sd is None else args.acc_sd)
        res = seg.segment_recording(rec, window=args.window, min_samples=args.min_samples, crit=crit)
    elif args.acc_reference is not None or args.mag_reference is not None:
        from .._config import enable_compilation_cache
        from ..apps import segmentation as aseg

        enable_compilation_cache()
        ks = aseg.MULTIPLIERS if args.multiplier is None else (args.multiplier,)
        trims = (None,) if args.no_trim else aseg.TRIMS if args.trim_sd is None else (args.trim_sd,)
        choice = aseg.choose_multiplier(rec, {"acc": args.acc_reference, "mag": args.mag_reference},
                                        window=args.window, min_samples=args.min_samples, multipliers=ks,
                                        trims=trims, input_units=args.input_units)
        res = choice.segment
    else:
        trim = None if args.no_trim else seg.DEFAULT_TRIM if args.trim_sd is None else args.trim_sd
        res = seg.segment_recording(rec, window=args.window, min_samples=args.min_samples, trim=trim,
                                    multiplier=seg.DEFAULT_MULTIPLIER if args.multiplier is None else args.multiplier)
    rejected = (f"; rejected {len(res.rejected)} shorter than {args.min_samples} samples "
                f"({', '.join(map(str, res.rejected[:10]))}{' …' if len(res.rejected) > 10 else ''})"
                if res.rejected else "")
    if not res.rows:
        raise InputError(f"{args.file}: no still interval of at least {args.min_samples} samples in {res.samples} "
                         f"samples{rejected}; lower --min-samples or {hint}")
    write_positions(args.out, res.rows, res.columns)
    print(f"found {len(res.rows)} still intervals in {res.samples} samples{rejected}; wrote {args.out}")
    if res.noise is not None:
        sd = ", ".join(f"{s} {'/'.join(f'{v:.3g}' for v in res.noise.sd[3 * i:3 * i + 3])}"
                       for i, s in enumerate(res.sensors))
        other = {f: [s for s in res.sensors if (res.factors or {}).get(s, 1.0) == f] for f in set((res.factors or {}).values())}
        gyro = "".join(f", {' and '.join(v)} unused" if f == float("inf") else f", {' and '.join(v)} at {f:g}×"
                       for f, v in sorted(other.items()) if v and f != 1.0)
        trim = f"trim {res.trim:g} sd ({res.trimmed} samples cut)" if res.trim is not None else "untrimmed"
        print(f"noise sd per axis ({res.noise.source}): {sd}; multiplier {res.multiplier:g}{gyro}, {trim}")
    if choice is not None:
        ok = sorted((c for c in choice.candidates if c.refused is None), key=lambda c: c.score)
        print(f"chosen by the calibration cost among {len(choice.candidates)} settings ({len(ok)} qualified); best: "
              + "; ".join(f"×{c.multiplier:g} trim {c.trim}"
                          + (f" {'/'.join(choice.aux)} ×{c.aux_factor:g}" if choice.aux else "")
                          + f": {c.positions} positions, score {c.score:.3f}" for c in ok[:3]))
    return 0
