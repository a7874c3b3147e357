HELP = "find still intervals in a recording and average them into positions"
DESCRIPTION = """Find the still intervals of a continuous recording (jaxcal record's CSV): windows of
--window samples whose gyro and accelerometer sd are under the thresholds. Each interval of at
least --min-samples samples is averaged into one position of the positions CSV; shorter ones are
rejected and reported. Exit codes: 0 positions written; 1 an unexpected internal error (a
traceback); 2 bad arguments, a file that is not a recording, or no still interval long enough."""
#: jaxcal.cli: this command computes nothing with JAX.
USES_JAX = False


def add_arguments(p):
    p.add_argument("file", metavar="FILE.csv", help="a recording written by jaxcal record")
    p.add_argument("--out", required=True, metavar="positions.csv")
    p.add_argument("--window", type=int, default=64, help="samples per stillness window (default 64)")
    p.add_argument("--min-samples", type=int, default=100,
                   help="shortest interval averaged into a position (default 100, the paper's)")
    p.add_argument("--gyro-sd", type=float, default=3.0, help="stillness: largest gyro sd, deg/s (default 3)")
    p.add_argument("--acc-sd", type=float, default=30.0, help="stillness: largest accelerometer sd, mg (default 30)")


def run(args):
    from ..errors import InputError
    from ..device.positions import Stillness, segment, write_positions

    res = segment(args.file, window=args.window, min_samples=args.min_samples,
                  crit=Stillness(args.gyro_sd, args.acc_sd))
    rejected = (f"; rejected {len(res.rejected)} shorter than {args.min_samples} samples "
                f"({', '.join(map(str, res.rejected[:10]))}{' …' if len(res.rejected) > 10 else ''})"
                if res.rejected else "")
    if not res.rows:
        raise InputError(f"{args.file}: no still interval of at least {args.min_samples} samples in {res.samples} "
                         f"samples{rejected}; lower --min-samples or raise --gyro-sd / --acc-sd")
    write_positions(args.out, res.rows)
    print(f"found {len(res.rows)} still intervals in {res.samples} samples{rejected}; wrote {args.out}")
    return 0
