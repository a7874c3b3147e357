"""Make the bundled ADIS16405 demo sessions (run from anywhere: `python data/make_data.py`).

Three sessions from the simulator's `adis16405-table1` preset (the paper's Table I sensor
error models are the truth), each position the mean of 100 samples:

* `adis16405_mag.csv`     — 21 magnetometer positions, the paper's protocol (3 × 7);
* `adis16405_acc.csv`     — 36 accelerometer positions, the paper's protocol (3 × 12);
* `adis16405_heading.csv` — both sensors at the 64 heading-sweep attitudes (pitch/roll
  0/0, 0/20, 20/0, 20/20°, yaw in 22.5° steps), with the true yaw/pitch/roll;
* `adis16405_compass.csv` — both sensors at 36 random attitudes and two pointer runs of 8
  (the `compass` protocol, a `run` column), with the heading session's magnetometer triad
  rotation: the same unit, calibrated as one compass (`jaxcal compass`) for Table II.

Unmodelled errors, sized so that the norm RMSE before/after calibration and the heading
RMSE resemble the paper's Table I and II (see data/README.md for how they were sized):

* a per-axis quadratic nonlinearity c = 0.002 (y + c·y·|y|/|y_ref|), in every session;
* a 0.2° rotation of the magnetometer triad against the accelerometer triad, in every
  session (it leaves |m| unchanged, so only the heading session sees it);
* a per-position error the 100-sample mean does not average away: the per-sample noise sd
  is raised from the data sheet's 9 mg / 1.25 mG to 28 mg / 5 mG, so each position mean
  carries N(0, 2.8 mg) / N(0, 0.5 mG) per axis (for position means this is the same thing
  as a per-position error: it stands for bias instability, temperature, fixture vibration
  and the field's own variation during a session).

The files are written to `data/` (the documented source) and copied byte for byte into
`jaxcal/_data/` (what an installed jaxcal ships). `--check` regenerates into memory and
compares with the files on disk instead of writing.
"""

from __future__ import annotations

import argparse
import io
import json
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
PACKAGE_DATA = HERE.parent / "jaxcal" / "_data"

PRESET = "adis16405-table1"
SAMPLES = 100
NONLINEARITY = 0.002
TRIAD_ROTATION_DEG = 0.2
NOISE_SD = {"acc": 28.0, "mag": 5.0}  # per sample; the data sheet says 9 mg, 1.25 mG
#: The sessions; session k (0, 1, 2) uses seed BASE_SEED + k.
SESSIONS = {
    "adis16405_mag.csv": dict(sensor="mag", protocol="paper"),
    "adis16405_acc.csv": dict(sensor="acc", protocol="paper"),
    "adis16405_heading.csv": dict(sensor="both", protocol="heading-sweep"),
    "adis16405_compass.csv": dict(sensor="both", protocol="compass"),
}
#: The session whose magnetometer triad rotation the compass session shares (one unit).
SAME_UNIT = {"adis16405_compass.csv": "adis16405_heading.csv"}
#: Chosen with `--scan 20`: of the bases 1..20, the one whose twelve demo numbers (Table I
#: RMSE before/after of both sensors, Table II without/with at four tilts) lie closest to
#: their mean over the 20 bases, in units of their spread: a typical draw, not the luckiest.
BASE_SEED = 19
META = "adis16405_session.json"


def make(base_seed: int = None) -> dict[str, str]:
    """The text of every bundled file, by name."""
    base_seed = BASE_SEED if base_seed is None else base_seed
    from jaxcal.core import model
    from jaxcal.files.io import write_csv
    from jaxcal.sim.simulator import Field, simulate

    field = Field()  # 481.25 mG (the paper's IGRF-11 value), inclination 66°, declination 3° E
    files, sessions, triad = {}, {}, {}
    for k, (name, kw) in enumerate(SESSIONS.items()):
        kw = {**kw, "seed": base_seed + k}
        same = {"triad_rotation_vector_deg": rotation_vector_deg(triad[SAME_UNIT[name]])} if name in SAME_UNIT else {}
        sim = simulate(preset=PRESET, samples=SAMPLES, nonlinearity=NONLINEARITY,
                       triad_rotation_deg=TRIAD_ROTATION_DEG, noise_sd=NOISE_SD, field=field, **kw, **same)
        triad[name] = sim.triad_rotation
        buf = io.StringIO()
        write_csv(buf, sim.columns())
        files[name] = buf.getvalue()
        sessions[name] = {**kw, **same, "positions": int(sim.position.max()) + 1}
        truth = {s: model.to_dict(p) for s, p in sim.truth.items()}
    meta = {
        "format": "jaxcal.demo-data", "version": 1,
        "made_by": "python data/make_data.py", "base_seed": base_seed, "preset": PRESET, "samples_per_position": SAMPLES,
        "units": {"acc": "mg", "mag": "mG", "angles": "deg"},
        "reference": {"acc": 1000.0, "mag": field.magnitude},
        "field": {"magnitude_mG": field.magnitude, "inclination_deg": field.inclination_deg,
                  "declination_deg": field.declination_deg},
        "unmodelled": {"nonlinearity": NONLINEARITY, "triad_rotation_deg": TRIAD_ROTATION_DEG,
                       "noise_sd_per_sample": NOISE_SD,
                       "noise_sd_per_position": {s: v / np.sqrt(SAMPLES) for s, v in NOISE_SD.items()}},
        "sessions": sessions,
        "truth": truth,  # the Table I preset: the same in every session
    }
    files[META] = json.dumps(meta, indent=2) + "\n"
    return files


def rotation_vector_deg(R) -> list[float]:
    """The rotation vector (degrees) of a rotation matrix (angles well below 180°)."""
    R = np.asarray(R, dtype=float)
    angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-12:
        return [0.0, 0.0, 0.0]
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return (np.degrees(angle) * axis).tolist()


def demo_numbers(files: dict[str, str]) -> list[float]:
    """The twelve numbers the demo prints for these files (LM calibrations): MAG and ACC
    RMSE before/after, then the heading RMSE without and with calibration at each tilt."""
    import tempfile

    from jaxcal.sim import demo

    with tempfile.TemporaryDirectory() as d:
        for n, text in files.items():
            (pathlib.Path(d) / n).write_bytes(text.encode())
        r = demo.reproduce(d, methods=(("lm", "LM"),))
    h = r.heading
    return ([r.mag.calibrations["lm"].rmse_before, r.mag.calibrations["lm"].rmse_after,
             r.acc.calibrations["lm"].rmse_before, r.acc.calibrations["lm"].rmse_after]
            + [h.rmse_before[t] for t in h.tilts] + [h.rmse_after["lm"][t] for t in h.tilts])


def scan(n: int) -> int:
    """Print the demo numbers for base seeds 1..n, their mean and sd, and the typical base."""
    from jaxcal.sim.demo import PAPER_RMSE, PAPER_TABLE2

    names = ["MAG bef", "MAG aft", "ACC bef", "ACC aft"] + [f"w/o {p}/{r}" for p, r in PAPER_TABLE2] \
        + [f"with {p}/{r}" for p, r in PAPER_TABLE2]
    paper = [*PAPER_RMSE["mag"], *PAPER_RMSE["acc"]] + [v[0] for v in PAPER_TABLE2.values()] \
        + [v[1] for v in PAPER_TABLE2.values()]
    print("base " + " ".join(f"{x:>10}" for x in names))
    rows = []
    for b in range(1, n + 1):
        rows.append(demo_numbers(make(b)))
        print(f"{b:>4} " + " ".join(f"{x:>10.3f}" for x in rows[-1]), flush=True)
    r = np.array(rows)
    mean, sd = r.mean(0), r.std(0, ddof=1)
    print("mean " + " ".join(f"{x:>10.3f}" for x in mean))
    print("sd   " + " ".join(f"{x:>10.3f}" for x in sd))
    print("paper" + " ".join(f"{x:>10.3f}" for x in paper))
    dist = np.sqrt(np.mean(((r - mean) / sd) ** 2, axis=1))
    best = int(np.argmin(dist)) + 1
    print(f"typical base seed (closest to the mean, rms {dist[best - 1]:.2f} sd): {best}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare with the files on disk; write nothing")
    ap.add_argument("--scan", type=int, metavar="N",
                    help="print the demo's numbers for base seeds 1..N and the most typical one; write nothing")
    args = ap.parse_args(argv)
    if args.scan:
        return scan(args.scan)
    files = make()
    if args.check:
        stale = [f"{d.name}/{n}" for d in (HERE, PACKAGE_DATA) for n, text in files.items()
                 if not (d / n).exists() or (d / n).read_bytes() != text.encode()]
        for s in stale:
            print(f"out of date: {s}")
        return 1 if stale else 0
    PACKAGE_DATA.mkdir(exist_ok=True)
    for d in (HERE, PACKAGE_DATA):
        for n, text in files.items():
            (d / n).write_bytes(text.encode())  # as is: the CSV rows end in \r\n
    print(f"wrote {', '.join(files)} to {HERE} and {PACKAGE_DATA}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
