HELP = "reproduce the paper's Table I, Table II and Fig. 4/5 on the bundled ADIS16405 data"
DESCRIPTION = """Calibrate the bundled ADIS16405 sessions (21 magnetometer and 36 accelerometer positions,
simulated from the paper's Table I; see data/README.md) with Thin-Shell and Levenberg-Marquardt,
print Table I (estimated parameters, RMSE before/after) and Table II (heading RMSE at pitch/roll
0/0, 0/20, 20/0, 20/20 deg, without and with calibration) beside the paper's values, and write
the figures: per-position norm deviation of MAG and ACC (the paper's Fig. 4 and 5) and the
heading error against azimuth."""


def add_arguments(p):
    p.add_argument("--out-dir", default="jaxcal-demo", metavar="DIR",
                   help="where the figures go (default ./jaxcal-demo, created if needed)")
    p.add_argument("--no-plots", action="store_true", help="print the tables only (no matplotlib needed)")
    p.add_argument("--json", metavar="OUT.json", help="also write the tables' numbers as JSON")
    p.add_argument("--data-dir", metavar="DIR", default=None,
                   help="run on the files of data/ in DIR instead of the bundled ones")


def run(args):
    import sys
    import time

    from ..sim import demo
    from ..files.io import save_json

    t0 = time.perf_counter()
    plots = not args.no_plots
    if plots and not demo.matplotlib_available():
        print("jaxcal demo: warning: matplotlib is not installed, so no figures are made "
              "(pip install 'jaxcal[plot]'; --no-plots silences this)", file=sys.stderr)
        plots = False
    result = demo.reproduce(args.data_dir)
    print(demo.report(result))
    print()
    if plots:
        paths = demo.figures(result, args.out_dir)
        print(f"figures in {args.out_dir}/: " + ", ".join(p.name for p in paths))
    if args.json:
        save_json(args.json, result.to_json())
        print(f"wrote {args.json}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0
