"""Continuous recordings with realistic motion and settling, for testing `jaxcal segment`.

`jaxcal.sim.session.make_session` holds each attitude perfectly still from the first sample
after a move. A unit put down by hand, or turned on a rig, does not: it arrives with some
speed, bounces and rocks about its support, and the rocking dies away. `recording` adds
that, sample by sample:

- **moves** between positions: a smooth rotation (rate rising and falling as 1 − cos) of
  `move` s about the axis that joins the two attitudes;
- **settling** after each move: a damped rocking θ(t) = θ₀ · e^(−t/τ) · sin(2π f t) about
  the move's axis (an overshoot at the stop), θ₀ = `settle_deg` times a random factor in
  [0.5, 1.5] per position;
- a **lever arm**: the sensor sits `lever_m` (body frame, metres) from the point the unit
  turns about, so every rotation also accelerates it (ω̇ × r + ω × (ω × r)), which the
  accelerometer sees in its norm — the part that biases a calibration;
- per-sample white noise on every axis, gyro bias, the nine-parameter SEM of each sensor
  (`model.invert`, as the simulator does).

`settled` marks the samples of each position after the rocking has decayed below 1 % of its
start (t > τ · ln 100), `position` every sample of a hold (settling included), −1 during a
move. `write_recording` writes the record CSV (`t`, `seq`, and the chosen sensors' columns),
in physical units or scaled and rounded to counts.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..core import model
from .session import _exp_so3, _log_so3
from .simulator import GRAVITY_MG, Field, protocol_rotations, random_unit, table1_params

_G = 9.80665  # m/s² per g


@dataclasses.dataclass(frozen=True)
class Recording:
    """A simulated continuous recording: (n,) or (n, 3) arrays, physical units (°/s, mg, mG)."""

    t: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    temp_c: np.ndarray
    position: np.ndarray  # position index of each hold sample (settling included), −1 moving
    settled: np.ndarray  # True where the rocking after the move has decayed
    truth: dict  # sensor → model.Params
    reference: dict  # sensor → |y| (1000 mg, field mG)
    rate: float
    noise_sd: dict  # per-axis noise sd of each sensor

    def __len__(self):
        return len(self.t)


def recording(*, positions: int = 24, protocol: str = "random", rate: float = 100.0, hold: float = 3.0,
              move: float = 1.0, settle_deg: float = 2.0, settle_tau: float = 0.4, settle_hz: float = 3.0,
              lever_m=(0.03, -0.05, 0.08), noise_sd: dict | None = None, gyro_bias_sd: float = 0.5,
              preset: str = "adis16405-random", field: Field | None = None, seed: int = 0) -> Recording:
    """A recording of `positions` attitudes (`protocol` 'random' or 'paper'), each held
    `hold` s (settling included) and joined by moves of `move` s, at `rate` samples/s.
    `noise_sd`: per-axis sd per sample of 'gyro' (°/s), 'acc' (mg), 'mag' (mG); the default
    (0.15 °/s, 1 mg, 0.6 mG) is a filtered 100 Hz output. `settle_deg` = 0 and
    `lever_m` = 0 give a recording without settling."""
    if positions < 1 or hold <= 0 or move <= 0 or rate <= 0:
        raise ValueError("positions >= 1 and positive hold, move and rate are needed")
    rng = np.random.default_rng(seed)
    noise = {"gyro": 0.15, "acc": 1.0, "mag": 0.6, **(noise_sd or {})}
    field = field or Field()
    truth = {s: random_unit(s, rng) if preset == "adis16405-random" else table1_params(s) for s in ("acc", "mag")}
    C = protocol_rotations(protocol, "acc", None if protocol == "paper" and positions == 36 else positions, rng)
    n_hold, n_move = max(1, round(hold * rate)), max(2, round(move * rate))
    dt = 1.0 / rate
    att, rates, pos, settled = [], [], [], []
    t_hold = np.arange(n_hold) * dt
    decay = np.exp(-t_hold / settle_tau)
    for k in range(len(C)):
        if k:
            phi = _log_so3(C[k - 1].T @ C[k])
            tau = np.arange(1, n_move + 1) / (n_move + 1)
            s = (1 - np.cos(np.pi * tau)) / 2
            ds = np.pi / 2 * np.sin(np.pi * tau) / ((n_move + 1) * dt)
            att += [C[k - 1] @ _exp_so3(si * phi) for si in s]
            rates.append(phi[None, :] * ds[:, None])
            pos.append(np.full(n_move, -1))
            settled.append(np.zeros(n_move, bool))
            axis = phi / max(np.linalg.norm(phi), 1e-12)
        else:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
        amp = math.radians(settle_deg) * rng.uniform(0.5, 1.5) * (k > 0)
        w = 2 * math.pi * settle_hz
        theta = amp * decay * np.sin(w * t_hold)
        dtheta = amp * decay * (w * np.cos(w * t_hold) - np.sin(w * t_hold) / settle_tau)
        att += [C[k] @ _exp_so3(th * axis) for th in theta]
        rates.append(dtheta[:, None] * axis[None, :])
        pos.append(np.full(n_hold, k))
        settled.append(t_hold > settle_tau * math.log(100.0) if amp else np.ones(n_hold, bool))
    R = np.array(att)  # body → navigation, per sample
    omega = np.concatenate(rates)  # rad/s, body frame
    n = len(R)
    r = np.asarray(lever_m, dtype=float)
    domega = np.gradient(omega, dt, axis=0)
    lin = np.cross(domega, r) + np.cross(omega, np.cross(omega, r))  # m/s², body frame
    true = {
        "acc": np.einsum("nji,j->ni", R, [0.0, 0.0, -GRAVITY_MG]) + lin / _G * 1000.0,
        "mag": np.einsum("nji,j->ni", R, field.ned()),
    }
    out = {s: np.asarray(model.invert(truth[s], true[s])) + rng.normal(scale=noise[s], size=(n, 3))
           for s in ("acc", "mag")}
    gyro = np.degrees(omega) + rng.normal(scale=gyro_bias_sd, size=3) + rng.normal(scale=noise["gyro"], size=(n, 3))
    return Recording(t=np.arange(n) * dt, gyro=gyro, acc=out["acc"], mag=out["mag"],
                     temp_c=25.0 + rng.normal(scale=0.05, size=n), position=np.concatenate(pos),
                     settled=np.concatenate(settled), truth=truth,
                     reference={"acc": GRAVITY_MG, "mag": field.magnitude}, rate=rate, noise_sd=noise)


def write_recording(path, rec: Recording, sensors=("gyro", "acc", "mag"), *, counts: dict | None = None) -> None:
    """Write `rec` as a record CSV with `t`, `seq`, the columns of `sensors` and `temp_c`.
    `counts` = {sensor: units per count} writes that sensor in rounded counts instead."""
    from ..files.io import write_csv

    cols = {"t": rec.t, "seq": np.arange(len(rec))}
    for s in sensors:
        v = getattr(rec, s)
        if counts and s in counts:
            v = np.rint(v / counts[s])
        for j, a in enumerate("xyz"):
            cols[f"{s}_{a}"] = v[:, j]
    cols["temp_c"] = rec.temp_c
    write_csv(path, cols)
