HELP = "simulate an ADIS16405 session (positions CSV with the true attitude)"
DESCRIPTION = """Simulate static positions of an ADIS16405 accelerometer (mg) and/or magnetometer (mG):
attitudes -> true specific force and Earth field -> raw readings through the inverse SEM
-> per-sample noise -> the mean of K samples per position. Seeded and reproducible."""


def add_arguments(p):
    from ..sim.simulator import PRESETS, PROTOCOLS

    p.add_argument("--preset", default="adis16405-table1", choices=PRESETS,
                   help="adis16405-table1: the paper's Table I SEM; adis16405-random: a unit drawn from data-sheet tolerances")
    p.add_argument("--sensor", default="mag", choices=("acc", "mag", "both"))
    p.add_argument("--protocol", default="paper", choices=PROTOCOLS)
    p.add_argument("--positions", type=int, default=None, help="number of positions (paper: 36 acc / 21 mag; random: 36)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=100, help="samples averaged per position (default 100)")
    p.add_argument("--per-sample", action="store_true", help="write every sample with its position index instead of the means")
    p.add_argument("--nonlinearity", type=float, default=0.0, help="unmodelled per-axis quadratic error c: y + c*y*|y|/|y_ref|")
    p.add_argument("--triad-rotation-deg", type=float, default=0.0, help="unmodelled rotation of the mag triad against the acc triad")
    p.add_argument("--body-rotation-deg", type=float, default=0.0,
                   help="misalignment of the sensors against the body (random axis), for the compass protocols")
    p.add_argument("--axes", default="+X+Y+Z", help="sensor-to-body axis mapping, e.g. -Y+X+Z")
    p.add_argument("--mag-axes", default=None, help="the magnetometer's own axis mapping when mounted differently (default: --axes)")
    p.add_argument("--truth", metavar="TRUTH.json", help="also write the true parameters")
    p.add_argument("--out", required=True, metavar="FILE.csv")


def run(args):
    from ..core import model
    from ..files.io import save_json, write_csv
    from ..sim.simulator import simulate

    sim = simulate(preset=args.preset, sensor=args.sensor, protocol=args.protocol, positions=args.positions,
                   seed=args.seed, samples=args.samples, per_sample=args.per_sample,
                   nonlinearity=args.nonlinearity, triad_rotation_deg=args.triad_rotation_deg, axes=args.axes,
                   body_rotation_deg=args.body_rotation_deg, mag_axes=args.mag_axes)
    write_csv(args.out, sim.columns())
    if args.truth:
        save_json(args.truth, {
            "format": "jaxcal.truth", "preset": args.preset, "seed": args.seed,
            "field": {"magnitude_mG": sim.field.magnitude, "inclination_deg": sim.field.inclination_deg,
                      "declination_deg": sim.field.declination_deg},
            "sensors": {s: {"params": model.to_dict(p), "reference": sim.reference[s], "noise_sd": sim.noise_sd[s]}
                        for s, p in sim.truth.items()},
            "triad_rotation_matrix": sim.triad_rotation.tolist(), "body_rotation_matrix": sim.body_rotation.tolist(),
        })
    n = int(sim.position.max()) + 1
    print(f"wrote {args.out}: {n} positions x {args.samples} samples ({args.sensor}, {args.protocol}, seed {args.seed})")
