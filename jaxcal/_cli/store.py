HELP = "keep calibrations per unit serial: store add / get / list (a directory of JSON files)"
DESCRIPTION = """A calibration store: one JSON file per calibration under DIR/<unit>/, with the
unit's serial, the sensor, the date and the jaxcal version. DIR is --store, else $JAXCAL_STORE,
else $XDG_DATA_HOME/jaxcal/store (~/.local/share/jaxcal/store).

  jaxcal store add CAL.json --unit SERIAL [--date DATE]
  jaxcal store get --unit SERIAL [--at DATE] [--sensor S] [--out FILE]
  jaxcal store list [--unit SERIAL]

`list --unit` shows the unit's history with the drift between consecutive calibrations of a
sensor: the parameter that moved most, as its change over the combined CRB sd (|z| > 3 is
more than the noise explains)."""


def add_arguments(p):
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    a = sub.add_parser("add", help="store a calibration JSON for a unit")
    a.add_argument("calibration", metavar="CAL.json")
    a.add_argument("--unit", required=True, metavar="SERIAL")
    a.add_argument("--date", default=None, help="calibration date, ISO 8601 (default now, UTC)")
    g = sub.add_parser("get", help="the calibration of a unit in force at a date (default the latest)")
    g.add_argument("--unit", required=True, metavar="SERIAL")
    g.add_argument("--at", default=None, metavar="DATE", help="ISO 8601 date or date-time (a date includes that day)")
    g.add_argument("--sensor", default=None, help="acc, mag or compass, when the unit has several")
    g.add_argument("--out", default=None, metavar="FILE", help="write the calibration JSON here (default stdout)")
    ls = sub.add_parser("list", help="units in the store, or one unit's history with drift")
    ls.add_argument("--unit", default=None, metavar="SERIAL")
    for q in (a, g, ls):
        q.add_argument("--store", default=None, metavar="DIR", help="the store directory")


def run(args):
    import json
    import sys

    from ..files import store
    from ..files.io import save_json

    d = args.store or store.default_dir()
    if args.action == "add":
        path = store.add(d, args.calibration, args.unit, date=args.date)
        print(f"stored {args.calibration} for unit {args.unit}: {path}")
        return 0
    if args.action == "get":
        e = store.get(d, args.unit, at=args.at, sensor=args.sensor)
        if args.out:
            save_json(args.out, e.calibration)
            print(f"unit {e.unit}, {e.sensor} calibration of {e.date.isoformat()} (jaxcal {e.jaxcal_version}): wrote {args.out}")
        else:
            json.dump(e.calibration, sys.stdout, indent=2)
            sys.stdout.write("\n")
        return 0
    if args.unit is None:
        es = store.entries(d)
        if not es:
            print(f"{d}: empty")
            return 0
        units = {}
        for e in es:
            units.setdefault(e.unit, []).append(e)
        print(f"{'unit':<16} {'calibrations':>12}  {'sensors':<16} latest")
        for u, xs in units.items():
            print(f"{u:<16} {len(xs):>12}  {','.join(sorted({e.sensor for e in xs})):<16} {xs[-1].date.isoformat()}")
        return 0
    rows = store.history(d, args.unit)
    if not rows:
        print(f"no calibration of unit {args.unit!r} in {d}")
        return 0
    print(f"unit {args.unit}: {len(rows)} calibration(s)")
    print(f"{'date':<32} {'sensor':<8} {'method':<10} {'rmse_after':>10}  {'jaxcal':<10} drift from previous")
    for e, dr in rows:
        c = e.calibration
        rmse = c.get("rmse_after")
        text = "-"
        if dr is not None:
            k, z = dr.worst
            text = (f"largest {k} {dr.change[k]:+.4g} = {z:+.2f} CRB sd" if k is not None
                    else "no crb_sd: " + ", ".join(f"{k} {v:+.3g}" for k, v in dr.change.items()))
        print(f"{e.date.isoformat():<32} {e.sensor:<8} {c.get('method', '-')!s:<10} "
              f"{(f'{rmse:.4g}' if isinstance(rmse, (int, float)) else '-'):>10}  {e.jaxcal_version!s:<10} {text}")
    return 0
