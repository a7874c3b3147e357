"""Simulated accelerometer and magnetometer sessions, seeded and reproducible.

Attitudes (yaw, pitch, roll, ZYX, degrees) → true specific force and Earth field in the body
frame → raw readings through the *inverse* SEM (`model.invert`) → per-sample Gaussian noise
→ the mean of K samples per position (the paper uses K = 100). Optional unmodelled errors:
a per-axis quadratic nonlinearity and a small rotation of the magnetometer triad against the
accelerometer triad (neither is in the nine-parameter model).

Frames: navigation frame north-east-down; body frame x forward, y right, z down (see
`jaxcal.apps.heading`). The sensor frame is the body frame unless an axis mapping is given.
Units: accelerometer mg (1 g = 1000 mg), magnetometer mG.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..core import model
from ..apps.heading import parse_axes

PROTOCOLS = ("paper", "random", "heading-sweep", "pointer-runs", "azimuth-sweep", "compass")
PRESETS = ("adis16405-table1", "adis16405-random")
SENSORS = ("acc", "mag", "both")
UNITS = {"acc": "mg", "mag": "mG"}

# The paper's Table I (angles in degrees, biases in mg / mG).
TABLE1 = {
    "mag": {"alpha_yx_deg": 0.1355, "alpha_zx_deg": -0.6628, "alpha_zy_deg": -0.0818,
            "sf_x": 1.0049, "sf_y": 1.0050, "sf_z": 1.0004, "b_x": -0.71, "b_y": -0.83, "b_z": 0.23},
    "acc": {"alpha_yx_deg": -0.0230, "alpha_zx_deg": 0.0351, "alpha_zy_deg": -0.1639,
            "sf_x": 0.9996, "sf_y": 1.0019, "sf_z": 0.9983, "b_x": -13.54, "b_y": -6.71, "b_z": -4.02},
}

#: ADIS16405 data-sheet figures (Table 1, typical): output noise per sample (no filtering),
#: non-orthogonality, sensitivity range against nominal, initial bias 1σ.
DATASHEET = {
    "acc": {"noise_sd": 9.0, "nonorth_deg": 0.2, "sens": (3.285, 3.33, 3.38), "bias_sd": 50.0},
    "mag": {"noise_sd": 1.25, "nonorth_deg": 0.25, "sens": (0.49, 0.5, 0.51), "bias_sd": 4.0},
}

GRAVITY_MG = 1000.0


@dataclasses.dataclass(frozen=True)
class Field:
    """The Earth's field at the site: magnitude (mG), inclination (deg, positive down) and
    declination (deg, positive east)."""

    magnitude: float = 481.25
    inclination_deg: float = 66.0
    declination_deg: float = 3.0

    def ned(self) -> np.ndarray:
        i, d = math.radians(self.inclination_deg), math.radians(self.declination_deg)
        return self.magnitude * np.array([math.cos(i) * math.cos(d), math.cos(i) * math.sin(d), math.sin(i)])


@dataclasses.dataclass(frozen=True)
class Simulation:
    """One simulated session. `acc`/`mag` are (m, 3) position means, or (m·K, 3) samples
    with `position` giving each row's position when `per_sample=True`; `None` for a sensor
    not simulated. `truth` holds each sensor's `model.Params`."""

    acc: np.ndarray | None
    mag: np.ndarray | None
    position: np.ndarray
    yaw_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    truth: dict
    reference: dict
    noise_sd: dict
    field: Field
    samples: int
    seed: int
    #: The magnetometer triad's rotation R (true mag = R · v before the axis mapping) and
    #: the body misalignment R_b (v_body = R_b · v_sensor assembly); identity when not asked.
    triad_rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    body_rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    #: Per position: pointer-run label (−1: not in a run) and known azimuth (deg, NaN: none).
    run: np.ndarray | None = None
    azimuth_deg: np.ndarray | None = None

    def columns(self) -> dict[str, np.ndarray]:
        """The CSV columns: `position`, the sensor columns, `run` and `azimuth_deg` where the
        protocol has them, and the true attitude."""
        cols = {"position": self.position}
        for s in ("acc", "mag"):
            v = getattr(self, s)
            if v is not None:
                for k, axis in enumerate("xyz"):
                    cols[f"{s}_{axis}"] = v[:, k]
        rows = self.position
        if self.run is not None:
            cols["run"] = self.run[rows]
        if self.azimuth_deg is not None:
            cols["azimuth_deg"] = self.azimuth_deg[rows]
        cols["yaw_deg"] = self.yaw_deg[rows]
        cols["pitch_deg"] = self.pitch_deg[rows]
        cols["roll_deg"] = self.roll_deg[rows]
        return cols


# --- attitudes -------------------------------------------------------------------------

def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rotation(yaw_deg, pitch_deg, roll_deg):
    """Body-to-navigation rotation C = Rz(yaw) · Ry(pitch) · Rx(roll), vectorised: (..., 3, 3).
    numpy in, numpy out; JAX arrays (or tracers) in, JAX out — so attitudes can be optimised
    with `jax.grad` (see `examples/differentiable.py`)."""
    xp = jnp if any(isinstance(a, jax.Array) for a in (yaw_deg, pitch_deg, roll_deg)) else np
    y, p, r = xp.broadcast_arrays(*(xp.radians(xp.asarray(a, dtype=float)) for a in (yaw_deg, pitch_deg, roll_deg)))
    cy, sy, cp, sp, cr, sr = xp.cos(y), xp.sin(y), xp.cos(p), xp.sin(p), xp.cos(r), xp.sin(r)
    return xp.stack([
        xp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
        xp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
        xp.stack([-sp, cp * sr, cp * cr], axis=-1),
    ], axis=-2)


def euler(C: np.ndarray):
    """Yaw in [0, 360), pitch and roll (degrees) of body-to-navigation rotations (..., 3, 3)."""
    pitch = np.degrees(np.arcsin(np.clip(-C[..., 2, 0], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(C[..., 2, 1], C[..., 2, 2]))
    yaw = np.mod(np.degrees(np.arctan2(C[..., 1, 0], C[..., 0, 0])), 360.0)
    yaw = np.where(yaw >= 360.0, 0.0, yaw)  # np.mod(-1e-15, 360.0) rounds to 360.0
    return yaw, pitch, roll


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _axis_angle(k, angle):
    """Rodrigues: rotation by `angle` (radians) about unit vector `k`."""
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _small_rotation(rng, sd_deg):
    """A random rotation whose rotation vector is N(0, sd) per component."""
    v = rng.normal(scale=math.radians(sd_deg), size=3)
    a = np.linalg.norm(v)
    return np.eye(3) if a == 0 else _axis_angle(v / a, a)


def paper_rotations(per_axis: int, rng, jitter_deg: float = 2.0) -> np.ndarray:
    """The paper's protocol: `per_axis` positions rotated in equal steps about each body
    axis in turn (3 × 12 = 36 for the accelerometer, 3 × 7 = 21 for the magnetometer), that
    axis held horizontal and pointing east (perpendicular to both gravity and the field), with
    a small random placement error (`jitter_deg` sd) as on a hand-turned fixture."""
    # Q puts body x, y or z along east; the rotation about that axis then sweeps both
    # gravity and the field around a full circle in the body frame.
    bases = [(_rz(math.pi / 2), _rx), (np.eye(3), _ry), (_rx(-math.pi / 2), _rz)]
    out = []
    for Q, about in bases:
        for k in range(per_axis):
            out.append(Q @ about(2 * math.pi * k / per_axis) @ _small_rotation(rng, jitter_deg))
    return np.array(out)


def pointer_runs(rng, runs: int = 2, per_run: int = 8, max_pitch_deg: float = 30.0):
    """Pointer runs: per run the forward (body x) axis held at one random azimuth and
    elevation while the body rolls about it in `per_run` equal steps. Returns rotations
    (runs·per_run, 3, 3) and run labels."""
    yaw = rng.uniform(0.0, 360.0, runs)
    pitch = rng.uniform(-max_pitch_deg, max_pitch_deg, runs)
    phase = rng.uniform(0.0, 360.0, runs)
    att = np.array([(yaw[k], pitch[k], phase[k] + 360.0 * i / per_run) for k in range(runs) for i in range(per_run)])
    return rotation(att[:, 0], att[:, 1], att[:, 2]), np.repeat(np.arange(runs), per_run)


def _sweep_attitudes():
    tilts = [(0.0, 0.0), (0.0, 20.0), (20.0, 0.0), (20.0, 20.0)]
    yaw = np.arange(16) * 22.5
    return np.array([(y, p, r) for p, r in tilts for y in yaw])


def compass_rotations(protocol: str, positions: int | None, rng, runs: int = 2, per_run: int = 8):
    """(rotations, run labels or None, azimuths or None) of the compass protocols:
    `pointer-runs` (`runs` runs of `per_run`), `azimuth-sweep` (random positions, then the
    heading-sweep attitudes with their azimuths known) and `compass` (random positions,
    then the pointer runs)."""
    free = _random_rotations(rng, 36 if positions is None else positions)
    if protocol == "pointer-runs":
        return (*pointer_runs(rng, runs, per_run), None)
    if protocol == "compass":
        C, lab = pointer_runs(rng, runs, per_run)
        return np.concatenate([free, C]), np.concatenate([np.full(len(free), -1), lab]), None
    att = _sweep_attitudes()
    C = rotation(att[:, 0], att[:, 1], att[:, 2])
    az = np.concatenate([np.full(len(free), np.nan), att[:, 0]])
    return np.concatenate([free, C]), None, az


def protocol_rotations(protocol: str, sensor: str, positions: int | None, rng) -> np.ndarray:
    """Body-to-navigation rotations (m, 3, 3) of a protocol."""
    # `positions or default` would turn 0 into the default and a negative count into an
    # empty session (a traceback later): reject them here.
    if protocol == "paper":
        if positions is not None and positions < 3:
            raise ValueError(f"the paper protocol needs at least 3 positions (one per axis), got {positions}")
        if positions is not None and positions % 3:
            raise ValueError(f"the paper protocol needs a multiple of 3 positions (3 axes), got {positions}")
        per_axis = positions // 3 if positions is not None else (7 if sensor == "mag" else 12)
        return paper_rotations(per_axis, rng)
    if protocol == "random":
        if positions is not None and positions < 1:
            raise ValueError(f"the random protocol needs at least 1 position, got {positions}")
        return _random_rotations(rng, 36 if positions is None else positions)
    if protocol == "heading-sweep":
        if positions is not None:
            raise ValueError("heading-sweep has a fixed set of 64 positions; do not pass --positions")
        att = _sweep_attitudes()
        return rotation(att[:, 0], att[:, 1], att[:, 2])
    raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")


# --- units -----------------------------------------------------------------------------

def random_unit(sensor: str, rng) -> model.Params:
    """A unit drawn from data-sheet tolerances: angles N(0, non-orthogonality), scale factors
    actual sensitivity / nominal with the sensitivity uniform over the data sheet's range,
    biases N(0, 1σ).

    The raw reading is counts × nominal sensitivity and the true value counts × actual
    sensitivity, so the SEM's SF (true = SF · raw) is actual / nominal."""
    ds = DATASHEET[sensor]
    lo, nom, hi = ds["sens"]
    angles = np.radians(rng.normal(scale=ds["nonorth_deg"], size=3))
    sf = rng.uniform(lo, hi, size=3) / nom
    bias = rng.normal(scale=ds["bias_sd"], size=3)
    return model.Params(angles[0], angles[1], angles[2], sf, bias)


def table1_params(sensor: str) -> model.Params:
    """The paper's Table I SEM of the ADIS16405 `sensor` ('acc' or 'mag')."""
    return model.from_dict(TABLE1[sensor])


def simulate(
    *,
    preset: str = "adis16405-table1",
    sensor: str = "mag",
    protocol: str = "paper",
    positions: int | None = None,
    seed: int = 0,
    samples: int = 100,
    per_sample: bool = False,
    noise_sd: dict | None = None,
    field: Field | None = None,
    nonlinearity: float = 0.0,
    triad_rotation_deg: float = 0.0,
    axes: str = "+X+Y+Z",
    params: dict | None = None,
    rotations: np.ndarray | None = None,
    mag_axes: str | None = None,
    body_rotation_deg=0.0,
    triad_rotation_vector_deg=None,
    runs: int = 2,
    per_run: int = 8,
) -> Simulation:
    """Simulate one session.

    **Arguments:**
    - `preset`: `adis16405-table1` (Table I parameters) or `adis16405-random` (a unit drawn
      from data-sheet tolerances with `seed`); `params` ({'acc': Params, 'mag': Params})
      overrides either.
    - `sensor`: 'acc', 'mag' or 'both' (both sensors at the same attitudes).
    - `protocol`: 'paper', 'random' or 'heading-sweep'; `positions` sets the count where
      the protocol allows; `rotations` (m, 3, 3) gives attitudes directly.
    - `samples`: K samples averaged per position (`per_sample=True` returns them all).
    - `noise_sd`: per-sample noise sd per sensor (data-sheet output noise by default:
      9 mg, 1.25 mG).
    - `nonlinearity`: c of the per-axis error y_i + c · y_i·|y_i| / |y| (unmodelled).
    - `triad_rotation_deg`: size of a fixed random rotation of the magnetometer triad
      against the accelerometer triad (unmodelled; drawn with `seed`).
    - `axes`: sensor-to-body mapping (see `jaxcal.apps.heading`); `mag_axes`: the
      magnetometer's own mapping when it is mounted differently (default: `axes`).
    - `body_rotation_deg`: misalignment of the sensor assembly against the body: a size
      (random axis, drawn from the seed) or a rotation vector [rx, ry, rz] in degrees.
    - `triad_rotation_vector_deg`: the triad rotation as a rotation vector (degrees),
      instead of `triad_rotation_deg`'s random axis.
    - compass protocols: `pointer-runs`, `azimuth-sweep` and `compass` (see
      `compass_rotations`; `runs` runs of `per_run` rolls), paired acc and mag positions.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    if samples < 1:
        raise ValueError(f"samples must be at least 1, got {samples}")
    rng = np.random.default_rng(seed)
    field = field or Field()
    sensors = ("acc", "mag") if sensor == "both" else (sensor,)
    truth = {}
    for s in ("acc", "mag"):  # draw both so a seed gives the same unit whatever is asked
        truth[s] = random_unit(s, rng) if preset == "adis16405-random" else table1_params(s)
    if params:
        truth.update(params)
    truth = {s: truth[s] for s in sensors}
    triad_axis = rng.normal(size=3)  # drawn always, so the seed fixes the rest of the draws
    R_mag = _axis_angle(triad_axis / np.linalg.norm(triad_axis), math.radians(triad_rotation_deg))
    if triad_rotation_vector_deg is not None:
        R_mag = _rotvec(triad_rotation_vector_deg)
    # Draws of the compass options come from their own generator: the other draws of a
    # seed stay what they were before these options existed.
    rng15 = np.random.default_rng([seed, 15])
    if np.ndim(body_rotation_deg) == 0:
        axis = rng15.normal(size=3)
        R_body = _axis_angle(axis / np.linalg.norm(axis), math.radians(float(body_rotation_deg)))
    else:
        R_body = _rotvec(body_rotation_deg)
    run = azimuth = None
    if rotations is None and protocol in ("pointer-runs", "azimuth-sweep", "compass"):
        C, run, azimuth = compass_rotations(protocol, positions, rng15, runs, per_run)
    elif rotations is None:
        C = protocol_rotations(protocol, "mag" if sensor == "mag" else "acc", positions, rng)
    else:
        C = np.asarray(rotations, dtype=float)
    m = C.shape[0]
    yaw, pitch, roll = euler(C)
    A = parse_axes(axes)  # body = A · sensor  →  sensor = Aᵀ · body
    A_of = {"acc": A, "mag": A if mag_axes is None else parse_axes(mag_axes)}
    ref = {"acc": GRAVITY_MG, "mag": field.magnitude}
    nav = {"acc": np.array([0.0, 0.0, -GRAVITY_MG]), "mag": field.ned()}
    noise = {s: DATASHEET[s]["noise_sd"] for s in ("acc", "mag")}
    noise.update(noise_sd or {})
    out = {"acc": None, "mag": None}
    for s in sensors:
        body = np.einsum("mji,j->mi", C, nav[s]) @ R_body  # R_bᵀ Cᵀ v_nav: the sensor assembly
        if s == "mag":
            body = body @ R_mag.T
        true = body @ A_of[s]  # sensor frame
        if nonlinearity:
            true = true + nonlinearity * true * np.abs(true) / ref[s]
        raw = np.asarray(model.invert(truth[s], true))
        eps = rng.normal(scale=noise[s], size=(m, samples, 3))
        draws = raw[:, None, :] + eps
        out[s] = draws.reshape(m * samples, 3) if per_sample else draws.mean(axis=1)
    position = np.repeat(np.arange(m), samples) if per_sample else np.arange(m)
    return Simulation(
        acc=out["acc"], mag=out["mag"], position=position, yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll,
        truth=truth, reference={s: ref[s] for s in sensors}, noise_sd={s: noise[s] for s in sensors},
        field=field, samples=samples, seed=seed, triad_rotation=R_mag, body_rotation=R_body, run=run,
        azimuth_deg=azimuth,
    )


def _rotvec(v_deg) -> np.ndarray:
    v = np.radians(np.asarray(v_deg, dtype=float))
    a = float(np.linalg.norm(v))
    return np.eye(3) if a == 0 else _axis_angle(v / a, a)

