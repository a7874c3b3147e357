HELP = "compare optimizer strategies on simulated units (Monte-Carlo)"
DESCRIPTION = """Monte-Carlo over simulated ADIS16405 units (Table I preset and random units; MAG 21 and
ACC 36 paper positions): for each method the parameter RMSE as a ratio to the Cramer-Rao
bound, sigma after as a ratio to the best method, iterations, failures and warm time per unit."""


def add_arguments(p):
    from ..apps.compare import PROBLEMS, STRATEGIES

    p.add_argument("--units", type=int, default=50, help="simulated units per problem (default 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", nargs="+", default=list(STRATEGIES), choices=STRATEGIES, metavar="M",
                   help=f"strategies ({', '.join(STRATEGIES)})")
    p.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS), metavar="P",
                   help=f"problems ({', '.join(PROBLEMS)})")
    p.add_argument("--json", metavar="OUT.json", help="also write the rows as JSON")


def run(args):
    from ..apps.compare import compare, format_table
    from ..errors import InputError
    from ..files.io import save_json

    if args.units < 2:
        raise InputError(f"--units must be at least 2, got {args.units}")
    rows = compare(units=args.units, seed=args.seed, strategies=tuple(args.methods), problems=tuple(args.problems))
    print(f"jaxcal compare: {args.units} units per problem, seed {args.seed}")
    print(format_table(rows))
    if args.json:
        save_json(args.json, rows)
    return 0
