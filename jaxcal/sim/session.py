"""What an emulated ADIS16405 measures, sample by sample: a calibration session from the
simulator (`make_session`), for `jaxcal.sim.emulator`.

The attitudes of a calibration protocol are held still for `hold` samples each and joined
by smooth rotations of `move` samples; the simulator (`jaxcal.sim.simulator.simulate`)
turns them into raw accelerometer and magnetometer readings through the inverse SEM with
per-sample noise; gyro rates come from the motion plus bias and noise. `Session.words`
quantises them to the device's words (`adis16405.encode_burst`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..device import adis16405 as adis

@dataclasses.dataclass(frozen=True)
class Session:
    """Physical readings of one emulated session, (n,) or (n, 3): `gyro` °/s, `acc` mg,
    `mag` mG (raw, i.e. before the SEM correction), `supply_v`, `temp_c`, `aux_v`;
    `position` (n,) is the position index of each still sample, −1 while moving; `truth`
    holds each sensor's `model.Params`, `reference` the magnitudes (1000 mg, field in mG)."""

    gyro: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    supply_v: np.ndarray
    temp_c: np.ndarray
    aux_v: np.ndarray
    position: np.ndarray
    truth: dict
    reference: dict
    rate: float

    def __len__(self):
        return len(self.position)

    def words(self, gyro_range: int = 300) -> np.ndarray:
        """The device words (n, 12), ND set on every word, EA clear."""
        cache = self.__dict__.setdefault("_words", {})
        if gyro_range not in cache:
            cache[gyro_range] = adis.encode_burst(supply_v=self.supply_v, gyro=self.gyro, acc=self.acc, mag=self.mag,
                                                  temp_c=self.temp_c, aux_v=self.aux_v, gyro_range=gyro_range)
        return cache[gyro_range]


def _hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _exp_so3(phi):
    a = np.linalg.norm(phi)
    if a < 1e-12:
        return np.eye(3)
    K = _hat(phi / a)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _log_so3(R):
    """Rotation vector of R (robust near 0 and π)."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    a = math.acos(c)
    if a < 1e-9:
        return np.zeros(3)
    if math.pi - a < 1e-6:
        # near π the skew part vanishes: take the axis from the symmetric part (either sign is π)
        B = (R + np.eye(3)) / 2
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
        return a * axis / np.linalg.norm(axis)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return a * w / (2 * math.sin(a))


def make_session(*, protocol="paper-acc", preset: str = "adis16405-table1", hold: int = 250, move: int = 100,
                 seed: int = 0, start_position: int = 0, rate: float = adis.FULL_RATE_HZ,
                 gyro_bias_sd: float = 1.0, gyro_noise_sd: float = 0.9, noise_sd: dict | None = None,
                 supply_v: float = 5.0, temp_c: float = 25.0, aux_v: float = 0.0) -> Session:
    """A session fed by the simulator.

    **Arguments:**
    - `protocol`: 'paper-acc' (36 positions), 'paper-mag' (21), or a number N (random
      attitudes), as `jaxcal capture --protocol`.
    - `preset`: the simulator's unit ('adis16405-table1' or 'adis16405-random' drawn with `seed`).
    - `hold`, `move`: samples still at each position, samples of each rotation between them.
    - `start_position`: leave out the positions before it (a resumed session).
    - `rate`: samples/s (sets the timestamps and the gyro rates of the motion).
    - `noise_sd`: per-sample acc/mag noise sd (the simulator's data-sheet figures by default).
    """
    from ..device.positions import parse_protocol
    from .simulator import protocol_rotations, simulate

    sim_protocol, sensors, count = parse_protocol(protocol)
    if hold < 1 or move < 2:
        raise ValueError(f"hold must be >= 1 and move >= 2 samples, got {hold} and {move}")
    rng = np.random.default_rng(seed)
    # parse_protocol names the sensors whose coverage counts: ('mag',) for the 21-position set.
    C = protocol_rotations(sim_protocol, "mag" if sensors == ("mag",) else "acc",
                           None if sim_protocol == "paper" else count, rng)
    if not 0 <= start_position < len(C):
        raise ValueError(f"start_position must be in 0..{len(C) - 1}, got {start_position}")
    kw = dict(preset=preset, sensor="both", per_sample=True, noise_sd=noise_sd)
    still = simulate(rotations=C[start_position:], samples=hold, seed=seed, **kw)
    truth = still.truth
    # the rotations between positions: C(τ) = C_k · exp(s(τ) φ), s = (1 − cos πτ)/2
    tau = np.arange(1, move + 1) / (move + 1)
    s, ds = (1 - np.cos(np.pi * tau)) / 2, np.pi / 2 * np.sin(np.pi * tau) * rate / (move + 1)
    moves, rates = [], []
    for k in range(start_position, len(C) - 1):
        phi = _log_so3(C[k].T @ C[k + 1])
        moves += [C[k] @ _exp_so3(si * phi) for si in s]
        rates.append(np.degrees(phi)[None, :] * ds[:, None])  # body rate, °/s
    n_pos = len(C) - start_position
    pieces_acc, pieces_mag, pieces_gyro, position = [], [], [], []
    if moves:
        moving = simulate(rotations=np.array(moves), samples=1, seed=seed + 1, params=truth, **kw)
    bias = rng.normal(scale=gyro_bias_sd, size=3)
    for j in range(n_pos):
        sl = slice(j * hold, (j + 1) * hold)
        pieces_acc.append(still.acc[sl])
        pieces_mag.append(still.mag[sl])
        pieces_gyro.append(np.zeros((hold, 3)))
        position.append(np.full(hold, start_position + j))
        if j < n_pos - 1:
            ml = slice(j * move, (j + 1) * move)
            pieces_acc.append(moving.acc[ml])
            pieces_mag.append(moving.mag[ml])
            pieces_gyro.append(rates[j])
            position.append(np.full(move, -1))
    gyro = np.concatenate(pieces_gyro)
    n = len(gyro)
    gyro = gyro + bias + rng.normal(scale=gyro_noise_sd, size=(n, 3))
    return Session(
        gyro=gyro, acc=np.concatenate(pieces_acc), mag=np.concatenate(pieces_mag),
        supply_v=supply_v + rng.normal(scale=2e-3, size=n), temp_c=temp_c + rng.normal(scale=0.1, size=n),
        aux_v=np.full(n, aux_v), position=np.concatenate(position), truth=truth,
        reference=dict(still.reference), rate=rate,
    )
