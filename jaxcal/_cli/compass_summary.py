"""The printed summary of `jaxcal compass` (host side, numbers only)."""


def _pm(x, sd, unit="", fmt="{:.4g}"):
    s = fmt.format(x)
    return s + (f" +- {sd:.2g}" if sd is not None else "") + (f" {unit}" if unit else "")


def print_summary(fit, path):
    import math

    import numpy as np

    from ..core import model

    c, sd = fit.compass, fit.sd()
    lay = fit.layout
    runs = f", {lay.n_runs} pointer run(s)" if lay.n_runs else ""
    print(f"{path}: {fit.n_positions} paired positions{runs}; strategy {fit.strategy}, solver {fit.method}: "
          + ("converged" if fit.converged else "NOT CONVERGED") + f" ({fit.steps} steps)")
    m = fit.mounting
    print(f"  mounting: magnetometer axes {m['mag_axes']} (acc {m['acc_axes']}; mag->acc {m['mag_to_acc_axes']}"
          + (", detected" if m["detected"] else "") + f"; dip spread before alignment {m['dip_spread_deg']:.3g} deg)")
    for s, p, ref in (("acc", c.acc, float(c.gravity)), ("mag", c.mag, float(c.field))):
        d = model.to_dict(p)
        txt = "  ".join(f"{k}={d[k]:.5g}" for k in model.PARAM_KEYS)
        print(f"  {s} SEM (reference {ref:.6g}): {txt}")
    rot = np.degrees(np.asarray(c.mag_rotation))
    print("  mag->acc rotation [deg]: " + ", ".join(_pm(v, sd.get(f"mag_to_acc.r{a}")) for v, a in zip(rot, "xyz")))
    if lay.fit_body:
        b = np.degrees(np.asarray(c.body_rotation))
        print("  body alignment [deg]: about y " + _pm(b[1], sd.get("body.ry")) + ", about z " + _pm(b[2], sd.get("body.rz"))
              + " (about the forward axis: not observable, 0)")
    if lay.fit_offset:
        print("  heading offset [deg]: " + _pm(math.degrees(float(c.heading_offset)), sd.get("heading_offset")))
    print("  dip [deg]: " + _pm(math.degrees(float(c.dip)), sd.get("dip")) + f" ({fit.dip_mode}); field {float(c.field):.6g} ({fit.field_source})")
    r = fit.residual_rms
    parts = [f"acc norm {r['acc_norm']:.3g}", f"mag norm {r['mag_norm']:.3g}", f"dip {r['dip_deg']:.3g} deg"]
    if r["pointing_deg"] is not None:
        parts.append(f"pointing {r['pointing_deg']:.3g} deg")
    if r["azimuth_deg"] is not None:
        parts.append(f"azimuth {r['azimuth_deg']:.3g} deg")
    print("  residual rms: " + ", ".join(parts) + f"; chi2/dof {fit.chi2_dof:.3g}")
    print(f"  noise sd: acc {fit.noise_sd['acc']:.3g}, mag {fit.noise_sd['mag']:.3g}")
    print(f"  predicted heading sd (calibration): rms {fit.heading_sd_rms:.3g} deg, max {fit.heading_sd_max:.3g} deg, "
          f"95% bound {1.96 * fit.heading_sd_max:.3g} deg (headings every 22.5 deg, pitch/roll -20/0/20 deg)")
    if not lay.fit_body:
        print("  note: no body alignment fitted (no pointer runs or azimuths): headings are of the accelerometer's "
              "x axis, and the sd leaves out how the body sits on it")
    if fit.disturbed_positions:
        print(f"  disturbed positions: {', '.join(str(i) for i in fit.disturbed_positions)}")
