HELP = "capture averaged static positions from a serial bridge, guided"
DESCRIPTION = """Guided capture of static positions for calibration. For each position of the protocol
(paper-acc: 3 x 12 positions about x, y, z; paper-mag: 3 x 7; N: N free orientations) it says what
to do, waits for Enter, waits until the unit is still (gyro and accelerometer sd under the
thresholds), averages --samples samples and appends the row to the positions CSV at once, then
shows the coverage against the paper's rule (>= 3 positions per quadrant per axis).
--resume continues an interrupted session; --auto runs without prompts (scripted rigs: after each
position the unit must move, then settle). The bridges and their rules are those of jaxcal
record (see jaxcal record --help and docs/recording.md). JAX (for the coverage count) is loaded
before the port is opened, so that the port does not fill up while it loads.
Exit codes: 0 every position captured, or q at a prompt; 1 an unexpected internal error (a
traceback); 2 bad arguments, a position that never became still with --auto, or the bridge
failed (the positions captured so far are kept: continue with --resume); 130 Ctrl-C."""


def add_arguments(p):
    from .record import add_bridge_arguments

    add_bridge_arguments(p)
    p.add_argument("--protocol", required=True, metavar="{paper-acc,paper-mag,N}",
                   help="paper-acc (36 positions), paper-mag (21), or a number of positions")
    p.add_argument("--samples", type=int, default=100, help="samples averaged per position (default 100)")
    p.add_argument("--out", required=True, metavar="positions.csv")
    p.add_argument("--resume", action="store_true", help="continue the session in --out")
    p.add_argument("--auto", action="store_true", help="no prompts: capture each still position after motion")
    p.add_argument("--gyro-sd", type=float, default=3.0, help="stillness: largest gyro sd, deg/s (default 3)")
    p.add_argument("--acc-sd", type=float, default=30.0, help="stillness: largest accelerometer sd, mg (default 30)")
    p.add_argument("--still-timeout", type=float, default=60.0, metavar="S",
                   help="give up on a position after S seconds without stillness (default 60)")


def run(args):
    from ..device.positions import Stillness, capture, captured_positions, check_capture_args
    from .record import open_bridge

    # bad --protocol, --samples, thresholds or --out: say so before touching the port
    check_capture_args(args.protocol, args.samples, args.still_timeout)
    crit = Stillness(args.gyro_sd, args.acc_sd)
    existing = captured_positions(args.out, args.protocol, resume=args.resume)
    bridge = open_bridge(args)
    try:
        capture(bridge, args.out, protocol=args.protocol, samples=args.samples, resume=args.resume,
                auto=args.auto, crit=crit, still_timeout=args.still_timeout, existing=existing)
    finally:
        bridge.close()
        print(f"bridge: {bridge.stats.summary(bridge.name)}", flush=True)
    return 0
