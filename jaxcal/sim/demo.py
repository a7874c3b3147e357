"""The paper, reproduced: Table I, Table II and Fig. 4/5 of Šipoš, Roháč & Nováček (2012)
on the bundled ADIS16405 sessions.

    result = jaxcal.sim.demo.reproduce()          # calibrate MAG and ACC, heading before/after
    print(jaxcal.sim.demo.table1(result))
    print(jaxcal.sim.demo.table2(result))
    jaxcal.sim.demo.figures(result, "jaxcal-demo")  # needs matplotlib

The sessions are simulated (`data/make_data.py`; the simulator's `adis16405-table1` preset,
so the paper's Table I models are the truth, plus unmodelled errors sized to resemble the
paper's residuals). Both sensors are calibrated with Thin-Shell (the re-opened-interval
default mode) and Levenberg–Marquardt from `jaxcal.calibrate`; the heading comes from
`jaxcal.attitude` (body x forward, y right, z down; declination of the session's field
added). Nothing here re-derives the model.

`data_file(name)` finds a bundled file whether jaxcal runs from a clone, an editable install
or a wheel: first the package's `jaxcal/_data/`, then the clone's `data/`.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import pathlib
import time

import numpy as np

from ..errors import InputError

#: The bundled sessions (see data/README.md).
MAG_FILE = "adis16405_mag.csv"
ACC_FILE = "adis16405_acc.csv"
HEADING_FILE = "adis16405_heading.csv"
COMPASS_FILE = "adis16405_compass.csv"
META_FILE = "adis16405_session.json"
DATA_FILES = (MAG_FILE, ACC_FILE, HEADING_FILE, COMPASS_FILE, META_FILE)

#: The calibrations the demo runs: (method, label).
METHODS = (("thinshell", "Thin-Shell"), ("lm", "LM"))

#: The paper's Table I RMSE (before, after) and Table II heading RMSE (without, with), deg.
PAPER_RMSE = {"mag": (1.9, 0.4), "acc": (9.5, 2.5)}
PAPER_TABLE2 = {(0, 0): (1.663, 0.534), (0, 20): (1.270, 0.462), (20, 0): (2.012, 0.567), (20, 20): (1.303, 0.563)}

#: Figure file names.
FIGURES = ("fig4_mag_norm.png", "fig5_acc_norm.png", "heading_error.png")

_UNITS = {"mag": "mG", "acc": "mg"}
_NAMES = {"mag": "MAG", "acc": "ACC"}


# --- the bundled data -----------------------------------------------------------------

def data_file(name: str, data_dir=None) -> pathlib.Path:
    """Path of a bundled demo file (`adis16405_mag.csv`, ...): `data_dir` if given, else
    the installed package's `jaxcal/_data/`, else the source tree's `data/`."""
    if data_dir is not None:
        p = pathlib.Path(data_dir) / name
        if not p.is_file():
            raise InputError(f"{p}: no such file (a demo data directory holds {', '.join(DATA_FILES)})")
        return p
    tried = []
    packaged = importlib.resources.files("jaxcal").joinpath("_data", name)
    if isinstance(packaged, pathlib.Path) and packaged.is_file():  # a zipped install is not a Path
        return packaged
    tried.append(str(packaged))
    source = pathlib.Path(__file__).resolve().parent.parent / "data" / name
    if source.is_file():
        return source
    tried.append(str(source))
    raise InputError(
        f"bundled demo file {name} not found (looked in {' and '.join(tried)}): this jaxcal was "
        "installed without its package data; reinstall it from a clone (pip install .), or "
        "pass --data-dir DIR with the files of data/"
    )


def load_meta(data_dir=None) -> dict:
    """The sessions' description written by `data/make_data.py` (field, seeds, errors)."""
    with open(data_file(META_FILE, data_dir)) as f:
        return json.load(f)


# --- results --------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class SensorResult:
    """One sensor's calibrations. `norm_before`/`norm_after[method]` are |ŷ_i| − |y| per
    position (units): the quantity of the paper's Fig. 4 and 5."""

    sensor: str
    units: str
    reference: float
    path: str
    positions: np.ndarray
    calibrations: dict
    norm_before: np.ndarray
    norm_after: dict


@dataclasses.dataclass(frozen=True)
class HeadingResult:
    """The heading sweep: true attitude, heading error ψ̂ − ψ (deg, wrapped to ±180) per
    position before and after calibration, and its RMSE per nominal (pitch, roll)."""

    path: str
    yaw_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    tilts: tuple
    declination_deg: float
    error_before: np.ndarray
    error_after: dict
    rmse_before: dict
    rmse_after: dict
    compass: "CompassResult | None" = None


@dataclasses.dataclass(frozen=True)
class CompassResult:
    """The unit calibrated as one compass (`jaxcal.apps.compass.fit_compass`) on the paired
    session, and the heading sweep's error with it. Angles in degrees."""

    path: str
    n_positions: int
    converged: bool
    mag_to_acc_deg: np.ndarray
    mag_to_acc_sd_deg: np.ndarray
    mag_to_acc_truth_deg: np.ndarray
    heading_sd_rms: float
    error: np.ndarray
    rmse: dict


@dataclasses.dataclass(frozen=True)
class DemoResult:
    mag: SensorResult
    acc: SensorResult
    heading: HeadingResult
    meta: dict
    methods: tuple
    seconds: float

    def to_json(self) -> dict:
        """The demo's numbers as a JSON-able dict (what `jaxcal demo --json` writes)."""
        from ..core import model

        def sensor(s: SensorResult):
            return {
                "file": s.path, "units": s.units, "reference": s.reference, "n_positions": len(s.positions),
                "paper": {"params": _table1_truth(s.sensor), "rmse_before": PAPER_RMSE[s.sensor][0],
                          "rmse_after": PAPER_RMSE[s.sensor][1]},
                "methods": {m: {"params": model.to_dict(c.params), "rmse_before": c.rmse_before,
                                "rmse_after": c.rmse_after, "converged": c.converged}
                            for m, c in s.calibrations.items()},
            }

        h = self.heading
        key = lambda t: f"{t[0]:g}/{t[1]:g}"
        return {
            "format": "jaxcal.demo", "version": 1, "seconds": self.seconds,
            "table1": {"mag": sensor(self.mag), "acc": sensor(self.acc)},
            "table2": {
                "file": h.path, "declination_deg": h.declination_deg,
                "rmse_without": {key(t): h.rmse_before[t] for t in h.tilts},
                "rmse_with": {m: {key(t): v[t] for t in h.tilts} for m, v in h.rmse_after.items()},
                "rmse_with_compass": None if h.compass is None else {key(t): h.compass.rmse[t] for t in h.tilts},
                "compass": None if h.compass is None else {
                    "file": h.compass.path, "n_positions": h.compass.n_positions, "converged": h.compass.converged,
                    "mag_to_acc_rotation_deg": h.compass.mag_to_acc_deg.tolist(),
                    "mag_to_acc_rotation_sd_deg": h.compass.mag_to_acc_sd_deg.tolist(),
                    "mag_to_acc_rotation_truth_deg": h.compass.mag_to_acc_truth_deg.tolist(),
                    "heading_sd_rms_deg": h.compass.heading_sd_rms},
                "paper": {key(t): {"without": w, "with": c} for t, (w, c) in PAPER_TABLE2.items()},
            },
        }


def _table1_truth(sensor):
    from .simulator import TABLE1

    return dict(TABLE1[sensor])


def _wrap180(deg):
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def _calibrate_sensor(sensor, reference, data_dir, methods) -> SensorResult:
    import warnings

    from ..core import model
    from ..apps.calibration import calibrate
    from ..files.io import read_positions

    path = data_file(f"adis16405_{sensor}.csv", data_dir)
    pos = read_positions(path, sensor)
    cals, after = {}, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the demo reports convergence itself
        for method, _ in methods:
            cals[method] = calibrate(pos.xyz, reference, method=method)
            after[method] = np.asarray(model.norm_errors(cals[method].params, pos.xyz, reference))
    before = np.asarray(model.norm_errors(model.Params.identity(), pos.xyz, reference))
    return SensorResult(sensor, _UNITS[sensor], float(reference), str(path), pos.xyz, cals, before, after)


def _heading(mag: SensorResult, acc: SensorResult, declination_deg, data_dir, methods,
             compass_meta=None) -> HeadingResult:
    from ..core import model
    from ..apps.heading import attitude
    from ..files.io import read_pairs, read_table

    path = data_file(HEADING_FILE, data_dir)
    a, m, _, _ = read_pairs(path)
    table = read_table(path)
    missing = [c for c in ("yaw_deg", "pitch_deg", "roll_deg") if c not in table.header]
    if missing:
        raise InputError(f"{path}: the heading sweep needs the true attitude columns {', '.join(missing)}")
    yaw, pitch, roll = table.numeric(["yaw_deg", "pitch_deg", "roll_deg"]).T
    nominal = list(zip(np.round(pitch).astype(int).tolist(), np.round(roll).astype(int).tolist()))
    tilts = tuple(sorted(set(nominal)))
    groups = {t: np.array([n == t for n in nominal]) for t in tilts}

    def errors(acc_v, mag_v):
        _, _, psi = attitude(acc_v, mag_v, declination_deg=declination_deg)
        return _wrap180(psi - yaw)

    before = errors(a, m)
    after = {meth: errors(np.asarray(model.apply(acc.calibrations[meth].params, a)),
                          np.asarray(model.apply(mag.calibrations[meth].params, m)))
             for meth, _ in methods}
    rmse = lambda e: {t: _rms(e[g]) for t, g in groups.items()}
    compass = None
    if compass_meta is not None:
        fit, cpath = _fit_compass(compass_meta, data_dir)
        _, _, psi = fit.attitude(a, m, declination_deg=declination_deg)
        e = _wrap180(psi - yaw)
        rec = fit.to_json()["mag_to_acc"]
        # The simulator rotates the magnetometer triad by R; the compass model's mag-to-acc
        # rotation undoes it: its truth is the opposite rotation vector.
        truth = -np.asarray(compass_meta.get("triad_rotation_vector_deg", [np.nan] * 3), dtype=float)
        compass = CompassResult(str(cpath), fit.n_positions, bool(fit.converged), np.asarray(rec["rotation_deg"]),
                                np.asarray(rec["sd_deg"]), truth, float(fit.heading_sd_rms), e, rmse(e))
    return HeadingResult(str(path), yaw, pitch, roll, tilts, float(declination_deg), before, after,
                         rmse(before), {meth: rmse(e) for meth, e in after.items()}, compass)


def _fit_compass(meta: dict, data_dir):
    """The compass fit of the paired session (both sensors at the same attitudes, pointer runs)."""
    import warnings

    from ..apps.compass import fit_compass
    from ..files.io import read_pairs, read_table

    path = data_file(COMPASS_FILE, data_dir)
    a, m, _, _ = read_pairs(path)
    table = read_table(path)
    run = table.numeric(["run"])[:, 0] if "run" in table.header else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the demo reports convergence itself
        fit = fit_compass(a, m, gravity=meta["reference"]["acc"], field=meta["reference"]["mag"], run=run)
    return fit, path


def reproduce(data_dir=None, *, methods=METHODS) -> DemoResult:
    """Calibrate the bundled MAG (21 positions) and ACC (36) sessions with Thin-Shell and LM
    against the sessions' reference magnitudes, and compute the heading error of the
    64-position sweep without and with the calibrations — and, where the data hold the
    paired session (`adis16405_compass.csv`), with the unit calibrated as one compass
    (both SEMs and the rotation between the triads, `jaxcal compass`).

    **Arguments:**
    - `data_dir`: a directory with the files of `data/` (default: the bundled ones).
    - `methods`: ((method, label), ...) to calibrate with (default Thin-Shell and LM).

    **Returns:** a `DemoResult` (`table1`, `table2` and `figures` format it)."""
    t0 = time.perf_counter()
    meta = load_meta(data_dir)
    methods = tuple(methods)
    mag = _calibrate_sensor("mag", meta["reference"]["mag"], data_dir, methods)
    acc = _calibrate_sensor("acc", meta["reference"]["acc"], data_dir, methods)
    session = meta.get("sessions", {}).get(COMPASS_FILE)
    compass_meta = None if session is None else {**session, "reference": meta["reference"]}
    heading = _heading(mag, acc, meta["field"]["declination_deg"], data_dir, methods, compass_meta)
    return DemoResult(mag, acc, heading, meta, methods, time.perf_counter() - t0)


# --- tables ---------------------------------------------------------------------------

_ROWS = (
    ("alpha_yx_deg", "alpha_yx [deg]", "{:.4f}"),
    ("alpha_zx_deg", "alpha_zx [deg]", "{:.4f}"),
    ("alpha_zy_deg", "alpha_zy [deg]", "{:.4f}"),
    ("sf_x", "SF_x [-]", "{:.4f}"),
    ("sf_y", "SF_y [-]", "{:.4f}"),
    ("sf_z", "SF_z [-]", "{:.4f}"),
    ("b_x", "b_x", "{:.2f}"),
    ("b_y", "b_y", "{:.2f}"),
    ("b_z", "b_z", "{:.2f}"),
)


def table1(result: DemoResult) -> str:
    """Table I: estimated sensor error models and norm RMSE before/after, beside the paper.
    The `CRB sd` column is the Cramér–Rao sd of the last method's estimate (noise from its
    residuals): how far from the paper's (true) values an estimate can be expected to land."""
    from ..core import model

    methods = result.methods
    labels = [lab for _, lab in methods] + ["CRB sd", "paper"]
    w = 10
    block = w * len(labels)
    head1 = f"{'':<16}" + "".join(f"{_NAMES[s] + ' [' + _UNITS[s] + ']':^{block}}  " for s in ("mag", "acc"))
    head2 = f"{'parameter':<16}" + ("".join(f"{x:>{w}}" for x in labels) + "  ") * 2
    lines = [
        "Table I: sensor error models estimated from the bundled sessions, beside the paper's",
        "(the paper's values are also the simulator's truth)",
        head1.rstrip(), head2.rstrip(), "-" * len(head2.rstrip()),
    ]
    est = {s: {m: model.to_dict(c.params) for m, c in getattr(result, s).calibrations.items()} for s in ("mag", "acc")}
    last = methods[-1][0]
    for key, label, fmt in _ROWS:
        row = f"{label:<16}"
        for s in ("mag", "acc"):
            crb = getattr(result, s).calibrations[last].crb_sd.get(key)
            vals = [fmt.format(est[s][m][key]) for m, _ in methods]
            vals += ["-" if crb is None else fmt.format(crb), fmt.format(_table1_truth(s)[key])]
            row += "".join(f"{v:>{w}}" for v in vals) + "  "
        lines.append(row.rstrip())
    for i, label in enumerate(("RMSE before", "RMSE after")):
        row = f"{label:<16}"
        for s in ("mag", "acc"):
            sr = getattr(result, s)
            vals = [(sr.calibrations[m].rmse_before, sr.calibrations[m].rmse_after)[i] for m, _ in methods]
            row += "".join(f"{v:>{w}.2f}" for v in vals) + f"{'':>{w}}{PAPER_RMSE[s][i]:>{w}.1f}" + "  "
        lines.append(row.rstrip())
    lines.append(f"MAG: {len(result.mag.positions)} positions, |F| = {result.mag.reference:g} mG; "
                 f"ACC: {len(result.acc.positions)} positions, |g| = {result.acc.reference:g} mg; "
                 "RMSE = sqrt(mean((|y_hat| - |y|)^2))")
    lines.append(f"CRB sd: Cramer-Rao sd of {dict(methods)[last]} from the residual noise; unmodelled errors are not in it "
                 "(a nonlinearity c pulls the SF about c low)")
    for s in ("mag", "acc"):
        sr = getattr(result, s)
        bad = [lab for m, lab in methods if not sr.calibrations[m].converged]
        if bad:
            lines.append(f"{_NAMES[s]}: {', '.join(bad)} did not converge")
    return "\n".join(lines)


def table2(result: DemoResult) -> str:
    """Table II: heading RMSE at the four tilts, without and with calibration, beside the paper."""
    h = result.heading
    methods = result.methods
    labels = [f"with {lab}" for _, lab in methods] + (["with compass"] if h.compass else [])
    head = (f"{'pitch':>6}{'roll':>6}{'without':>10}" + "".join(f"{x:>16}" for x in labels)
            + f"  |{'paper without':>15}{'paper with':>12}")
    n = {t: int(sum(1 for p, r in zip(np.round(h.pitch_deg), np.round(h.roll_deg)) if (p, r) == t)) for t in h.tilts}
    lines = [
        "Table II: heading RMSE [deg] over the azimuths of each tilt (22.5 deg steps), without and",
        f"with the ACC and MAG calibrations (declination {h.declination_deg:g} deg E added; truth: the simulated attitude)",
        head, "-" * len(head),
    ]
    for t in h.tilts:
        paper = PAPER_TABLE2.get(t)
        row = f"{t[0]:>6g}{t[1]:>6g}{h.rmse_before[t]:>10.3f}" + "".join(
            f"{h.rmse_after[m][t]:>16.3f}" for m, _ in methods)
        row += f"{h.compass.rmse[t]:>16.3f}" if h.compass else ""
        row += f"  |{paper[0]:>15.3f}{paper[1]:>12.3f}" if paper else "  |"
        lines.append(row + ("" if n[t] == 16 else f"   ({n[t]} azimuths)"))
    if h.compass:
        c = h.compass
        vec = lambda v: "[" + ", ".join(f"{x:+.3f}" for x in v) + "]"
        lines += [
            f"with compass: both sensors and the rotation between their triads fitted as one compass on the paired",
            f"session ({c.n_positions} positions, {pathlib.Path(c.path).name}{'' if c.converged else '; NOT CONVERGED'}): "
            f"mag-to-acc rotation {vec(c.mag_to_acc_deg)} deg",
            f"(sd {vec(c.mag_to_acc_sd_deg)}; truth {vec(c.mag_to_acc_truth_deg)}); predicted heading sd",
            f"{c.heading_sd_rms:.3f} deg rms over attitudes (the calibration's share; the sweep's own position errors come",
            "on top). A 0.2 deg rotation is about what 52 such positions resolve; docs/compass.md shows larger ones.",
        ]
    return "\n".join(lines)


# --- figures --------------------------------------------------------------------------

def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise InputError("figures need matplotlib, which is not installed: pip install 'jaxcal[plot]' "
                         "(or run jaxcal demo --no-plots)") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _norm_figure(plt, s: SensorResult, methods, number: int, path):
    fig, ax = plt.subplots(figsize=(7.5, 4.2), constrained_layout=True)
    k = np.arange(1, len(s.positions) + 1)
    sym = "|F|" if s.sensor == "mag" else "|g|"
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.plot(k, s.norm_before, "o-", color="tab:red", ms=5, lw=1,
            label=f"before calibration (RMSE {_rms(s.norm_before):.2f} {s.units})")
    for (m, lab), style in zip(methods, (("s-", "tab:blue"), ("x--", "tab:green"), ("^:", "tab:purple"))):
        ax.plot(k, s.norm_after[m], style[0], color=style[1], ms=5, lw=1,
                label=f"after calibration, {lab} (RMSE {_rms(s.norm_after[m]):.2f} {s.units})")
    ax.set_xlabel("position number")
    ax.set_ylabel(rf"$|\hat{{y}}| - {sym}$  [{s.units}]")
    ax.set_xticks(k if len(k) <= 21 else k[::3])
    what = "magnetic field" if s.sensor == "mag" else "specific force"
    ax.set_title(f"Fig. {number}: deviation of the measured {what} magnitude, "
                 f"{_NAMES[s.sensor]} of ADIS16405, {len(k)} positions\n"
                 f"({sym} = {s.reference:g} {s.units}; bundled simulated session)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _heading_figure(plt, result: DemoResult, path):
    h = result.heading
    m0, lab0 = result.methods[0]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True, constrained_layout=True)
    for ax, err, title in ((axes[0], h.error_before, "without calibration"),
                           (axes[1], h.error_after[m0], f"with ACC and MAG calibration ({lab0})")):
        for t, marker in zip(h.tilts, "osD^v<>"):
            g = (np.round(h.pitch_deg) == t[0]) & (np.round(h.roll_deg) == t[1])
            order = np.argsort(h.yaw_deg[g])
            ax.plot(h.yaw_deg[g][order], err[g][order], marker + "-", ms=4, lw=1,
                    label=f"pitch {t[0]:g}, roll {t[1]:g} deg (RMSE {_rms(err[g]):.2f} deg)")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.set_xlabel("true azimuth (heading) [deg]")
        ax.set_xticks(np.arange(0, 361, 45))
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7.5, loc="best")
    axes[0].set_ylabel(r"heading error $\hat{\psi} - \psi$  [deg]")
    fig.suptitle("Heading error against azimuth, ADIS16405 (bundled simulated sweep)", fontsize=11)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def figures(result: DemoResult, out_dir) -> list[pathlib.Path]:
    """Write the paper's Fig. 4 (MAG) and Fig. 5 (ACC) — |ŷ| − |y| per position before and
    after calibration — and the heading error against azimuth, as PNG files in `out_dir`
    (created if needed). Needs matplotlib (the `plot` extra)."""
    plt = _pyplot()
    out = pathlib.Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the figure directory {out}: {e.strerror}") from None
    paths = [out / name for name in FIGURES]
    _norm_figure(plt, result.mag, result.methods, 4, paths[0])
    _norm_figure(plt, result.acc, result.methods, 5, paths[1])
    _heading_figure(plt, result, paths[2])
    return paths


def matplotlib_available() -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec("matplotlib") is not None
    except ValueError:  # sys.modules["matplotlib"] is None: blocked
        return False


def report(result: DemoResult) -> str:
    """The demo's text: a header, Table I and Table II."""
    meta = result.meta
    un = meta.get("unmodelled", {})
    lines = [
        "jaxcal demo: Sipos, Rohac & Novacek (2012), Acta Phys. Pol. A 121(4), reproduced on simulated",
        f"ADIS16405 sessions (preset {meta.get('preset')}, {meta.get('samples_per_position')} samples per position;",
        f"unmodelled: nonlinearity {un.get('nonlinearity')}, mag-acc triad rotation {un.get('triad_rotation_deg')} deg, "
        f"per-position error {un.get('noise_sd_per_position', {}).get('acc', float('nan')):.3g} mg / "
        f"{un.get('noise_sd_per_position', {}).get('mag', float('nan')):.3g} mG; see data/README.md)",
        "",
        table1(result),
        "",
        table2(result),
    ]
    return "\n".join(lines)


__all__ = ["DATA_FILES", "FIGURES", "PAPER_RMSE", "PAPER_TABLE2", "DemoResult", "HeadingResult", "SensorResult",
           "data_file", "figures", "load_meta", "reproduce", "report", "table1", "table2"]
