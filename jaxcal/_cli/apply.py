HELP = "calibrated vectors of every row of a recording or positions file"
DESCRIPTION = """Apply CAL.json to every row of INPUT.csv (a recording or a positions file): the
columns of the calibration's sensor (acc_*/mag_*, else x,y,z) are replaced by the calibrated
vector y = T*SF*(raw - b) (jaxcal.core.model.apply, the function the exports are tested
against). Rows are not averaged; t, seq, unit and position columns are copied. A compass
calibration (jaxcal compass --json) on a paired file gives acc_* and mag_* in the body frame
and pitch_deg, roll_deg, heading_deg, heading_sd_deg per row."""


def add_arguments(p):
    p.add_argument("calibration", metavar="CAL.json")
    p.add_argument("input", metavar="INPUT.csv")
    p.add_argument("--out", required=True, metavar="OUT.csv")


def run(args):
    from ..apps.apply import apply_file
    from ..files.io import write_csv

    cols = apply_file(args.calibration, args.input)
    write_csv(args.out, cols)
    n = len(next(iter(cols.values()))) if cols else 0
    print(f"wrote {args.out}: {n} rows")
    return 0
