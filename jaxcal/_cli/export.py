HELP = "write a calibration in a firmware's own convention: ArduPilot, PX4, C, Fusion, JSON"
DESCRIPTION = """Write CAL.json (a jaxcal calibration, or a jaxcal.compass calibration) in the
convention, units and parameter names of the firmware that applies it:

  ardupilot  Mission Planner parameter file: COMPASS_OFS/DIA/ODI/SCALE (mGauss, offset added)
             and/or INS_ACCOFFS/INS_ACCSCAL (m/s^2, offset subtracted); --instance 1-3
  px4        QGroundControl .params file: CAL_MAGn_*OFF/*SCALE/*ODIAG (gauss) and/or
             CAL_ACCn_*OFF/*SCALE (m/s^2), offsets subtracted; --instance 0-3
  c          C header: static const float bias and matrix, static inline apply function
  fusion     x-io Fusion initialisers: softIronMatrix/hardIronOffset, or the accelerometer's
             misalignment/sensitivity/offset (g)
  json       bias, matrix and units as plain JSON, with the source record

mg -> m/s^2 uses g = 9.80665 (ArduPilot's GRAVITY_MSS, PX4's CONSTANTS_ONE_G). Where a target
cannot represent the calibration exactly (a symmetric matrix drops the rotation of T*SF's
polar factor; ArduPilot's and PX4's accelerometers have no cross-axis terms; PX4's loader
skips a parameter vector within 0.01 of the one in use; a compass's cubic terms and heading
offset are not a matrix) the closest representation is written and what was dropped is
printed as numbers; --strict refuses instead (exit 2).

A compass calibration (jaxcal compass --json) exports both sensors in its body frame to every
target. ArduPilot and PX4 write them for their orientation none and drop the magnetometer's
rotation (body * mag_to_acc * T*SF's polar factor), the accelerometer's rotation to the body
and its cross-axis terms; the last DROPPED line is the heading all of that costs against
jaxcal apply (worst case over attitudes within 60 deg of level at the compass's dip).
ardupilot --custom-rotation also writes the rotations (COMPASS_ORIENTn = 102 with CUST_ROT2_*,
COMPASS_EXTERNn = 2, AHRS_ORIENTATION = 101 with CUST_ROT1_*): the magnetometer is then exact.

The file goes to --out, or to stdout (the report then goes to stderr)."""


def add_arguments(p):
    import argparse

    from ..files.export import FORMATS
    from ..files.export._common import UNITS

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("calibration", metavar="CAL.json", help="a calibration JSON (jaxcal calibrate --json) or compass JSON")
    p.add_argument("--format", required=True, choices=tuple(FORMATS), help="the target")
    p.add_argument("--instance", type=int, default=None, metavar="N",
                   help="the target's sensor number: ArduPilot 1-3 (default 1), PX4 0-3 (default 0); a compass's "
                        "two sensors both get N")
    p.add_argument("--out", metavar="FILE", help="write the file here (default: stdout)")
    p.add_argument("--strict", action="store_true", help="refuse (exit 2) unless the target is exact")
    p.add_argument("--units", choices=tuple(UNITS), default=None,
                   help="units of the calibration's data, when its JSON does not say (x,y,z files)")
    p.add_argument("--sensor", choices=("acc", "mag"), default=None, help="which sensor, when the JSON does not say")
    p.add_argument("--inclination", type=float, default=None, metavar="DEG",
                   help="magnetic inclination for the heading errors (default: the calibration's, a compass's dip, "
                        "else 65)")
    p.add_argument("--custom-rotation", action="store_true",
                   help="ardupilot, compass calibration: write its rotations to the body frame as ArduPilot custom "
                        "orientations (CUST_ROT1/2, AHRS_ORIENTATION, COMPASS_ORIENTn, COMPASS_EXTERNn)")


def run(args):
    import sys

    from ..files.export import export, load

    cal = load(args.calibration)
    res = export(cal, args.format, instance=args.instance, units=args.units, sensor=args.sensor,
                 inclination=args.inclination, strict=args.strict, custom_rotation=args.custom_rotation)
    report = sys.stderr if args.out is None else sys.stdout
    if args.out is None:
        sys.stdout.write(res.text)
    else:
        with open(args.out, "w") as f:
            f.write(res.text)
    for n in res.notes:
        print(f"{args.format}: {n}", file=report)
    if res.losses:
        for loss in res.losses:
            print(f"{args.format}: DROPPED {loss.text}", file=report)
    else:
        print(f"{args.format}: exact", file=report)
    if args.out is not None:
        print(f"wrote {args.out}", file=report)
    return 0
